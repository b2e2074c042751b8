"""The shipped default model's card numbers reproduce with `matmap eval` (needs ../shared/data)."""
import re

import pytest

from matmap.export.evaluate import evaluate

pytestmark = [pytest.mark.shared_data, pytest.mark.slow]


def _card_row(card: str, name: str) -> list[str]:
    m = re.search(rf"^\| {re.escape(name)} \|(.*)\|$", card, re.M)
    assert m, f"MODEL_CARD.md has no row {name!r}"
    return [c.strip() for c in m.group(1).split("|")]


def test_segmenter_numbers_reproduce(shared_data, default_model_dir):
    card = (default_model_dir / "MODEL_CARD.md").read_text()
    t, pixel_acc, mean_acc, mean_iou, fw_iou, images = _card_row(card, "segmenter_512")
    r = evaluate(default_model_dir / "segmenter.onnx", "smdra", shared_data / "smdra", size=512)
    assert r["crf_iterations"] == t == "3" and r["images"] == int(images) == 31
    for key, want in (("pixel_acc", pixel_acc), ("mean_acc", mean_acc), ("mean_iou", mean_iou), ("fw_iou", fw_iou)):
        assert 100 * r[key] == pytest.approx(float(want), abs=0.05), key


def test_classifier_numbers_reproduce(shared_data, default_model_dir):
    card = (default_model_dir / "MODEL_CARD.md").read_text()
    _, accuracy, mean_acc, samples = _card_row(card, "classifier_trashnet")
    r = evaluate(default_model_dir / "classifier.onnx", "trashnet", shared_data / "trashnet")
    assert r["samples"] == int(samples) == 311
    assert 100 * r["accuracy"] == pytest.approx(float(accuracy), abs=0.05)
    assert 100 * r["mean_acc"] == pytest.approx(float(mean_acc), abs=0.05)


def test_500px_numbers_reproduce_and_match_512px(shared_data, default_model_dir):
    """At the service's 500x500 working size (not a multiple of 32) the in-graph padding keeps
    the model as good as at 512x512: the card's 500 px row reproduces and is within 1 point."""
    card = (default_model_dir / "MODEL_CARD.md").read_text()
    section = card[card.index("### The same at 500x500"):]
    t, pixel_acc, mean_acc, mean_iou, fw_iou, images = _card_row(section, "segmenter")
    r = evaluate(default_model_dir / "segmenter.onnx", "smdra", shared_data / "smdra", size=500)
    assert 100 * r["mean_iou"] == pytest.approx(float(mean_iou), abs=0.05)
    assert 100 * r["pixel_acc"] == pytest.approx(float(pixel_acc), abs=0.05)
    r512 = evaluate(default_model_dir / "segmenter.onnx", "smdra", shared_data / "smdra", size=512)
    assert abs(r["mean_iou"] - r512["mean_iou"]) < 0.01


@pytest.mark.parametrize("row, dataset, sub, model", [
    ("segmenter_minc2500", "minc2500", "minc2500", "segmenter.onnx"),
    ("segmenter_kth", "kth-tips", "kth_tips", "segmenter.onnx"),
    ("classifier_minc2500", "minc2500", "minc2500", "classifier.onnx"),
])
def test_real_photo_numbers_reproduce(shared_data, default_model_dir, row, dataset, sub, model):
    """The card's MINC-2500 / KTH-TIPS val rows (accuracy, ECE) are what `matmap eval` gives."""
    from matmap.export.evaluate import OnnxModel
    from matmap.export.evaluate_real import evaluate_real

    card = (default_model_dir / "MODEL_CARD.md").read_text()
    _, split, accuracy, mean_acc, ece, mean_conf, samples = _card_row(card, row)
    r = evaluate_real(OnnxModel(default_model_dir / model), dataset, shared_data / sub, split=split)
    assert r["samples"] == int(samples)
    assert 100 * r["accuracy"] == pytest.approx(float(accuracy), abs=0.05)
    assert r["ece"] == pytest.approx(float(ece), abs=5e-4)


def test_shipped_model_says_what_it_knows(default_model_dir):
    """Known classes and calibration are in the metadata the service reads; never-trained classes
    get probability 0 on a real image."""
    import json

    import numpy as np
    import onnxruntime as ort

    from matmap.mapper.classes import MINC_CLASSES
    from matmap.service.model_knowledge import read_knowledge

    session = ort.InferenceSession(str(default_model_dir / "segmenter.onnx"), providers=["CPUExecutionProvider"])
    meta = dict(session.get_modelmeta().custom_metadata_map)
    knowledge = read_knowledge(meta, list(MINC_CLASSES))
    unknown = [i for i, c in enumerate(knowledge.classes) if not c.trained]
    assert [MINC_CLASSES[i] for i in unknown] == ["hair", "leather", "mirror", "painted", "polishedstone", "skin",
                                                  "sky", "wallpaper", "water"]
    assert 0 < knowledge.measurement_confidence < 1 and knowledge.temperature != 1.0
    assert json.loads(meta["class_validation"])["brick"]["data"] == "minc2500 val"
    image = np.random.default_rng(0).integers(0, 256, (1, 96, 128, 3), np.uint8)
    probs = session.run(["probs"], {"image": image})[0]
    assert probs[:, unknown].max() == 0.0
