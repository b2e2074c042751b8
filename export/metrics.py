"""The paper's four segmentation metrics (Long et al. 2015, used by Zhao, Sun, Stolkin 2020).

From a confusion matrix n (n[i, j] = pixels of true class i predicted as j), t_i = sum_j n_ij
(pixels of class i), over the set P of classes present (t_i > 0):
  pixel accuracy        sum_i n_ii / sum_i t_i
  mean accuracy         (1/|P|) sum_{i in P} n_ii / t_i
  mean IoU              (1/|P|) sum_{i in P} n_ii / (t_i + sum_j n_ji - n_ii)
  frequency-weighted IoU (1 / sum_k t_k) sum_{i in P} t_i n_ii / (t_i + sum_j n_ji - n_ii)
Pixels labelled IGNORE (255) are not counted. No torch needed.
"""
from __future__ import annotations

import numpy as np

from matmap.mapper.classes import IGNORE_INDEX, MINC_CLASSES


def confusion_matrix(truth: np.ndarray, pred: np.ndarray, num_classes: int = len(MINC_CLASSES),
                     ignore_index: int = IGNORE_INDEX) -> np.ndarray:
    """int64 [C,C] counts, rows = truth, columns = prediction; truth == ignore_index skipped."""
    truth = np.asarray(truth).ravel()
    pred = np.asarray(pred).ravel()
    if truth.shape != pred.shape:
        raise ValueError(f"truth and pred differ in size: {truth.size} vs {pred.size}")
    keep = truth != ignore_index
    t, p = truth[keep].astype(np.int64), pred[keep].astype(np.int64)
    if t.size and (t.max() >= num_classes or p.min() < 0 or p.max() >= num_classes):
        raise ValueError(f"labels must be in 0..{num_classes - 1} (or {ignore_index} in truth)")
    return np.bincount(t * num_classes + p, minlength=num_classes * num_classes).reshape(num_classes, num_classes)


def segmentation_metrics(cm: np.ndarray, class_names=MINC_CLASSES) -> dict:
    """pixel_acc, mean_acc, mean_iou, fw_iou (fractions 0..1) over present classes, plus
    per_class {name: {accuracy, iou, pixels}} for each present class and `classes_present`."""
    cm = np.asarray(cm, np.float64)
    if cm.ndim != 2 or cm.shape[0] != cm.shape[1]:
        raise ValueError(f"confusion matrix must be square, got shape {cm.shape}")
    t = cm.sum(1)
    total = t.sum()
    if total <= 0:
        raise ValueError("confusion matrix is empty: no labelled pixels")
    diag = np.diag(cm)
    present = t > 0
    union = t + cm.sum(0) - diag
    acc = np.divide(diag, t, out=np.zeros_like(diag), where=present)
    iou = np.divide(diag, union, out=np.zeros_like(diag), where=union > 0)
    per_class = {class_names[i]: {"accuracy": float(acc[i]), "iou": float(iou[i]), "pixels": int(t[i])}
                 for i in np.flatnonzero(present)}
    return {
        "pixel_acc": float(diag.sum() / total),
        "mean_acc": float(acc[present].mean()),
        "mean_iou": float(iou[present].mean()),
        "fw_iou": float((t[present] * iou[present]).sum() / total),
        "per_class": per_class,
        "classes_present": [class_names[i] for i in np.flatnonzero(present)],
    }


def classification_metrics(cm: np.ndarray, class_names=MINC_CLASSES) -> dict:
    """accuracy (fraction of correct samples), mean_acc over present classes, per_class."""
    cm = np.asarray(cm, np.float64)
    t = cm.sum(1)
    if t.sum() <= 0:
        raise ValueError("confusion matrix is empty: no samples")
    present = t > 0
    acc = np.divide(np.diag(cm), t, out=np.zeros(len(t)), where=present)
    return {
        "accuracy": float(np.trace(cm) / t.sum()),
        "mean_acc": float(acc[present].mean()),
        "per_class": {class_names[i]: {"accuracy": float(acc[i]), "samples": int(t[i])}
                      for i in np.flatnonzero(present)},
        "samples": int(t.sum()),
    }


def calibration_bins(confidence: np.ndarray, correct: np.ndarray, bins: int = 10) -> list[dict]:
    """Equal-width confidence bins over [0, 1]: per bin the count, mean confidence and accuracy
    (a confidence of exactly 1 falls in the last bin)."""
    confidence = np.asarray(confidence, np.float64)
    correct = np.asarray(correct, bool)
    if confidence.shape != correct.shape:
        raise ValueError(f"confidence {confidence.shape} and correct {correct.shape} differ in shape")
    index = np.minimum((confidence * bins).astype(np.int64), bins - 1)
    out = []
    for b in range(bins):
        m = index == b
        n = int(m.sum())
        out.append({"low": b / bins, "high": (b + 1) / bins, "count": n,
                    "confidence": float(confidence[m].mean()) if n else 0.0,
                    "accuracy": float(correct[m].mean()) if n else 0.0})
    return out


def expected_calibration_error(confidence: np.ndarray, correct: np.ndarray, bins: int = 10) -> float:
    """ECE = sum over bins of (bin count / total) * |accuracy - mean confidence| (Guo et al. 2017)."""
    table = calibration_bins(confidence, correct, bins)
    total = sum(b["count"] for b in table)
    if total == 0:
        raise ValueError("expected_calibration_error: no samples")
    return float(sum(b["count"] / total * abs(b["accuracy"] - b["confidence"]) for b in table))
