"""The shipped default model's card numbers reproduce with `matmap eval` (needs ../shared/data)."""
import re

import pytest

from export.evaluate import evaluate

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
