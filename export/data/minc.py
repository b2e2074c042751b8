"""MINC adapter (Bell et al. 2015), preprocessed as in the paper (Zhao, Sun, Stolkin 2020).

Formats (as the MINC release ships them):
- `categories.txt`: one class name per line; line k is label k.
- MINC-2500-style patch lists (`train.txt`, `validate.txt`, `test.txt`, or any CSV): lines
  `label,photo_id,x,y` with x, y the point's position normalised to 0..1 of the photo's
  width and height. Photos are `photos/<photo_id>.jpg`.
- MINC-S segments: `segments.txt` lines `label,photo_id,shape_id` and one binary PNG mask per
  segment, `segments/<photo_id>_<shape_id>.png` (non-zero = the segment), each covering only
  part of the photo.

Preprocessing: every photo is resized to 500x500; a patch of side s in {56, 156, 256, 356}
is centred on the labelled point and dropped when any of its pixels would fall outside the
500x500 image. The partial segment masks of one photo are merged into one full mask: pixels
claimed by two different materials become IGNORE (255), pixels claimed by none stay IGNORE.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from matmap.export.data.labels import IGNORE_INDEX, to_minc_index

PHOTO_SIZE = 500
PATCH_SIZES = (56, 156, 256, 356)


def read_categories(path: str | Path) -> list[str]:
    """categories.txt -> class names in label order."""
    names = [ln.strip() for ln in Path(path).read_text().splitlines() if ln.strip()]
    if not names:
        raise ValueError(f"{path}: no categories")
    return names


@dataclass(frozen=True)
class PatchPoint:
    label: int        # MINC index (via the category name)
    photo_id: str
    x: float          # normalised 0..1
    y: float


def _labelled_rows(path: str | Path, categories: list[str], columns: str):
    """Yield (line number, MINC index, other fields) of a `label,...` list file; blank lines
    skipped; a wrong field count or a label outside the categories raises ValueError naming
    the file and line. `columns` is the expected header, e.g. 'label,photo_id,x,y'."""
    width = columns.count(",") + 1
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) != width:
            raise ValueError(f"{path}:{n}: expected {columns!r}, got {line!r}")
        label = int(parts[0])
        if not 0 <= label < len(categories):
            raise ValueError(f"{path}:{n}: label {label} outside 0..{len(categories) - 1}")
        yield n, to_minc_index(categories[label]), parts[1:]


def read_patch_list(path: str | Path, categories: list[str]) -> list[PatchPoint]:
    """`label,photo_id,x,y` lines -> points; errors name the file and line."""
    points = []
    for n, label, (photo, x, y) in _labelled_rows(path, categories, "label,photo_id,x,y"):
        x, y = float(x), float(y)
        if not (0.0 <= x <= 1.0 and 0.0 <= y <= 1.0):
            raise ValueError(f"{path}:{n}: x, y must be normalised to 0..1, got {x}, {y}")
        points.append(PatchPoint(label, photo, x, y))
    return points


def load_photo(root: str | Path, photo_id: str) -> np.ndarray:
    """photos/<id>.jpg -> uint8 [500,500,3] RGB (the paper's fixed size)."""
    path = Path(root) / "photos" / f"{photo_id}.jpg"
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"MINC photo {photo_id}: cannot read {path}")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return cv2.resize(rgb, (PHOTO_SIZE, PHOTO_SIZE), interpolation=cv2.INTER_AREA)


def patch_box(x: float, y: float, size: int, image_size: int = PHOTO_SIZE) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) of the size x size patch centred on normalised (x, y), or None if any
    pixel would lie outside the image_size x image_size photo."""
    cx, cy = int(round(x * image_size)), int(round(y * image_size))
    x0, y0 = cx - size // 2, cy - size // 2
    x1, y1 = x0 + size, y0 + size
    if x0 < 0 or y0 < 0 or x1 > image_size or y1 > image_size:
        return None
    return x0, y0, x1, y1


def extract_patches(photo: np.ndarray, point: PatchPoint, sizes=PATCH_SIZES) -> dict[int, np.ndarray]:
    """size -> uint8 [s,s,3] patch for each size that fits inside the 500x500 photo."""
    out = {}
    for s in sizes:
        box = patch_box(point.x, point.y, s, photo.shape[0])
        if box is not None:
            x0, y0, x1, y1 = box
            out[s] = photo[y0:y1, x0:x1]
    return out


def read_segment_list(path: str | Path, categories: list[str]) -> dict[str, list[tuple[int, str]]]:
    """`label,photo_id,shape_id` lines -> photo_id -> [(MINC index, shape_id)]."""
    out: dict[str, list[tuple[int, str]]] = {}
    for _, label, (photo, shape) in _labelled_rows(path, categories, "label,photo_id,shape_id"):
        out.setdefault(photo, []).append((label, shape))
    return out


def merge_segments(masks: list[tuple[int, np.ndarray]], size: int = PHOTO_SIZE) -> np.ndarray:
    """[(MINC index, bool/uint8 mask [h,w])] -> uint8 [size,size] full label map.

    Each mask is resized (nearest) to size x size; a pixel claimed by exactly one material
    (one or more segments of it) takes that label; claimed by two materials or none -> 255.
    """
    labels = np.full((size, size), IGNORE_INDEX, np.uint8)
    conflict = np.zeros((size, size), bool)
    for label, mask in masks:
        m = cv2.resize(np.asarray(mask).astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST) > 0
        taken = labels != IGNORE_INDEX
        conflict |= m & taken & (labels != label)
        labels[m & ~taken] = label
    labels[conflict] = IGNORE_INDEX
    return labels


class MincSegments:
    """MINC-S: photo_id -> (rgb uint8 [500,500,3], merged labels uint8 [500,500])."""

    def __init__(self, root: str | Path, segment_list: str = "segments.txt",
                 categories: str = "categories.txt"):
        self.root = Path(root)
        self.categories = read_categories(self.root / categories)
        self.by_photo = read_segment_list(self.root / segment_list, self.categories)
        self.photo_ids = sorted(self.by_photo)

    def __len__(self) -> int:
        return len(self.photo_ids)

    def __getitem__(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        pid = self.photo_ids[index]
        masks = []
        for label, shape in self.by_photo[pid]:
            path = self.root / "segments" / f"{pid}_{shape}.png"
            m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if m is None:
                raise FileNotFoundError(f"MINC-S segment {pid}/{shape}: cannot read {path}")
            masks.append((label, m))
        return load_photo(self.root, pid), merge_segments(masks)


class MincPatches:
    """MINC patch list -> (patch uint8 [s,s,3], MINC index, size) for every fitting size."""

    def __init__(self, root: str | Path, patch_list: str = "test.txt", categories: str = "categories.txt",
                 sizes=PATCH_SIZES):
        self.root = Path(root)
        self.categories = read_categories(self.root / categories)
        self.points = read_patch_list(self.root / patch_list, self.categories)
        self.sizes = tuple(sizes)

    def __iter__(self):
        cache: dict[str, np.ndarray] = {}
        for p in self.points:
            if p.photo_id not in cache:
                cache.clear()
                cache[p.photo_id] = load_photo(self.root, p.photo_id)
            for s, patch in extract_patches(cache[p.photo_id], p, self.sizes).items():
                yield patch, p.label, s
