"""The two-expert mixture classifier (export/models/mixture.py) and its fit (export/train/mixture.py)."""
import json

import numpy as np
import pytest
import torch

from matmap.export.models import build_classifier
from matmap.export.models.mixture import ARCH, MixtureClassifier, build_mixture

C = 23


def _experts(seed: int = 0):
    torch.manual_seed(seed)
    general, expert = build_classifier(num_classes=C, pretrained=False), build_classifier(num_classes=C, pretrained=False)
    general.calibration.set(1.7, known_classes=list(range(0, 12)))
    expert.calibration.set(0.8, known_classes=[3, 5, 9, 14])
    return general.eval(), expert.eval()


def _images(n: int = 3, side: int = 64, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 3, side, side), generator=g).float()


def test_probabilities_are_the_gate_weighted_mix_of_the_calibrated_experts():
    general, expert = _experts()
    mix = MixtureClassifier(general, expert).eval()
    torch.manual_seed(3)
    mix.set_gate(torch.randn(1280) * 0.05, 0.3)
    x = _images()
    with torch.no_grad():
        probs = torch.softmax(mix.calibration(mix.predict(x)), dim=1)
        g = mix.gate_probability(x)
        p_real = torch.softmax(general.calibration(general(x)), dim=1)
        p_lab = torch.softmax(expert.calibration(expert(x)), dim=1)
    assert ((g > 0) & (g < 1)).all()
    w = 0.5 * g[:, None]          # the default lab_share caps the expert at half
    want = w * p_lab + (1 - w) * p_real
    assert torch.allclose(probs, want, atol=1e-6)
    assert torch.allclose(probs.sum(1), torch.ones(3), atol=1e-6)


@pytest.mark.parametrize("bias, share, lab_weight", [(60.0, 1.0, 1.0), (-60.0, 1.0, 0.0), (60.0, 0.5, 0.5),
                                                     (-60.0, 0.5, 0.0)])
def test_a_saturated_gate_gives_the_expert_its_share(bias, share, lab_weight):
    general, expert = _experts(1)
    mix = MixtureClassifier(general, expert, lab_share=share).eval()
    mix.set_gate(np.zeros(1280), bias)
    x = _images(2)
    with torch.no_grad():
        got = torch.softmax(mix.calibration(mix(x)), dim=1)
        p_lab = torch.softmax(expert.calibration(expert(x)), dim=1)
        p_real = torch.softmax(general.calibration(general(x)), dim=1)
    assert torch.allclose(got, lab_weight * p_lab + (1 - lab_weight) * p_real, atol=1e-6)


def test_known_classes_are_the_union_and_the_others_get_no_probability():
    mix = MixtureClassifier(*_experts(2)).eval()
    assert mix.calibration.known_classes == tuple(sorted(set(range(12)) | {14}))
    mix.set_gate(np.zeros(1280), 0.0)     # g = 0.5: both experts count
    with torch.no_grad():
        probs = torch.softmax(mix.calibration(mix(_images(2))), dim=1)
    unknown = [c for c in range(C) if c not in mix.calibration.known_classes]
    assert probs[:, unknown].max() < 1e-6
    assert probs[:, 14].min() > 0       # only the expert knows class 14


def test_refusals_name_the_problem():
    general, _ = _experts()
    with pytest.raises(ValueError, match="classes"):
        MixtureClassifier(general, build_classifier(num_classes=5, pretrained=False))
    mix = MixtureClassifier(*_experts())
    with pytest.raises(ValueError, match="1280"):
        mix.set_gate(np.zeros(10), 0.0)
    with pytest.raises(ValueError, match="lab_share"):
        MixtureClassifier(*_experts(), lab_share=0.0)
    flipped, expert = _experts()
    flipped.flip_average = True
    with pytest.raises(ValueError, match="flip_average"):
        MixtureClassifier(flipped, expert)


def test_checkpoint_round_trip_keeps_weights_gate_and_calibrations(tmp_path):
    from matmap.export.models.checkpoint import load_checkpoint, save_checkpoint
    from matmap.export.models.segmenter import Classifier

    mix = MixtureClassifier(*_experts(4), lab_share=0.7).eval()
    mix.set_gate(np.linspace(-0.01, 0.01, 1280), 0.2)
    path = save_checkpoint(tmp_path / "m.ckpt", classifier=mix, training="t")
    back = load_checkpoint(path).classifier
    assert isinstance(back, MixtureClassifier) and not isinstance(back, Classifier)
    assert back.lab_share == 0.7
    assert back.expert.calibration.config() == mix.expert.calibration.config()
    assert back.general.calibration.config() == mix.general.calibration.config()
    x = _images(2)
    with torch.no_grad():
        assert torch.allclose(back(x), mix(x), atol=1e-5)
    rebuilt = build_mixture(mix.config(), mix.state_dict())
    with torch.no_grad():
        assert torch.allclose(rebuilt(x), mix(x), atol=1e-5)


def test_onnx_export_matches_torch_and_names_the_mixture(tmp_path):
    import onnxruntime as ort

    from matmap.export.onnx_export import classifier_metadata, export_classifier, read_metadata

    mix = MixtureClassifier(*_experts(5)).eval()
    mix.set_gate(np.linspace(-0.02, 0.02, 1280), -0.1)
    path = export_classifier(mix, tmp_path / "classifier.onnx", metadata=classifier_metadata(mix, "test"),
                             example_size=(64, 64))
    meta = read_metadata(path)
    assert meta["arch"] == ARCH
    assert json.loads(meta["known_classes"]) == [json.loads(meta["classes"])[i] for i in mix.calibration.known_classes]
    assert json.loads(meta["mixture"])["expert"]["temperature"] == pytest.approx(0.8)
    image = np.random.default_rng(0).integers(0, 256, (2, 80, 72, 3), dtype=np.uint8)
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(["probs"], {"image": image})[0]
    with torch.no_grad():
        want = torch.softmax(mix.calibration(mix(torch.from_numpy(image).permute(0, 3, 1, 2).float())), dim=1)
    assert got.shape == (2, C)
    assert np.allclose(got, want.numpy(), atol=1e-5)


def test_fit_gate_separates_two_generated_domains():
    from matmap.export.train.mixture import LAB, REAL, fit_gate, pooled_features

    rng = np.random.default_rng(0)
    boards = [np.clip(240 + rng.normal(0, 4, (72, 60, 3)), 0, 255).astype(np.uint8) for _ in range(24)]
    rooms = [rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for _ in range(24)]
    mix = MixtureClassifier(*_experts(6)).eval()
    probe = fit_gate(mix, {"boards": (boards[:16], LAB), "rooms": (rooms[:16], REAL)}, size=64)
    assert set(probe["cv_balanced_accuracy"]) and probe["l2"] > 0
    for images, lab in ((boards[16:], True), (rooms[16:], False)):
        x = torch.from_numpy(np.stack([np.ascontiguousarray(im[:64, :64]) for im in images])).permute(0, 3, 1, 2).float()
        with torch.no_grad():
            g = mix.gate_probability(x).numpy()
        assert ((g > 0.5) == lab).all(), g
    assert pooled_features(mix, boards[:2], 64).shape == (2, 1280)


def test_build_lab_mixture_on_generated_sources(tmp_path):
    from matmap.export.data import fakes
    from matmap.export.train.calibrate import known_classes
    from matmap.export.train.mixture import build_lab_mixture, lab_known_classes

    root = tmp_path / "data"
    fakes.write_trashnet(root / "trashnet", per_class=8)
    fakes.write_smdra(root / "smdra", n_images=3)
    fakes.write_minc2500(root / "minc2500", per_class=8)
    fakes.write_kth_tips(root / "kth_tips", images_per_scale=1)
    general, expert = _experts(7)
    lab = lab_known_classes(root)
    assert set(lab) < set(known_classes(root))     # MINC-2500 and KTH-TIPS classes are not the expert's
    with pytest.raises(ValueError, match="not calibrated"):
        build_lab_mixture(build_classifier(num_classes=C, pretrained=False), expert, root, size=64)
    logs = []
    mix, report = build_lab_mixture(general, expert, root, size=64, log=logs.append)
    assert mix.expert.calibration.known_classes == tuple(lab)
    assert report.expert_temperature == pytest.approx(mix.expert.calibration.temperature)
    assert report.gate_rows["trashnet"] > 0 and report.gate_rows["minc2500"] > 0
    assert set(report.routing) == {"minc2500", "kth-tips", "trashnet"}
    assert all(0.0 <= r["to_expert"] <= 1.0 for r in report.routing.values())
    assert any("mixture: expert T=" in line for line in logs)


def test_the_lab_expert_runs_the_lab_recipe_steps_without_trashnet_calib(tmp_path, monkeypatch):
    """train_lab_expert chains the lab recipe's three steps (epochs 4 -> 10 -> 18, lr, shares), each
    from the previous step's checkpoint, with TrashNet's calib photos held out."""
    from matmap.export.train import expert as expert_module
    from matmap.export.train.expert import EXPERT_STEPS, ExpertConfig, train_lab_expert

    seen = []

    def fake_train(cfg):
        seen.append(cfg)
        return f"model after {cfg.out_dir.name}", cfg.out_dir / cfg.ckpt_name

    monkeypatch.setattr(expert_module, "train_classifier", fake_train)
    model = train_lab_expert(ExpertConfig(data_root=tmp_path / "data", out_dir=tmp_path / "run", seed=3))
    assert model == "model after cls_expert_polish"
    assert [(c.out_dir.name, c.epochs, c.lr, c.source_shares) for c in seen] == \
        [(name, epochs, lr, shares) for name, epochs, lr, shares in EXPERT_STEPS]
    assert [c.epochs for c in seen] == [4, 10, 18]
    assert {c.trashnet_split for c in seen} == {"train-calib"}
    assert [c.init_from for c in seen] == [None, tmp_path / "run" / "cls_expert" / "classifier.pt",
                                           tmp_path / "run" / "cls_expert_final" / "classifier.pt"]
    assert [c.seed for c in seen] == [3, 4, 5]
    with pytest.raises(ValueError, match="empty"):
        train_lab_expert(ExpertConfig(data_root=tmp_path, out_dir=tmp_path / "r", steps=()))


def test_classifier_samples_of_train_calib_leave_out_the_calib_photos(tmp_path):
    from matmap.export.data import fakes
    from matmap.export.data.trashnet import TrashnetDataset
    from matmap.export.train.samples import ClassifierSamples

    root = tmp_path / "data"
    fakes.write_trashnet(root / "trashnet", per_class=8)
    fakes.write_smdra(root / "smdra", n_images=3)
    rng = np.random.default_rng(0)
    whole = ClassifierSamples.build(root, rng, size=64, smdra_points_per_class=1, texture_entries=2)
    held = ClassifierSamples.build(root, rng, size=64, smdra_points_per_class=1, texture_entries=2,
                                   trashnet_split="train-calib")
    count = lambda s: sum(1 for e in s.entries if e[0] == "trashnet")
    assert count(whole) - count(held) == len(TrashnetDataset(root / "trashnet", "calib")) > 0
