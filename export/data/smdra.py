"""SMDRA (Surface Material Dataset for Robotics Applications) adapter.

Layout (see ../shared/data/README.md): `annotations.json` with `images[]` (`id`, `rgb`,
`depth`, `width`, `height`, `annotations[]` of `category` + COCO-style flat `polygons` in RGB
pixel coordinates), `rgb/*.jpg`, `depth/*.png` (uint16, probably 0.1 mm).

Masks: the petri dish (`plastic`) is painted first and every sample polygon over it, so the
dish polygons that trace around the sample (a ring drawn as one polygon with a bridge) never
overwrite the sample. Every pixel outside all polygons is the vinyl floor -> MINC `tile`.

Held-out split (never used in training): every 5th image in id order, positions 0, 5, 10...
(`holdout_every=5` -> 31 of the 155 images).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from matmap.export.data.labels import to_minc_index

FLOOR_CLASS = "floor"
DISH_CLASS = "plastic"
HOLDOUT_EVERY = 5


@dataclass(frozen=True)
class SmdraSample:
    """One photo: rgb uint8 [H,W,3] RGB, labels uint8 [H,W] MINC index, depth uint16 [H,W]."""
    image_id: str
    rgb: np.ndarray
    labels: np.ndarray
    depth: np.ndarray | None
    categories: tuple[str, ...]


def rasterise(annotations: list[dict], height: int, width: int) -> np.ndarray:
    """Polygons -> uint8 [H,W] MINC labels; floor (outside every polygon) = tile.

    The dish is drawn first, samples after it (in file order), so samples win overlaps.
    """
    labels = np.full((height, width), to_minc_index(FLOOR_CLASS), np.uint8)
    ordered = sorted(annotations, key=lambda a: a["category"] != DISH_CLASS)
    for ann in ordered:
        value = to_minc_index(ann["category"])
        for flat in ann["polygons"]:
            pts = np.asarray(flat, np.float64).reshape(-1, 2)
            if len(pts) < 3:
                continue
            # 3 fractional bits keep the sub-pixel polygon vertices.
            cv2.fillPoly(labels, [np.round(pts * 8).astype(np.int32)], int(value), lineType=cv2.LINE_8,
                         shift=3)
    return labels


class SmdraDataset:
    """Index of the SMDRA folder; `split` is 'train', 'holdout' or 'all'."""

    def __init__(self, root: str | Path, split: str = "all", *, holdout_every: int = HOLDOUT_EVERY,
                 read_depth: bool = True):
        self.root = Path(root)
        ann_path = self.root / "annotations.json"
        if not ann_path.is_file():
            raise FileNotFoundError(f"SMDRA root {self.root}: no annotations.json")
        if split not in ("train", "holdout", "all"):
            raise ValueError(f"split must be 'train', 'holdout' or 'all', got {split!r}")
        meta = json.loads(ann_path.read_text())
        images = sorted(meta["images"], key=lambda im: im["id"])
        self.split = split
        self.read_depth = read_depth
        self.records = [im for k, im in enumerate(images)
                        if split == "all" or (k % holdout_every == 0) == (split == "holdout")]

    def __len__(self) -> int:
        return len(self.records)

    @property
    def ids(self) -> list[str]:
        return [r["id"] for r in self.records]

    def __getitem__(self, index: int) -> SmdraSample:
        rec = self.records[index]
        bgr = cv2.imread(str(self.root / rec["rgb"]), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(f"SMDRA image {rec['id']}: cannot read {rec['rgb']}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        h, w = rgb.shape[:2]
        labels = rasterise(rec["annotations"], h, w)
        depth = None
        if self.read_depth and rec.get("depth"):
            depth = cv2.imread(str(self.root / rec["depth"]), cv2.IMREAD_UNCHANGED)
            if depth is None or depth.dtype != np.uint16:
                raise ValueError(f"SMDRA depth {rec['depth']}: expected a 16-bit PNG")
        cats = tuple(sorted({a["category"] for a in rec["annotations"]}))
        return SmdraSample(rec["id"], rgb, labels, depth, cats)
