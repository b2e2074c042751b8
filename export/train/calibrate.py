"""Calibration after training: which classes the model knows, a temperature per network, and
the mapping session's measurement confidence.

All three are fitted on the **calib** splits only (MINC-2500 position % 7 == 3, KTH-TIPS
scale 5; export/data/image_folders.py), never on the val splits that are reported.

- Known classes: the MINC classes with training examples in any source (TrashNet, SMDRA,
  textures, MINC-2500, KTH-TIPS train). The others get logit UNKNOWN_LOGIT in the exported
  graph (export/models/segmenter.py, OutputCalibration): probability 0, never reported.
- Temperature: one scalar T dividing the final logits (the CRF output on its grid for the
  segmenter, the linear layer for the classifier), chosen on a log grid to minimise the
  negative log-likelihood (Guo et al. 2017) of the segmenter's central-third mean probability
  / the classifier's probability, the two sources weighted equally.
- The segmenter then gets a temperature per predicted class (OutputCalibration
  class_temperatures), fitted by coordinate descent on the same NLL from the scalar T. Why:
  one T could not serve both sources (MINC-2500 wanted T ~0.66, KTH-TIPS ~1.07), and answers of
  classes that real photos never showed true (stone, foliage: lab classes) are mostly wrong on
  them. The segmenter's calib set holds each image at SCALE_VIEWS (0.71x, 1x, 1.41x): a robot
  sees a surface from many distances, and KTH-TIPS's calib scale is its easiest; the one
  scale alone left the model over-confident on the other scales.
- Measurement confidence c of the voxel map (mapper/fusion.py: p' = c p + (1 - c) / C,
  floored): each calib image is seen as `views` augmented views (rescale, shift, flip: the
  correlated looks a robot gets of one surface in consecutive frames); their calibrated
  central-third probabilities are fused exactly as the map fuses frames, and c is the grid
  value minimising the NLL of the fused posterior. Frames of one surface are not independent
  measurements, so c < 1 keeps the fused posterior from reaching 0.99 on agreeing wrong frames.
"""
from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from matmap.export.data.image_folders import KthTips, Minc2500Patches
from matmap.export.data.labels import to_minc_index
from matmap.export.metrics import expected_calibration_error
from matmap.mapper.classes import MINC_CLASSES as MINC_NAMES

TEMPERATURES = tuple(float(t) for t in np.geomspace(0.5, 6.0, 37))
SCALE_VIEWS = (2 ** -0.5, 1.0, 2 ** 0.5)   # the segmenter's calib views of each image (resize factors)
CLASS_SWEEPS = 2                           # coordinate-descent passes over the classes
CONFIDENCES = tuple(float(c) for c in np.round(np.linspace(0.05, 1.0, 20), 3))
FUSION_FLOOR = 1e-3   # the map's default probability floor (mapper.voxel_map.SemanticVoxelMap)


def known_classes(data_root: Path, *, real: bool = True) -> list[int]:
    """MINC indices with training examples in any source under data_root (sorted); real=False:
    the lab sources only (TrashNet, SMDRA, textures, floor: the mixture's lab expert)."""
    from matmap.export.data.smdra import SmdraDataset
    from matmap.export.data.textures import TEXTURES
    from matmap.export.data.trashnet import TrashnetDataset

    root = Path(data_root)
    known = {to_minc_index("floor")} | {to_minc_index(v) for v in TEXTURES.values()}
    if (root / "trashnet").is_dir():
        known |= {it.label for it in TrashnetDataset(root / "trashnet", "train").items}
    if (root / "smdra").is_dir():
        ds = SmdraDataset(root / "smdra", "train", read_depth=False)
        for rec in ds.records:
            known |= {to_minc_index(a["category"]) for a in rec.get("annotations", [])}
    for kind, sub in ((Minc2500Patches, "minc2500"), (KthTips, "kth_tips")) if real else ():
        if (root / sub).is_dir():
            known |= {it.label for it in kind(root / sub, "train").items}
    return sorted(known)


def apply_resized(fn, images: list[np.ndarray], size: int, batch: int = 32) -> torch.Tensor:
    """fn (float32 [n,3,size,size] RGB 0..255 -> [n,...]) over uint8 RGB photos, each resized to
    size x size (INTER_AREA, as `matmap eval` reads them), in batches, without gradients."""
    with torch.no_grad():
        return torch.cat([fn(torch.from_numpy(np.stack(
            [cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA) for rgb in images[k:k + batch]]
        )).permute(0, 3, 1, 2).float()) for k in range(0, len(images), batch)])


def classifier_logits(classifier, images: list[np.ndarray], size: int, batch: int = 32) -> torch.Tensor:
    """Raw logits [N,C] of uint8 RGB photos at size x size, as the exported graph computes them
    (Classifier.predict)."""
    return apply_resized(classifier.predict, images, size, batch)


def labelled_rows(ds, limit: int | None) -> list[tuple[np.ndarray, int]]:
    """[(uint8 RGB, MINC label)] of a dataset with `items` (each with a label) and `read(i)`;
    `limit` items spread evenly over it (None: all)."""
    idx = range(len(ds)) if limit is None else np.linspace(0, len(ds) - 1, min(limit, len(ds))).astype(int)
    return [(ds.read(int(i)), ds.items[int(i)].label) for i in idx]


def calib_images(data_root: Path, limit: int | None) -> dict[str, list[tuple[np.ndarray, int]]]:
    out = {}
    for name, kind, sub in (("minc2500", Minc2500Patches, "minc2500"), ("kth-tips", KthTips, "kth_tips")):
        if (Path(data_root) / sub).is_dir():
            out[name] = labelled_rows(kind(Path(data_root) / sub, "calib"), limit)
    if not out:
        raise FileNotFoundError(f"calibration: no minc2500/ or kth_tips/ under {data_root}")
    return out


def _known_bias(num_classes: int, known: list[int]) -> torch.Tensor:
    """[C] float32 added to logits while fitting: 0 for known classes, -1e4 for the others (the
    exported graph's mask)."""
    bias = torch.full((num_classes,), -1e4)
    bias[known] = 0.0
    return bias


def _centre_mean(probs: torch.Tensor) -> torch.Tensor:
    """[N,C,H,W] -> [N,C] mean over the central third."""
    h, w = probs.shape[-2:]
    return probs[..., h // 3:h - h // 3, w // 3:w - w // 3].mean(dim=(-2, -1))


def _nll(probs: np.ndarray, labels: np.ndarray) -> float:
    return float(-np.mean(np.log(np.maximum(probs[np.arange(len(labels)), labels], 1e-12))))


@dataclass
class CalibrationReport:
    known_classes: list[int]
    segmenter_temperature: float
    fcn_temperature: float          # the same FCN without its CRF (fcn.onnx)
    classifier_temperature: float
    measurement_confidence: float
    segmenter_class_temperatures: dict = field(default_factory=dict)   # {class name: T} of the known classes
    details: dict = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(self.__dict__, indent=1)


def _rescaled(rgb: np.ndarray, factor: float) -> np.ndarray:
    if factor == 1.0:
        return rgb
    h, w = rgb.shape[:2]
    size = (max(8, int(round(w * factor))), max(8, int(round(h * factor))))
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR)


@functools.lru_cache(maxsize=64)
def _centre_weights(grid_hw: tuple[int, int], size: tuple[int, int], stride: int) -> np.ndarray:
    """[h,w] float32 weights with centre_mean(upsample(P)) == sum(weights * P) for any grid P:
    the bilinear upsampling (upsample_probs) and the central-third mean are both linear, so the
    weights are the gradient of that mean. Cached: most calib images share a size (read only)."""
    grid = torch.zeros(1, 1, *grid_hw, requires_grad=True)
    with torch.enable_grad():
        up = torch.nn.functional.interpolate(grid, scale_factor=float(stride), mode="bilinear",
                                             align_corners=False)[..., :size[0], :size[1]]
        _centre_mean(up).sum().backward()
    return grid.grad[0, 0].numpy().astype(np.float32)


class _GridCache:
    """The segmenter's final grid logits of each image, computed once (T and mask applied later).

    Keeps only the cells that reach the central third ([K,C] logits, [K] weights), so a
    temperature costs one softmax over them: the class-wise fit evaluates hundreds."""

    def __init__(self, segmenter, images: list[np.ndarray]):
        from matmap.export.models.segmenter import pad_input

        self.items = []
        stride = segmenter.score_stride()
        with torch.no_grad():
            for rgb in images:
                x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float()
                grid = segmenter.grid_scores(pad_input(x, segmenter.pad_multiple))[1][0].numpy()
                weights = _centre_weights(tuple(grid.shape[-2:]), tuple(rgb.shape[:2]), stride)
                keep = weights > 0
                self.items.append((grid[:, keep].T.astype(np.float32), weights[keep] / weights[keep].sum()))

    def centre_probs(self, temperature, bias: torch.Tensor) -> np.ndarray:
        """[N,C] central-third mean probabilities; temperature: a scalar or [C] per predicted class."""
        b = bias.numpy().astype(np.float32)
        temps = np.broadcast_to(np.asarray(temperature, dtype=np.float32), b.shape)
        rows = []
        for logits, weights in self.items:
            # as OutputCalibration: each cell divided by the temperature of the class it predicts
            z = logits / temps[np.argmax(logits + b, axis=1)][:, None] + b
            z -= z.max(axis=1, keepdims=True)
            p = np.exp(z)
            p /= p.sum(axis=1, keepdims=True)
            rows.append(weights @ p)
        return np.stack(rows)


def _fit_temperature(prob_fn, labels_by_source: dict[str, np.ndarray]) -> tuple[float, dict]:
    """T minimising the mean over sources of each source's NLL; returns (T, per-T table)."""
    table = {}
    for t in TEMPERATURES:
        probs = prob_fn(t)
        table[t] = {s: _nll(probs[s], y) for s, y in labels_by_source.items()}
    best = min(table, key=lambda t: np.mean(list(table[t].values())))
    return best, {f"{t:.3f}": v for t, v in table.items()}


def _fit_class_temperatures(prob_fn, labels_by_source: dict[str, np.ndarray], start: float,
                            classes: list[int], num_classes: int) -> tuple[np.ndarray, list[float]]:
    """Per-predicted-class temperatures [num_classes] by coordinate descent from `start` (each
    class in turn takes the grid value that lowers the mean-over-sources NLL most, CLASS_SWEEPS
    passes); returns them and the objective after each pass."""
    def objective(temps):
        probs = prob_fn(temps)
        return float(np.mean([_nll(probs[s], y) for s, y in labels_by_source.items()]))

    temps = np.full(num_classes, float(start))
    trace = [objective(temps)]
    current = trace[0]
    for _ in range(CLASS_SWEEPS):
        for c in classes:
            best_value, best_t = current, temps[c]
            for t in TEMPERATURES:
                trial = temps.copy()
                trial[c] = t
                value = objective(trial)
                if value < best_value - 1e-6:
                    best_value, best_t = value, t
            temps[c] = best_t
            current = best_value
        trace.append(current)
    return temps, trace


def _augmented_view(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One more look at the same surface: rescale 0.8-1.25, shift up to 8% of the side, flip."""
    h, w = rgb.shape[:2]
    s = float(rng.uniform(0.8, 1.25))
    big = cv2.resize(rgb, (int(w * s), int(h * s)), interpolation=cv2.INTER_LINEAR)
    dy, dx = (int(rng.uniform(-0.08, 0.08) * h) for _ in range(2))
    cy, cx = big.shape[0] // 2 + dy, big.shape[1] // 2 + dx
    y0, x0 = int(np.clip(cy - h // 2, 0, big.shape[0] - h)) if big.shape[0] >= h else 0, \
        int(np.clip(cx - w // 2, 0, big.shape[1] - w)) if big.shape[1] >= w else 0
    view = big[y0:y0 + h, x0:x0 + w]
    if view.shape[:2] != (h, w):
        view = cv2.resize(view, (w, h), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(view[:, ::-1] if rng.random() < 0.5 else view)


def fused_posterior(view_probs: np.ndarray, confidence: float, floor: float = FUSION_FLOOR) -> np.ndarray:
    """[N,V,C] per-view probabilities -> [N,C] posterior of the map's fusion (uniform prior)."""
    from matmap.mapper.fusion import measurement_log_likelihood

    n, v, c = view_probs.shape
    logs = measurement_log_likelihood(view_probs.reshape(n * v, c), confidence=confidence, floor=floor)
    total = logs.reshape(n, v, c).sum(axis=1)
    total -= total.max(axis=1, keepdims=True)
    post = np.exp(total)
    return post / post.sum(axis=1, keepdims=True)


def calibrate(segmenter, classifier, data_root: Path, *, views: int = 4, limit: int | None = None,
              seed: int = 0, classifier_size: int = 192, log=print, cache: Path | None = None) -> CalibrationReport:
    """Fit and set (in place) both networks' OutputCalibration; returns what was fitted.

    cache: a JSON file holding the segmenter's fit (its temperatures and the measurement
    confidence, most of the time spent here) under a key of the segmenter's weights, the calib
    files, the options and this module's source; a matching key reuses the fit, so a run that
    retrains only the classifier does not refit an unchanged segmenter."""
    known = known_classes(data_root)
    data = calib_images(data_root, limit)
    labels = {s: np.array([y for _, y in rows]) for s, rows in data.items()}
    bias = _known_bias(segmenter.num_classes, known)
    segmenter.eval()
    classifier.eval()
    segmenter.calibration.set(1.0, None)
    classifier.calibration.set(1.0, None)
    key = _segmenter_fit_key(segmenter, data, known, views, seed)
    fit = _read_cached_fit(cache, key, log)
    if fit is None:
        fit = _fit_segmenter(segmenter, data, labels, known, bias, views=views, seed=seed, log=log)
        if cache is not None:
            Path(cache).write_text(json.dumps({"key": key, "fit": fit}, indent=1))
    t_seg, class_t, t_fcn, c_best = fit["t_seg"], fit["class_t"], fit["t_fcn"], fit["c_best"]
    segmenter.calibration.set(t_seg, known, class_temperatures=class_t)
    segmenter.fcn_calibration = {"temperature": t_fcn, "known_classes": known}
    details = dict(fit["details"])
    t_cls, details["classifier_nll_by_T"] = calibrate_classifier(classifier, data, known, size=classifier_size,
                                                                 log=log)
    return CalibrationReport(known, t_seg, t_fcn, t_cls, c_best, details=details,
                             segmenter_class_temperatures=details["segmenter_class_temperatures"])


def calibrate_classifier(classifier, data: dict[str, list[tuple[np.ndarray, int]]], known: list[int], *,
                         size: int = 192, log=print) -> tuple[float, dict]:
    """Fit and set (in place) the classifier's temperature and known-class mask on calib rows
    (`calib_images`): the T of TEMPERATURES minimising the sources' mean NLL of the classifier's
    probability at `size` px. Returns (T, {T: {source: NLL}}). On its own: a run that retrains
    only the classifier."""
    classifier.eval()
    classifier.calibration.set(1.0, None)
    bias = _known_bias(classifier.num_classes, known)
    labels = {s: np.array([y for _, y in rows]) for s, rows in data.items()}
    logits = {s: classifier_logits(classifier, [rgb for rgb, _ in rows], size) for s, rows in data.items()}
    t_cls, table = _fit_temperature(
        lambda t: {s: torch.softmax(z / t + bias, dim=1).numpy() for s, z in logits.items()}, labels)
    log(f"calibration: classifier T={t_cls:.3f}")
    classifier.calibration.set(t_cls, known)
    return t_cls, table


def _segmenter_fit_key(segmenter, data: dict[str, list[tuple[np.ndarray, int]]], known: list[int],
                       views: int, seed: int) -> str:
    """sha256 over what the segmenter's fit depends on: its weights (calibration buffers are not
    in the state dict), CRF iterations, the calib images and labels as read, the options and
    this module's source."""
    import hashlib

    h = hashlib.sha256(Path(__file__).read_bytes())
    for name, t in sorted(segmenter.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    h.update(json.dumps([segmenter.crf_iterations, known, views, seed]).encode())
    for source, rows in sorted(data.items()):
        h.update(source.encode())
        for rgb, label in rows:
            h.update(np.ascontiguousarray(rgb).tobytes())
            h.update(str(label).encode())
    return h.hexdigest()


def _read_cached_fit(cache: Path | None, key: str, log) -> dict | None:
    if cache is None or not Path(cache).is_file():
        return None
    try:
        stored = json.loads(Path(cache).read_text())
    except (OSError, ValueError):
        log(f"calibration: {cache} unreadable, refitting the segmenter")
        return None
    if not isinstance(stored, dict) or stored.get("key") != key or not isinstance(stored.get("fit"), dict):
        log(f"calibration: {cache} is for another segmenter or calib set, refitting")
        return None
    log(f"calibration: segmenter fit reused from {cache} (same weights, calib files and code)")
    return stored["fit"]


def _fit_segmenter(segmenter, data, labels, known, bias, *, views: int, seed: int, log) -> dict:
    """The segmenter's scalar and per-class temperatures, the FCN-alone temperature and the
    measurement confidence; leaves the segmenter calibrated. JSON-ready dict."""
    # segmenter: every calib image at SCALE_VIEWS, a source's views pooled
    caches = {s: _GridCache(segmenter, [_rescaled(rgb, f) for rgb, _ in rows for f in SCALE_VIEWS])
              for s, rows in data.items()}
    view_labels = {s: np.repeat(y, len(SCALE_VIEWS)) for s, y in labels.items()}
    original = {s: np.arange(len(y)) * len(SCALE_VIEWS) + SCALE_VIEWS.index(1.0) for s, y in labels.items()}
    seg_probs = lambda t: {s: c.centre_probs(t, bias) for s, c in caches.items()}  # noqa: E731
    t_seg, seg_table = _fit_temperature(seg_probs, view_labels)
    class_t, trace = _fit_class_temperatures(seg_probs, view_labels, t_seg, known, segmenter.num_classes)
    details = {"calib_images": {s: len(v) for s, v in data.items()}, "segmenter_scale_views": list(SCALE_VIEWS),
               "segmenter_nll_by_T": seg_table, "segmenter_class_fit_nll": trace,
               "segmenter_class_temperatures": {MINC_NAMES[c]: float(class_t[c]) for c in known}}
    for s, c in caches.items():
        for name, t, b in (("before", 1.0, torch.zeros_like(bias)), ("scalar", t_seg, bias), ("after", class_t, bias)):
            p_all = c.centre_probs(t, b)
            for subset, idx in (("views", slice(None)), ("original", original[s])):
                p, y = p_all[idx], view_labels[s][idx]
                details.setdefault("segmenter_calib", {}).setdefault(s, {}).setdefault(subset, {})[name] = {
                    "nll": _nll(p, y), "ece": expected_calibration_error(p.max(1), p.argmax(1) == y),
                    "accuracy": float((p.argmax(1) == y).mean()), "mean_confidence": float(p.max(1).mean())}
    log(f"calibration: segmenter T={t_seg:.3f}, per class {details['segmenter_class_temperatures']}; "
        f"calib {details['segmenter_calib']}")
    crf_t = segmenter.crf_iterations
    segmenter.set_crf_iterations(0)
    try:
        fcn_caches = {s: _GridCache(segmenter, [rgb for rgb, _ in rows]) for s, rows in data.items()}
        t_fcn, fcn_table = _fit_temperature(lambda t: {s: c.centre_probs(t, bias) for s, c in fcn_caches.items()},
                                            labels)
    finally:
        segmenter.set_crf_iterations(crf_t)
    segmenter.fcn_calibration = {"temperature": t_fcn, "known_classes": known}
    details["fcn_nll_by_T"] = fcn_table
    log(f"calibration: FCN without CRF T={t_fcn:.3f}")
    # measurement confidence from fused augmented views
    segmenter.calibration.set(t_seg, known, class_temperatures=class_t.tolist())
    rng = np.random.default_rng(seed)
    view_probs, view_labels = [], []
    with torch.no_grad():
        for s, rows in data.items():
            for rgb, y in rows:
                looks = np.stack([rgb] + [_augmented_view(rgb, rng) for _ in range(views - 1)])
                x = torch.from_numpy(looks).permute(0, 3, 1, 2).float()
                view_probs.append(_centre_mean(segmenter.forward_probs(x)).numpy())
                view_labels.append(y)
    vp, vy = np.stack(view_probs), np.array(view_labels)
    conf_table = {}
    for c in CONFIDENCES:
        post = fused_posterior(vp, c)
        conf_table[c] = {"nll": _nll(post, vy), "ece": expected_calibration_error(post.max(1), post.argmax(1) == vy),
                         "mean_confidence": float(post.max(1).mean())}
    c_best = min(conf_table, key=lambda c: conf_table[c]["nll"])
    details["fusion_views"] = views
    details["fusion_by_confidence"] = {f"{c:.3f}": v for c, v in conf_table.items()}
    log(f"calibration: measurement confidence {c_best:.3f} (fused {views} views: {conf_table[c_best]}; "
        f"c=1: {conf_table[1.0]})")
    return {"t_seg": float(t_seg), "class_t": [float(t) for t in class_t], "t_fcn": float(t_fcn),
            "c_best": float(c_best), "details": details}
