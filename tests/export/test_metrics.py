"""The paper's four metrics against confusion matrices computed by hand."""
import numpy as np
import pytest

from matmap.export.metrics import classification_metrics, confusion_matrix, segmentation_metrics

NAMES = ("a", "b", "c")


def test_confusion_matrix_counts_and_ignores_255():
    truth = np.array([[0, 0, 1], [1, 255, 2]], np.uint8)
    pred = np.array([[0, 1, 1], [2, 0, 2]], np.uint8)
    cm = confusion_matrix(truth, pred, 3)
    assert cm.tolist() == [[1, 1, 0], [0, 1, 1], [0, 0, 1]]
    assert cm.sum() == 5  # the ignored pixel is not counted


def test_metrics_over_present_classes_only():
    # class c never occurs in the truth but is predicted twice (false positives of class b)
    cm = np.array([[3, 1, 0], [0, 2, 2], [0, 0, 0]])
    m = segmentation_metrics(cm, NAMES)
    assert m["pixel_acc"] == pytest.approx(5 / 8)
    assert m["mean_acc"] == pytest.approx((3 / 4 + 2 / 4) / 2)
    # IoU_a = 3 / (4 + 3 - 3), IoU_b = 2 / (4 + 3 - 2)
    assert m["per_class"]["a"]["iou"] == pytest.approx(0.75)
    assert m["per_class"]["b"]["iou"] == pytest.approx(0.4)
    assert m["mean_iou"] == pytest.approx((0.75 + 0.4) / 2)
    assert m["fw_iou"] == pytest.approx((4 * 0.75 + 4 * 0.4) / 8)
    assert m["classes_present"] == ["a", "b"]
    assert "c" not in m["per_class"]


def test_metrics_unbalanced_two_classes():
    cm = np.array([[5, 0], [5, 10]])
    m = segmentation_metrics(cm, NAMES[:2])
    assert m["pixel_acc"] == pytest.approx(15 / 20)
    assert m["mean_acc"] == pytest.approx((1 + 10 / 15) / 2)
    assert m["mean_iou"] == pytest.approx((5 / 10 + 10 / 15) / 2)
    assert m["fw_iou"] == pytest.approx((5 * 0.5 + 15 * (10 / 15)) / 20)
    assert m["per_class"]["b"]["pixels"] == 15


def test_perfect_prediction_is_one_everywhere():
    m = segmentation_metrics(np.diag([7, 0, 3]), NAMES)
    assert m["pixel_acc"] == m["mean_acc"] == m["mean_iou"] == m["fw_iou"] == 1.0


def test_classification_metrics():
    cm = np.array([[8, 2, 0], [1, 9, 0], [0, 0, 0]])
    m = classification_metrics(cm, NAMES)
    assert m["accuracy"] == pytest.approx(17 / 20)
    assert m["mean_acc"] == pytest.approx((0.8 + 0.9) / 2)
    assert m["per_class"]["b"] == {"accuracy": pytest.approx(0.9), "samples": 10}


def test_errors_name_the_problem():
    with pytest.raises(ValueError, match="empty"):
        segmentation_metrics(np.zeros((3, 3)), NAMES)
    with pytest.raises(ValueError, match="square"):
        segmentation_metrics(np.zeros((2, 3)), NAMES)
    with pytest.raises(ValueError, match="differ in size"):
        confusion_matrix(np.zeros(3), np.zeros(4), 3)
    with pytest.raises(ValueError, match="0..2"):
        confusion_matrix(np.array([0, 5]), np.array([0, 1]), 3)
