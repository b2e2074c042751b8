"""Training samples drawn from the real data (numpy, no torch): what each stage sees.

Classifier (the paper's patch stage): TrashNet train photos (image label), SMDRA train
patches of 56/156/256/356 px centred on labelled points and never crossing the border (the
MINC rule; label = the material at the centre), and texture patches (brick, grass, gravel).
Segmenter: SMDRA train photos (full masks) and composite heaps (TrashNet objects + SMDRA
samples pasted onto SMDRA floors and texture photos).

Held out, never drawn here: SMDRA images at positions 0, 5, 10, ... (export.data.smdra) and
TrashNet's val split.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from matmap.export.data.augment import augment_classification, augment_segmentation, color_jitter, random_flip_turn
from matmap.export.data.composites import ObjectBank, make_heap
from matmap.export.data.labels import IGNORE_INDEX, to_minc_index
from matmap.export.data.minc import PATCH_SIZES
from matmap.export.data.smdra import SmdraDataset
from matmap.export.data.textures import TEXTURES, texture_label, texture_rgb
from matmap.export.data.trashnet import TrashnetDataset

TILE = to_minc_index("floor")


def smdra_points(labels: np.ndarray, rng: np.random.Generator, per_class: int,
                 margin: int = PATCH_SIZES[0] // 2) -> list[tuple[int, int, int]]:
    """(y, x, label) points: up to per_class random pixels of each class present, at least
    `margin` px from the border and 6 px inside their region (eroded mask)."""
    out = []
    h, w = labels.shape
    for c in np.unique(labels):
        if c == IGNORE_INDEX:
            continue
        m = cv2.erode((labels == c).astype(np.uint8), np.ones((13, 13), np.uint8))
        m[:margin], m[-margin:], m[:, :margin], m[:, -margin:] = 0, 0, 0, 0
        ys, xs = np.nonzero(m)
        if len(ys) == 0:
            continue
        pick = rng.choice(len(ys), size=min(per_class, len(ys)), replace=False)
        out += [(int(ys[i]), int(xs[i]), int(c)) for i in pick]
    return out


def centred_patch(rgb: np.ndarray, y: int, x: int, size: int) -> np.ndarray | None:
    """size x size patch centred on (y, x), None if any pixel would be outside the image."""
    y0, x0 = y - size // 2, x - size // 2
    if y0 < 0 or x0 < 0 or y0 + size > rgb.shape[0] or x0 + size > rgb.shape[1]:
        return None
    return rgb[y0:y0 + size, x0:x0 + size]


@dataclass
class ClassifierSamples:
    """Index of (kind, payload, label) entries; `draw(i, rng)` -> (uint8 [S,S,3], label)."""
    size: int
    entries: list[tuple[str, object, int]]
    trash_images: list[np.ndarray]
    smdra_images: list[np.ndarray]

    @classmethod
    def build(cls, data_root: Path, rng: np.random.Generator, *, size: int = 192,
              smdra_points_per_class: int = 6, texture_entries: int = 120, max_trashnet: int | None = None,
              trashnet_split: str = "train"):
        """trashnet_split: 'train' (the whole train/ folder) or 'train-calib' (without the calib
        photos: RealContextConfig.cls_trashnet_split)."""
        trash = TrashnetDataset(data_root / "trashnet", trashnet_split)
        entries: list[tuple[str, object, int]] = []
        trash_images = []
        idx = list(range(len(trash)))[: max_trashnet or None] if max_trashnet else range(len(trash))
        for i in tqdm(idx, desc="load TrashNet train", leave=False):
            img = trash.read(i)
            trash_images.append(cv2.resize(img, (int(size * 1.15), int(size * 1.15 * img.shape[0] / img.shape[1])),
                                           interpolation=cv2.INTER_AREA))
            entries.append(("trashnet", len(trash_images) - 1, trash.items[i].label))
        smdra = SmdraDataset(data_root / "smdra", "train", read_depth=False)
        smdra_images = []
        for k in tqdm(range(len(smdra)), desc="load SMDRA train", leave=False):
            s = smdra[k]
            smdra_images.append(s.rgb)
            for y, x, c in smdra_points(s.labels, rng, smdra_points_per_class):
                entries.append(("smdra", (k, y, x), c))
        names = list(TEXTURES)
        for j in range(texture_entries):
            n = names[j % len(names)]
            entries.append(("texture", n, texture_label(n)))
        return cls(size, entries, trash_images, smdra_images)

    @property
    def labels(self) -> np.ndarray:
        return np.array([e[2] for e in self.entries])

    @property
    def sources(self) -> np.ndarray:
        return np.array([e[0] for e in self.entries])

    def draw(self, i: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        kind, payload, label = self.entries[i]
        if kind == "trashnet":
            return augment_classification(self.trash_images[payload], rng, size=self.size), label
        if kind == "smdra":
            k, y, x = payload
            img = self.smdra_images[k]
            sizes = [s for s in PATCH_SIZES if centred_patch(img, y, x, s) is not None]
            patch = centred_patch(img, y, x, int(rng.choice(sizes)))
            patch = cv2.resize(patch, (self.size, self.size), interpolation=cv2.INTER_AREA)
            patch, _ = random_flip_turn(patch, None, rng)
            return color_jitter(patch, rng), label
        tex = texture_rgb(payload, rng)
        side = int(rng.integers(64, 400))
        y0, x0 = (int(rng.integers(0, tex.shape[0] - side + 1)) for _ in range(2))
        patch = cv2.resize(tex[y0:y0 + side, x0:x0 + side], (self.size, self.size), interpolation=cv2.INTER_AREA)
        return color_jitter(random_flip_turn(patch, None, rng)[0], rng), label


def balanced_weights(labels: np.ndarray) -> np.ndarray:
    """Per-entry sampling probability: each class equally likely, entries uniform within a class."""
    classes, inverse, counts = np.unique(labels, return_inverse=True, return_counts=True)
    w = 1.0 / counts[inverse]
    return w / w.sum()


def mixed_weights(labels: np.ndarray, sources: np.ndarray, shares: dict[str, float]) -> np.ndarray:
    """Class-balanced within each source, sources mixed by `shares` (renormalised over the
    sources present), e.g. {'trashnet': 0.6, 'smdra': 0.3, 'texture': 0.1}."""
    p = np.zeros(len(labels))
    present = {s: shares.get(s, 0.0) for s in np.unique(sources)}
    total = sum(present.values())
    if total <= 0:
        raise ValueError(f"mixed_weights: no share for the sources present {sorted(present)}")
    for s, share in present.items():
        m = sources == s
        if share > 0:
            p[m] = balanced_weights(labels[m]) * share / total
    return p


@dataclass
class SegmentationSamples:
    """SMDRA train photos + composite heaps; `draw(rng)` -> (uint8 [S,S,3], uint8 [S,S])."""
    crop: int
    smdra: list[tuple[np.ndarray, np.ndarray]]
    bank: ObjectBank
    heap_prob: float = 0.5
    scale_range: tuple[float, float] = (0.4, 1.0)
    focus_prob: float = 0.5   # SMDRA crops centred on a random non-floor pixel (the dish, the sample)

    @classmethod
    def build(cls, data_root: Path, rng: np.random.Generator, *, crop: int = 224, trashnet_per_class: int = 80,
              heap_prob: float = 0.5, max_smdra: int | None = None, focus_prob: float = 0.5,
              exclude: frozenset[int] = frozenset()):
        """`exclude`: SMDRA train positions left out of both the photos and the heap bank
        (a validation fold, kept out of every crop and every pasted sample)."""
        smdra = SmdraDataset(data_root / "smdra", "train", read_depth=False)
        photos = []
        bank = ObjectBank()
        for k in tqdm(range(len(smdra) if max_smdra is None else min(max_smdra, len(smdra))),
                      desc="load SMDRA train", leave=False):
            if k in exclude:
                continue
            s = smdra[k]
            photos.append((s.rgb, s.labels))
            obj = s.labels.copy()
            obj[obj == TILE] = IGNORE_INDEX
            small = cv2.resize(s.rgb, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
            bank.add(small, cv2.resize(obj, (small.shape[1], small.shape[0]), interpolation=cv2.INTER_NEAREST))
        trash = TrashnetDataset(data_root / "trashnet", "train")
        by_class: dict[int, list[int]] = {}
        for i, it in enumerate(trash.items):
            by_class.setdefault(it.label, []).append(i)
        for label, idx in by_class.items():
            pick = rng.permutation(idx)[:trashnet_per_class]
            for i in tqdm(pick, desc=f"TrashNet masks (class {label})", leave=False):
                img = cv2.resize(trash.read(int(i)), (192, 256), interpolation=cv2.INTER_AREA)
                m = trash.mask(int(i), img) if not trash.boxes(int(i)) else _scaled_mask(trash, int(i))
                frac = m.mean()
                if 0.03 <= frac <= 0.75:
                    lab = np.where(m, label, IGNORE_INDEX).astype(np.uint8)
                    bank.add(img, lab)
        return cls(crop, photos, bank, heap_prob, focus_prob=focus_prob)

    def draw(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        if rng.random() < self.heap_prob:
            rgb, labels = make_heap(self.bank, rng, size=self.crop, backgrounds=self.smdra)
            rgb, labels = random_flip_turn(rgb, labels, rng)
            return color_jitter(rgb, rng), labels
        rgb, labels = self.smdra[int(rng.integers(len(self.smdra)))]
        focus = labels != TILE if rng.random() < self.focus_prob else None
        return augment_segmentation(rgb, labels, rng, crop=self.crop, scale_range=self.scale_range, focus=focus)


def _scaled_mask(trash: TrashnetDataset, i: int) -> np.ndarray:
    """The object mask computed at full resolution (boxes are in full-size pixels), at 192x256."""
    m = trash.mask(i)
    return cv2.resize(m.astype(np.uint8), (192, 256), interpolation=cv2.INTER_NEAREST) > 0
