"""CRF stage on a frozen FCN: fit the CRF-RNN's parameters on cached FCN unaries.

Why: trained end to end (160 iterations, the v2 recipe) the CRF barely moved from its
reference defaults, gained nothing (+0.04 mIoU at 500 px) and the joint updates made the FCN
worse (92.10 -> 91.34 held out). Here the FCN-8s stays exactly as trained alone, so
`fcn.onnx` *is* the FCN-alone baseline and every point of difference is the CRF's. With the
FCN fixed its unaries are computed once per photo (`cache_views`), after which a training
step costs only the CRF (tens of ms on a grid of crops), so the CRF can be fitted for hundreds
of steps in minutes and validated on whole photos exactly as `matmap eval` sees them.

Views: SMDRA training photos resized (area) to `working_size` (the service's and the
evaluation's default, 500 px) and, optionally, composite heaps. A view holds the image
[H,W,3] uint8, the FCN's coarse logits of the padded image [C,ceil(H'/8),ceil(W'/8)] float16 and
the labels at the working size [H,W] uint8 (nearest); `truth` keeps the photo's own labels
for validation at the label map's size, as `matmap eval` scores it.

Unaries are injected with `fixed_unary`, which makes the model's own `coarse_logits` return
the cached map, so every other step (padding, resampling onto the grid, the CRF, upsampling)
is the Segmenter's own forward: what is fitted is what is exported.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from matmap.export.data.labels import IGNORE_INDEX
from matmap.export.metrics import confusion_matrix, segmentation_metrics

FCN_STRIDE = 8     # FCN-8s score map: one cell per 8 px of the padded image; crop offsets stay aligned to it
CROP_MULTIPLE = 32  # crop sides: a multiple of every pad multiple, so the model pads nothing


@dataclass
class View:
    """One cached photo: image uint8 [H,W,3], coarse FCN logits float16 [C,h8,w8] of the padded
    image, labels uint8 [H,W] at the image's size, truth uint8 [H0,W0] at the label map's size."""
    image: np.ndarray
    coarse: np.ndarray
    labels: np.ndarray
    truth: np.ndarray


@contextmanager
def fixed_unary(model, coarse: torch.Tensor):
    """Within the block `model.coarse_logits(x)` returns `coarse` ([N,C,h8,w8]) instead of running the FCN."""
    model.coarse_logits = lambda x: coarse
    try:
        yield model
    finally:
        del model.coarse_logits


def _padded(model, x: torch.Tensor) -> torch.Tensor:
    from matmap.export.models.segmenter import PAD_MULTIPLE, pad_input

    return pad_input(x, getattr(model, "pad_multiple", PAD_MULTIPLE))


def _chw(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float()


@torch.no_grad()
def cache_views(model, photos, working_size: int | None) -> list[View]:
    """photos: iterable of (rgb uint8 [H,W,3], labels uint8 [H,W]); resized to working_size
    (None: kept) and run through the frozen FCN once."""
    model.eval()
    views = []
    for rgb, truth in photos:
        if working_size:
            image = cv2.resize(rgb, (working_size, working_size), interpolation=cv2.INTER_AREA)
            labels = cv2.resize(truth, (working_size, working_size), interpolation=cv2.INTER_NEAREST)
        else:
            image, labels = rgb, truth
        coarse = model.coarse_logits(_padded(model, _chw(image)))
        views.append(View(image, coarse[0].half().numpy(), labels, truth))
    return views


def view_marginals(model, view: View) -> torch.Tensor:
    """The segmenter's marginals float32 [C,H,W] of a cached view (its fixed FCN unaries)."""
    with torch.no_grad(), fixed_unary(model, torch.from_numpy(view.coarse)[None].float()):
        return model.forward_probs(_chw(view.image))[0]


def working_labels(model, view: View) -> np.ndarray:
    """Labels uint8 at the view's working size (argmax of the segmenter's marginals)."""
    return view_marginals(model, view).argmax(0).to(torch.uint8).numpy()


def predict_labels(model, view: View) -> np.ndarray:
    """Labels uint8 at the truth's size (argmax at the image size, then nearest), as `matmap eval`."""
    h, w = view.truth.shape
    return cv2.resize(working_labels(model, view), (w, h), interpolation=cv2.INTER_NEAREST)


def fold_miou(views: list[View], labels: list[np.ndarray], num_classes: int) -> float:
    """mIoU (0..1, classes present) of labels at the views' working size, scored as `matmap eval`
    scores them: nearest to the truth's size, one confusion matrix over all views."""
    cm = np.zeros((num_classes, num_classes), np.int64)
    for v, lab in zip(views, labels):
        h, w = v.truth.shape
        cm += confusion_matrix(v.truth, cv2.resize(lab, (w, h), interpolation=cv2.INTER_NEAREST), num_classes)
    return segmentation_metrics(cm)["mean_iou"]


def views_miou(model, views: list[View], crf_iterations: int | None = None) -> float:
    """Mean IoU (0..1, classes present) over `views`, with the CRF at `crf_iterations` (None: as set)."""
    original = model.crf_iterations
    if crf_iterations is not None:
        model.set_crf_iterations(crf_iterations)
    try:
        return fold_miou(views, [working_labels(model, v) for v in views], model.num_classes)
    finally:
        model.set_crf_iterations(original)


def draw_crop(view: View, crop: int, rng: np.random.Generator):
    """A crop x crop window (smaller views: their largest multiple of 32) at an offset that is a
    multiple of the FCN stride, with the
    matching slice of its coarse logits; flipped left-right with probability 1/2.
    Returns (image [crop,crop,3] uint8, coarse [C,crop/8,crop/8] float32, labels [crop,crop] int64)."""
    if crop <= 0 or crop % CROP_MULTIPLE:
        raise ValueError(f"crop must be a positive multiple of {CROP_MULTIPLE}, got {crop}")
    h, w = view.labels.shape
    c = min(crop, h - h % CROP_MULTIPLE, w - w % CROP_MULTIPLE)
    if c <= 0:
        raise ValueError(f"view of {h}x{w} px is smaller than {CROP_MULTIPLE} px")
    oy = int(rng.integers(0, (h - c) // FCN_STRIDE + 1)) * FCN_STRIDE
    ox = int(rng.integers(0, (w - c) // FCN_STRIDE + 1)) * FCN_STRIDE
    s = FCN_STRIDE
    image = view.image[oy:oy + c, ox:ox + c]
    coarse = view.coarse[:, oy // s:(oy + c) // s, ox // s:(ox + c) // s].astype(np.float32)
    labels = view.labels[oy:oy + c, ox:ox + c].astype(np.int64)
    if rng.random() < 0.5:
        image, coarse, labels = image[:, ::-1], coarse[:, :, ::-1], labels[:, ::-1]
    return np.ascontiguousarray(image), np.ascontiguousarray(coarse), np.ascontiguousarray(labels)


def crf_step_loss(model, batch, *, per_sample: bool = False) -> torch.Tensor:
    """Pixel cross-entropy (255 ignored) of the CRF marginals on a batch of draw_crop() tuples;
    per_sample: averaged over each crop's labelled pixels, then over the crops (a centre-labelled
    MINC patch then weighs as much as a densely labelled photo)."""
    images = torch.from_numpy(np.stack([b[0] for b in batch])).permute(0, 3, 1, 2).float()
    coarse = torch.from_numpy(np.stack([b[1] for b in batch]))
    labels = torch.from_numpy(np.stack([b[2] for b in batch]))
    with fixed_unary(model, coarse):
        out = model(images)
    if not per_sample:
        return F.nll_loss(out["scores"], labels, ignore_index=IGNORE_INDEX)
    pixel = F.nll_loss(out["scores"], labels, ignore_index=IGNORE_INDEX, reduction="none")
    valid = (labels != IGNORE_INDEX).flatten(1).sum(1)
    keep = valid > 0
    return (pixel.flatten(1).sum(1)[keep] / valid[keep]).mean()


def boundary_error_profile(model, views: list[View], bins_px=(0, 2, 4, 8, 16, 32)) -> list[dict]:
    """Where the wrong pixels are: for each band of distance to the nearest ground-truth label
    boundary (px at the truth's size; the last band is open-ended), the share of all pixels,
    the share of all wrong pixels and the error rate in the band. Boundary errors are what a
    CRF can fix; errors far from boundaries are whole wrong blobs."""
    edges = list(bins_px) + [np.inf]
    pixels, wrong = np.zeros(len(bins_px)), np.zeros(len(bins_px))
    for v in views:
        t = v.truth
        boundary = np.zeros(t.shape, bool)
        boundary[:-1] |= t[:-1] != t[1:]
        boundary[:, :-1] |= t[:, :-1] != t[:, 1:]
        dist = cv2.distanceTransform((~boundary).astype(np.uint8), cv2.DIST_L2, 5)
        band = np.digitize(dist, edges[1:-1])
        bad = (predict_labels(model, v) != t) & (t != IGNORE_INDEX)
        pixels += np.bincount(band[t != IGNORE_INDEX], minlength=len(bins_px))
        wrong += np.bincount(band[bad], minlength=len(bins_px))
    return [{"from_px": float(lo), "to_px": float(hi), "pixel_share": float(p / max(pixels.sum(), 1)),
             "error_share": float(w / max(wrong.sum(), 1)), "error_rate": float(w / max(p, 1))}
            for lo, hi, p, w in zip(edges[:-1], edges[1:], pixels, wrong)]
