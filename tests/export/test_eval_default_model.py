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
    assert r["crf_iterations"] == t == "5" and r["images"] == int(images) == 31
    for key, want in (("pixel_acc", pixel_acc), ("mean_acc", mean_acc), ("mean_iou", mean_iou), ("fw_iou", fw_iou)):
        assert 100 * r[key] == pytest.approx(float(want), abs=0.05), key


def test_classifier_numbers_reproduce(shared_data, default_model_dir):
    card = (default_model_dir / "MODEL_CARD.md").read_text()
    _, accuracy, mean_acc, samples = _card_row(card, "classifier_trashnet")
    r = evaluate(default_model_dir / "classifier.onnx", "trashnet", shared_data / "trashnet")
    assert r["samples"] == int(samples) == 311
    assert 100 * r["accuracy"] == pytest.approx(float(accuracy), abs=0.05)
    assert 100 * r["mean_acc"] == pytest.approx(float(mean_acc), abs=0.05)
