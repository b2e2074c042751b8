"""Training samples from real in-context photos: MINC-2500 patches and KTH-TIPS close-ups.

MINC-2500 labels only the patch *centre*, so a segmentation sample supervises the central
third of the (rescaled, shifted) patch and ignores the rest (255); a classification sample
is a crop that keeps the centre. KTH-TIPS photos are one material throughout, so every pixel
of a crop is labelled. Both give composite backgrounds too (`backgrounds`): KTH fully
labelled, MINC with its centre third labelled.

Only the "train" split of each source is read here (export/data/image_folders.py); "val"
and "calib" never reach training.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from matmap.export.data.augment import color_jitter, random_flip_turn, rescale
from matmap.export.data.image_folders import KthTips, Minc2500Patches
from matmap.export.data.labels import IGNORE_INDEX



def centre_labels(side: int, label: int) -> np.ndarray:
    """uint8 [side,side]: `label` on the central third (rows and columns side//3 .. side - side//3,
    the region `matmap eval minc2500` scores), 255 elsewhere."""
    labels = np.full((side, side), IGNORE_INDEX, np.uint8)
    a, b = side // 3, side - side // 3
    labels[a:b, a:b] = label
    return labels


def minc_segmentation_sample(rgb: np.ndarray, label: int, rng: np.random.Generator, *, crop: int,
                             scale_range=(0.75, 1.3)) -> tuple[np.ndarray, np.ndarray]:
    """A crop x crop view of a MINC patch: scaled, shifted (the centre stays inside the view),
    flipped/turned, colour-jittered; labels only on the patch's central third."""
    labels = centre_labels(rgb.shape[0], label)
    scale = float(rng.uniform(*scale_range)) * crop / rgb.shape[0]
    rgb, labels = rescale(rgb, labels, scale)
    h = rgb.shape[0]
    if h < crop:  # reflect-pad the photo, ignore the padding
        pad = crop - h
        before = int(rng.integers(0, pad + 1))
        rgb = np.pad(rgb, ((before, pad - before), (before, pad - before), (0, 0)), mode="reflect")
        labels = np.pad(labels, ((before, pad - before), (before, pad - before)), constant_values=IGNORE_INDEX)
    else:
        y0, x0 = (int(rng.integers(0, h - crop + 1)) for _ in range(2))
        rgb, labels = rgb[y0:y0 + crop, x0:x0 + crop], labels[y0:y0 + crop, x0:x0 + crop]
    rgb, labels = random_flip_turn(rgb, labels, rng)
    return color_jitter(rgb, rng), labels


def dense_segmentation_sample(rgb: np.ndarray, label: int, rng: np.random.Generator, *, crop: int,
                              area_range=(0.35, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """A KTH-TIPS view: a random square of the photo (side fraction in area_range), resized to crop,
    flipped/turned, jittered; every pixel labelled."""
    side = int(min(rgb.shape[:2]) * float(rng.uniform(*area_range)))
    y0 = int(rng.integers(0, rgb.shape[0] - side + 1))
    x0 = int(rng.integers(0, rgb.shape[1] - side + 1))
    view = cv2.resize(rgb[y0:y0 + side, x0:x0 + side], (crop, crop),
                      interpolation=cv2.INTER_AREA if side > crop else cv2.INTER_LINEAR)
    view, _ = random_flip_turn(view, None, rng)
    return color_jitter(view, rng), np.full((crop, crop), label, np.uint8)


def minc_classification_sample(rgb: np.ndarray, rng: np.random.Generator, *, size: int,
                               side_range=(0.45, 1.0), shift: float = 0.15) -> np.ndarray:
    """A square crop around the patch centre (side fraction in side_range, centre shifted by at
    most `shift` of the side), resized to size, flipped/turned, jittered."""
    h = rgb.shape[0]
    side = max(8, int(h * float(rng.uniform(*side_range))))
    cy = h // 2 + int(rng.uniform(-shift, shift) * side)
    cx = h // 2 + int(rng.uniform(-shift, shift) * side)
    y0 = int(np.clip(cy - side // 2, 0, h - side))
    x0 = int(np.clip(cx - side // 2, 0, h - side))
    view = cv2.resize(rgb[y0:y0 + side, x0:x0 + side], (size, size),
                      interpolation=cv2.INTER_AREA if side > size else cv2.INTER_LINEAR)
    view, _ = random_flip_turn(view, None, rng)
    return color_jitter(view, rng)


@dataclass
class RealPhotos:
    """The train splits of MINC-2500 and KTH-TIPS in memory: lists of (rgb uint8, MINC index)."""
    minc: list[tuple[np.ndarray, int]]
    kth: list[tuple[np.ndarray, int]]

    @classmethod
    def load(cls, data_root: Path, *, max_per_source: int | None = None) -> "RealPhotos":
        out = {}
        for name, ds in (("minc", _optional(Minc2500Patches, Path(data_root) / "minc2500")),
                         ("kth", _optional(KthTips, Path(data_root) / "kth_tips"))):
            rows = []
            if ds is not None:
                idx = range(len(ds)) if max_per_source is None else \
                    np.linspace(0, len(ds) - 1, min(max_per_source, len(ds))).astype(int)
                for i in tqdm(idx, desc=f"load {name} train", leave=False):
                    rows.append((ds.read(int(i)), ds.items[int(i)].label))
            out[name] = rows
        return cls(out["minc"], out["kth"])

    def backgrounds(self, count: int, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
        """Up to `count` composite backgrounds per source: KTH photos fully labelled, MINC patches
        with their centre third labelled."""
        picks = []
        for rows, dense in ((self.kth, True), (self.minc, False)):
            if not rows:
                continue
            for k in rng.permutation(len(rows))[:count]:
                rgb, label = rows[int(k)]
                labels = np.full(rgb.shape[:2], label, np.uint8) if dense else centre_labels(rgb.shape[0], label)
                picks.append((rgb, labels))
        return picks


def _optional(kind, root: Path):
    """The train split of a source, or None when its folder is absent (a fresh clone, a test)."""
    if not root.is_dir():
        return None
    return kind(root, "train")
