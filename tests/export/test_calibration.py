"""Output calibration (temperature + known-class mask), ECE, ONNX weight recovery, calibrated export."""
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from matmap.export.metrics import calibration_bins, expected_calibration_error  # noqa: E402


def test_ece_of_known_values():
    conf = np.array([0.95, 0.95, 0.95, 0.95, 0.55, 0.55])
    correct = np.array([1, 1, 1, 0, 1, 0], bool)
    # bin 9: conf .95, acc .75 (4 of 6); bin 5: conf .55, acc .5 (2 of 6)
    assert expected_calibration_error(conf, correct) == pytest.approx(4 / 6 * 0.2 + 2 / 6 * 0.05)
    bins = calibration_bins(np.array([1.0, 0.0]), np.array([True, False]))
    assert bins[9]["count"] == 1 and bins[0]["count"] == 1
    with pytest.raises(ValueError, match="no samples"):
        expected_calibration_error(np.array([]), np.array([], bool))


def test_output_calibration_scales_and_masks():
    from matmap.export.models.segmenter import OutputCalibration

    cal = OutputCalibration(4)
    logits = torch.tensor([[2.0, 1.0, 0.0, 5.0]])
    assert torch.equal(cal(logits), logits)  # identity until set
    cal.set(2.0, known_classes=[0, 1, 2])
    probs = torch.softmax(cal(logits), dim=1)
    assert probs[0, 3] == 0.0
    expected = torch.softmax(torch.tensor([1.0, 0.5, 0.0]), dim=0)
    assert torch.allclose(probs[0, :3], expected)
    assert cal(torch.zeros(1, 4, 2, 3)).shape == (1, 4, 2, 3)
    with pytest.raises(ValueError, match="temperature"):
        cal.set(0.0)
    with pytest.raises(ValueError, match="known_classes"):
        cal.set(1.0, known_classes=[9])


def test_class_temperatures_divide_by_the_predicted_class_and_keep_every_argmax():
    from matmap.export.models.segmenter import OutputCalibration

    cal = OutputCalibration(4)
    cal.set(1.0, known_classes=[0, 1, 2], class_temperatures=[0.5, 4.0, 1.0, 1.0])
    logits = torch.tensor([[2.0, 1.0, 0.0, 9.0],     # predicts class 0 (3 is unknown): divided by 0.5
                           [1.0, 2.0, 0.0, 0.0]])    # predicts class 1: divided by 4
    probs = torch.softmax(cal(logits), dim=1)
    assert torch.allclose(probs[0, :3], torch.softmax(torch.tensor([4.0, 2.0, 0.0]), dim=0))
    assert torch.allclose(probs[1, :3], torch.softmax(torch.tensor([0.25, 0.5, 0.0]), dim=0))
    assert probs[:, 3].max() == 0.0
    grid = torch.randn(2, 4, 5, 6)
    assert torch.equal(cal(grid)[:, :3].argmax(1), grid[:, :3].argmax(1))
    assert cal.config()["class_temperatures"] == [0.5, 4.0, 1.0, 1.0]
    for bad in ([1.0, 1.0], [1.0, 0.0, 1.0, 1.0], [1.0, float("nan"), 1.0, 1.0]):
        with pytest.raises(ValueError, match="class_temperatures"):
            cal.set(1.0, class_temperatures=bad)
    cal.set(2.0)
    assert cal.class_temperatures is None and "class_temperatures" not in cal.config()


def test_class_temperatures_survive_checkpoint_and_onnx_export(tmp_path):
    import onnxruntime as ort

    from matmap.export.models import build_classifier, build_segmenter, load_checkpoint, save_checkpoint
    from matmap.export.onnx_export import export_all, read_metadata
    from matmap.mapper.classes import MINC_CLASSES
    from matmap.service.model_knowledge import read_knowledge

    torch.manual_seed(2)
    seg = build_segmenter(crf_iterations=1, backbone_weights=None, grid_stride=4, window=3)
    for layer in (seg.head.score16, seg.head.score8):
        torch.nn.init.normal_(layer.weight, std=0.5)
    known = [0, 1, 2, 9, 22]
    temps = [0.6 + 0.1 * i for i in range(23)]
    seg.calibration.set(0.9, known, class_temperatures=temps)
    seg.eval()
    ckpt = save_checkpoint(tmp_path / "c.ckpt", segmenter=seg, classifier=build_classifier(pretrained=False),
                           training="test")
    back = load_checkpoint(ckpt).segmenter
    assert back.calibration.class_temperatures == pytest.approx(temps)
    export_all(tmp_path / "out", checkpoint=ckpt)
    meta = read_metadata(tmp_path / "out" / "segmenter.onnx")
    assert json.loads(meta["class_temperatures"]) == pytest.approx({MINC_CLASSES[i]: temps[i] for i in known})
    image = np.random.default_rng(4).integers(0, 256, (1, 48, 40, 3), np.uint8)
    session = ort.InferenceSession(str(tmp_path / "out" / "segmenter.onnx"), providers=["CPUExecutionProvider"])
    labels, probs = session.run(["labels", "probs"], {"image": image})
    with torch.no_grad():
        mine = seg.forward_probs(torch.from_numpy(image).permute(0, 3, 1, 2).float()).numpy()
    assert np.allclose(probs, mine, atol=1e-4)
    knowledge = read_knowledge(meta, list(MINC_CLASSES))
    assert knowledge.classes[MINC_CLASSES.index("wood")].temperature == pytest.approx(temps[22])
    assert knowledge.classes[MINC_CLASSES.index("sky")].temperature is None


def test_model_knowledge_refuses_malformed_class_temperatures():
    from matmap.mapper.classes import MINC_CLASSES
    from matmap.service.model_knowledge import read_knowledge

    base = {"known_classes": json.dumps(["brick", "wood"])}
    for bad in ('{"brick": 0}', '{"brick": "hot"}', '["brick"]', '{"sky": 1.0}', 'nope'):
        with pytest.raises(ValueError, match="class_temperatures"):
            read_knowledge({**base, "class_temperatures": bad}, list(MINC_CLASSES))


def test_class_temperature_fit_softens_the_class_whose_answers_are_wrong():
    from matmap.export.train.calibrate import _fit_class_temperatures

    # one source, 3 classes: class-0 answers are right and under-confident, class-1 answers wrong
    logits = {"a": np.array([[1.0, 0.0, 0.0]] * 40 + [[0.0, 3.0, 0.0]] * 20)}
    labels = {"a": np.array([0] * 40 + [2] * 10 + [1] * 10)}

    def probs(temps):
        t = np.asarray(temps)[logits["a"].argmax(1)][:, None]
        z = logits["a"] / t
        e = np.exp(z - z.max(1, keepdims=True))
        return {"a": e / e.sum(1, keepdims=True)}

    temps, trace = _fit_class_temperatures(probs, labels, 1.0, [0, 1, 2], 3)
    assert temps[0] < 1.0 < temps[1]
    assert trace[-1] < trace[0]


def _randomise_batchnorm(model, seed=0):
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=g) * 0.1)


def test_weights_recovered_from_onnx_reproduce_the_export(tmp_path):
    import onnxruntime as ort

    from matmap.export.models import build_classifier, build_segmenter
    from matmap.export.models.from_onnx import classifier_from_onnx, segmenter_from_onnx
    from matmap.export.onnx_export import contract_metadata, export_classifier, export_segmenter

    torch.manual_seed(0)
    seg = build_segmenter(crf_iterations=0, backbone_weights=None)
    for layer in (seg.head.score16, seg.head.score8):
        torch.nn.init.normal_(layer.weight, std=0.05)
    _randomise_batchnorm(seg)
    seg.eval()
    export_segmenter(seg, tmp_path / "fcn.onnx", metadata=contract_metadata(arch=seg.arch, crf_iterations=0,
                                                                           training="test"))
    back = segmenter_from_onnx(tmp_path / "fcn.onnx")
    image = np.random.default_rng(0).integers(0, 256, (1, 72, 88, 3), np.uint8)
    x = torch.from_numpy(image).permute(0, 3, 1, 2).float()
    with torch.no_grad():
        assert torch.allclose(back.forward_probs(x), seg.forward_probs(x), atol=1e-5)
    clf = build_classifier(pretrained=False)
    _randomise_batchnorm(clf, 1)
    clf.eval()
    export_classifier(clf, tmp_path / "classifier.onnx",
                      metadata=contract_metadata(arch="effnet_lite0_classifier", crf_iterations=0, training="t"))
    clf_back = classifier_from_onnx(tmp_path / "classifier.onnx")
    session = ort.InferenceSession(str(tmp_path / "classifier.onnx"), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        mine = torch.softmax(clf_back(x), dim=1).numpy()
    assert np.allclose(mine, session.run(None, {"image": image})[0], atol=1e-5)


def test_calibrated_export_masks_unknown_classes_and_writes_metadata(tmp_path):
    import onnxruntime as ort

    from matmap.export.models import build_classifier, build_segmenter, save_checkpoint
    from matmap.export.onnx_export import export_all, read_metadata
    from matmap.mapper.classes import MINC_CLASSES

    torch.manual_seed(1)
    seg = build_segmenter(crf_iterations=2, backbone_weights=None, grid_stride=4, window=3)
    clf = build_classifier(pretrained=False)
    known = [0, 1, 2, 3, 9, 22]
    seg.calibration.set(1.7, known)
    seg.fcn_calibration = {"temperature": 2.5, "known_classes": known}
    clf.calibration.set(1.3, known)
    ckpt = save_checkpoint(tmp_path / "c.ckpt", segmenter=seg, classifier=clf, training="test")
    export_all(tmp_path / "out", checkpoint=ckpt)
    meta = read_metadata(tmp_path / "out" / "segmenter.onnx")
    assert meta["temperature"] == "1.7" and json.loads(meta["known_classes"]) == [MINC_CLASSES[i] for i in known]
    assert read_metadata(tmp_path / "out" / "fcn.onnx")["temperature"] == "2.5"
    assert read_metadata(tmp_path / "out" / "classifier.onnx")["temperature"] == "1.3"
    image = np.random.default_rng(3).integers(0, 256, (1, 40, 48, 3), np.uint8)
    unknown = [i for i in range(23) if i not in known]
    for name in ("segmenter", "fcn"):
        s = ort.InferenceSession(str(tmp_path / "out" / f"{name}.onnx"), providers=["CPUExecutionProvider"])
        labels, probs = s.run(["labels", "probs"], {"image": image})
        assert probs[:, unknown].max() == 0.0
        assert np.allclose(probs.sum(axis=1), 1.0, atol=1e-4)
        assert set(np.unique(labels)) <= set(known)
    s = ort.InferenceSession(str(tmp_path / "out" / "classifier.onnx"), providers=["CPUExecutionProvider"])
    assert s.run(None, {"image": image})[0][:, unknown].max() == 0.0


def test_fused_posterior_matches_the_map_and_confidence_tempers_it():
    from matmap.export.train.calibrate import fused_posterior

    p = np.full((1, 3, 23), 0.2 / 22)
    p[0, :, 5] = 0.8  # three agreeing views, 0.8 each
    one = fused_posterior(p, 1.0)[0]
    assert one.argmax() == 5 and one[5] > 0.99
    tempered = fused_posterior(p, 0.3)[0]
    assert tempered.argmax() == 5 and tempered[5] < one[5]
    assert np.isclose(tempered.sum(), 1.0)


def test_per_sample_loss_weighs_a_centre_labelled_patch_like_a_dense_crop():
    import torch.nn.functional as F

    from matmap.export.train.real import per_sample_cross_entropy

    scores = torch.zeros(2, 3, 6, 6)
    scores[:, 0] = 2.0                       # predicts class 0 everywhere
    labels = torch.full((2, 6, 6), 255)
    labels[0] = 0                            # dense, right: low loss
    labels[1, 2:4, 2:4] = 1                  # centre only (4 pixels), wrong: high loss
    right = F.cross_entropy(scores[:1], labels[:1], ignore_index=255)
    wrong = F.cross_entropy(scores[1:], labels[1:], ignore_index=255)
    assert per_sample_cross_entropy(scores, labels) == pytest.approx(float((right + wrong) / 2), rel=1e-5)
    pixel_mean = F.cross_entropy(scores, labels, ignore_index=255)
    assert pixel_mean < per_sample_cross_entropy(scores, labels)   # pixel averaging drowns the patch
    assert per_sample_cross_entropy(scores, torch.full((2, 6, 6), 255)) == 0.0


def test_segmenter_fit_cache_matches_only_the_same_weights(tmp_path):
    from matmap.export.train.calibrate import _read_cached_fit, _segmenter_fit_key

    class Net(torch.nn.Module):
        crf_iterations = 3

        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 4, 1)

    net, logs = Net(), []
    data = {"minc2500": [(np.full((4, 4, 3), 7, np.uint8), 1)]}
    key = _segmenter_fit_key(net, data, [0, 1], 4, 0)
    assert key == _segmenter_fit_key(net, data, [0, 1], 4, 0)
    cache = tmp_path / "fit.json"
    cache.write_text(json.dumps({"key": key, "fit": {"t_seg": 0.9}}))
    assert _read_cached_fit(cache, key, logs.append) == {"t_seg": 0.9}
    with torch.no_grad():
        net.conv.weight[0, 0] += 1e-3
    changed = _segmenter_fit_key(net, data, [0, 1], 4, 0)
    assert changed != key and _read_cached_fit(cache, changed, logs.append) is None
    assert _segmenter_fit_key(net, data, [0, 1], 8, 0) != changed      # another option
    other_image = {"minc2500": [(np.full((4, 4, 3), 8, np.uint8), 1)]}
    assert _segmenter_fit_key(net, other_image, [0, 1], 4, 0) != changed  # another calib image
    cache.write_text("{not json")
    assert _read_cached_fit(cache, key, logs.append) is None
    assert _read_cached_fit(tmp_path / "absent.json", key, logs.append) is None
    assert "reused" in logs[0] and "another segmenter" in logs[1] and "unreadable" in logs[2]


def test_test_time_flip_is_in_the_graph_survives_checkpoints_and_recovers_from_onnx(tmp_path):
    import onnxruntime as ort

    from matmap.export.models import build_classifier, load_checkpoint, save_checkpoint
    from matmap.export.models.from_onnx import classifier_from_onnx
    from matmap.export.onnx_export import contract_metadata, export_classifier

    torch.manual_seed(0)
    clf = build_classifier(pretrained=False)
    _randomise_batchnorm(clf, 2)
    torch.nn.init.normal_(clf.fc.weight, std=0.05)
    clf.eval()
    image = np.random.default_rng(1).integers(0, 256, (2, 64, 80, 3), np.uint8)
    x = torch.from_numpy(image).permute(0, 3, 1, 2).float()
    with torch.no_grad():
        one_view = clf.predict(x)
        clf.flip_average = True
        both = clf.predict(x)
        assert torch.allclose(both, (clf(x) + clf(x.flip(-1))) / 2, atol=1e-5)
        assert (clf(x) - clf(x.flip(-1))).abs().max() > 0 and torch.equal(one_view, clf(x))
    assert load_checkpoint(save_checkpoint(tmp_path / "c.ckpt", classifier=clf)).classifier.flip_average
    export_classifier(clf, tmp_path / "classifier.onnx",
                      metadata=contract_metadata(arch="effnet_lite0_classifier", crf_iterations=0, training="t"))
    session = ort.InferenceSession(str(tmp_path / "classifier.onnx"), providers=["CPUExecutionProvider"])
    probs = session.run(None, {"image": image})[0]
    mirrored = session.run(None, {"image": np.ascontiguousarray(image[:, :, ::-1])})[0]
    assert probs.shape == (2, 23) and np.allclose(probs, mirrored, atol=1e-5)    # a mirror image answers the same
    assert np.allclose(probs, torch.softmax(both, dim=1).numpy(), atol=1e-5)
    back = classifier_from_onnx(tmp_path / "classifier.onnx")                     # each weight once in the graph
    back.flip_average = True
    with torch.no_grad():
        assert np.allclose(torch.softmax(back.predict(x), dim=1).numpy(), probs, atol=1e-5)
