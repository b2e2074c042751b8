"""The oracle: Kraehenbuehl & Koltun's fully connected CRF (pydensecrf2, permutohedral lattice).

`dense_crf(...)` runs it with the same parameters as a `CrfRnn` layer (`params_from_crf_rnn`),
so tests and benchmarks can measure how far the windowed grid CRF is from the fully connected
one. pydensecrf's `MatrixCompatibility` symmetrises its matrix, so it is an exact oracle only
for Potts or symmetric compatibility with equal per-class weights (we check and say so).

Shapes: logits float32 [C,H,W] (any additive per-pixel constant: they become -log softmax),
image uint8 [H,W,3] RGB; returns the marginals Q float32 [C,H,W].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CrfParams:
    theta_alpha: float      # bilateral, position (pixels)
    theta_beta: float       # bilateral, colour (0..255)
    theta_gamma: float      # spatial, position (pixels)
    spatial_weight: float
    bilateral_weight: float
    compatibility: np.ndarray | None = None  # [C,C] symmetric, or None for Potts


def params_from_crf_rnn(crf) -> CrfParams:
    """Parameters of an export.models.CrfRnn in pydensecrf terms; raises ValueError when the layer
    is not expressible exactly (per-class weights differ, or the compatibility is not symmetric)."""
    ws = crf.spatial_weight.detach().cpu().numpy().astype(np.float64)
    wb = crf.bilateral_weight.detach().cpu().numpy().astype(np.float64)
    mu = crf.compatibility.detach().cpu().numpy().astype(np.float64)
    if np.ptp(ws) > 1e-6 * max(1.0, abs(ws).max()) or np.ptp(wb) > 1e-6 * max(1.0, abs(wb).max()):
        raise ValueError("pydensecrf has one weight per kernel; this CrfRnn has per-class weights")
    if not np.allclose(mu, mu.T, atol=1e-6):
        raise ValueError("pydensecrf symmetrises compatibility matrices; this CrfRnn's is not symmetric")
    potts = 1.0 - np.eye(mu.shape[0])
    compat = None if np.allclose(mu, potts, atol=1e-6) else mu
    return CrfParams(crf.theta_alpha.item(), crf.theta_beta.item(), crf.theta_gamma.item(),
                     float(ws[0]), float(wb[0]), compat)


def log_softmax(logits: np.ndarray) -> np.ndarray:
    shifted = logits - logits.max(axis=0, keepdims=True)
    return shifted - np.log(np.exp(shifted).sum(axis=0, keepdims=True))


def dense_crf(logits: np.ndarray, image: np.ndarray, params: CrfParams, iterations: int = 5) -> np.ndarray:
    """Fully connected CRF mean-field marginals [C,H,W] after `iterations` steps (pydensecrf)."""
    import pydensecrf.densecrf as dcrf

    if logits.ndim != 3:
        raise ValueError(f"logits must be [C,H,W], got shape {logits.shape}")
    num_classes, height, width = logits.shape
    if image.shape != (height, width, 3) or image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 [{height},{width},3], got {image.dtype} {image.shape}")
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    crf = dcrf.DenseCRF2D(width, height, num_classes)
    unary = -log_softmax(logits.astype(np.float64)).astype(np.float32).reshape(num_classes, -1)
    crf.setUnaryEnergy(np.ascontiguousarray(unary))
    if params.compatibility is None:  # Potts: pydensecrf's energy is -w [x_i == x_j], equal under softmax
        spatial_compat, bilateral_compat = params.spatial_weight, params.bilateral_weight
    else:  # pydensecrf applies -M: our P = mu w K Q is subtracted, so M = -w mu
        mu = params.compatibility.astype(np.float32)
        spatial_compat = np.ascontiguousarray(-params.spatial_weight * mu)
        bilateral_compat = np.ascontiguousarray(-params.bilateral_weight * mu)
    crf.addPairwiseGaussian(sxy=params.theta_gamma, compat=spatial_compat)
    crf.addPairwiseBilateral(sxy=params.theta_alpha, srgb=params.theta_beta,
                             rgbim=np.ascontiguousarray(image), compat=bilateral_compat)
    q = np.asarray(crf.inference(iterations), dtype=np.float32)
    return q.reshape(num_classes, height, width)


def pixel_agreement(labels_a: np.ndarray, labels_b: np.ndarray, ignore: np.ndarray | None = None) -> float:
    """Fraction of pixels (outside `ignore`) where two label maps agree."""
    if labels_a.shape != labels_b.shape:
        raise ValueError(f"label maps differ in shape: {labels_a.shape} vs {labels_b.shape}")
    keep = np.ones(labels_a.shape, bool) if ignore is None else ~ignore
    return float((labels_a[keep] == labels_b[keep]).mean())


def mean_iou(pred: np.ndarray, truth: np.ndarray, num_classes: int, ignore_index: int = 255) -> float:
    """mIoU over classes present in truth or prediction (pixels with truth == ignore_index skipped)."""
    keep = truth != ignore_index
    p, t = pred[keep].astype(np.int64), truth[keep].astype(np.int64)
    ious = []
    for c in range(num_classes):
        union = np.count_nonzero((p == c) | (t == c))
        if union:
            ious.append(np.count_nonzero((p == c) & (t == c)) / union)
    return float(np.mean(ious)) if ious else float("nan")


# ----------------------------------------------------------------------------- real-image test material
# SMDRA (../shared/data/smdra) classes -> MINC indices; pixels outside every polygon are the
# vinyl tile floor (MINC "tile").
SMDRA_TO_MINC = {"cardboard": "paper", "carpet": "carpet", "concrete": "stone", "grass": "foliage",
                 "plastic": "plastic", "rubber": "other", "sand": "stone", "stainless_steel": "metal",
                 "wood": "wood", "floor": "tile"}


def smdra_samples(root, count: int | None = None):
    """Yield (image uint8 [H,W,3] RGB, labels uint8 [H,W] MINC indices, name) from SMDRA's polygons."""
    import json
    from pathlib import Path

    import cv2
    from matmap.mapper.classes import class_index

    root = Path(root)
    meta = json.loads((root / "annotations.json").read_text())
    for n, entry in enumerate(meta["images"]):
        if count is not None and n >= count:
            break
        bgr = cv2.imread(str(root / entry["rgb"]), cv2.IMREAD_COLOR)
        if bgr is None:
            continue
        labels = np.full(bgr.shape[:2], class_index(SMDRA_TO_MINC["floor"]), np.uint8)
        for ann in entry["annotations"]:
            value = class_index(SMDRA_TO_MINC[ann["category"]])
            for poly in ann["polygons"]:
                pts = np.round(np.asarray(poly, np.float64).reshape(-1, 2)).astype(np.int32)
                cv2.fillPoly(labels, [pts], int(value))
        yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), labels, entry["id"]


def fcn_like_logits(labels: np.ndarray, num_classes: int, *, stride: int = 8, noise: float = 1.5,
                    noise_stride: int = 32, confidence: float = 4.0, seed: int = 0):
    """Unaries that look like an FCN-8s output for a known labelling: the one-hot map averaged to
    stride `stride` (blurred boundaries), log-probabilities scaled by `confidence`, plus Gaussian
    noise that is smooth over `noise_stride` pixels (blob-shaped mistakes, as FCNs make).

    Returns (coarse logits float32 [C,ceil(H/s),ceil(W/s)], full-size bilinear logits [C,H,W]).
    """
    import cv2

    height, width = labels.shape
    gh, gw = -(-height // stride), -(-width // stride)
    rng = np.random.default_rng(seed)
    onehot = np.zeros((num_classes, gh * stride, gw * stride), np.float32)
    padded = np.pad(labels, ((0, gh * stride - height), (0, gw * stride - width)), mode="edge")
    valid = padded < num_classes
    onehot[padded[valid], *np.nonzero(valid)] = 1.0
    coarse_p = onehot.reshape(num_classes, gh, stride, gw, stride).mean(axis=(2, 4))
    coarse = confidence * np.log(0.98 * coarse_p + 0.02 / num_classes)
    nh, nw = max(1, -(-height // noise_stride)), max(1, -(-width // noise_stride))
    blobs = rng.normal(0.0, noise * confidence, (num_classes, nh, nw)).astype(np.float32)
    coarse += np.stack([cv2.resize(b, (gw, gh), interpolation=cv2.INTER_CUBIC) for b in blobs])
    full = np.stack([cv2.resize(c, (width, height), interpolation=cv2.INTER_LINEAR) for c in coarse])
    return coarse.astype(np.float32), full.astype(np.float32)
