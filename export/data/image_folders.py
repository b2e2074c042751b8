"""Real photo folders with one material per image (or per patch centre): MINC-2500 and KTH-TIPS.

Both adapters emit `LabelledImage`s with MINC indices and a fixed split by file name, so
training never sees a validation or calibration image:

- **MINC-2500** (Bell et al. 2015), `images/<class>/<class>_NNNNNN.jpg`: the label is the
  material at the patch *centre*; the borders are context. Split per class, files in name
  order: position k with k % 7 == 0 -> "val", k % 7 == 3 -> "calib" (temperature fitting),
  the rest -> "train".
- **KTH-TIPS** (Hayman et al. 2004), `<class>/<sample>-scale_<s>_im_<i>_col.jpg`: the whole
  photo is one material. The 9 images of one scale are the same sample under 3 poses x 3
  lights, so an interleaved split would put near-copies on both sides; the split is by the
  scale in the file name instead: scales 3 and 7 -> "val", scale 5 -> "calib", the other six
  -> "train". KTH class names map into MINC names by `KTH_TO_MINC`.

Errors name the path: a missing root or class folder, a class name with no MINC mapping, a
file name that does not follow the layout.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from matmap.export.data.labels import MINC_CLASSES, to_minc_index

SPLITS = ("train", "val", "calib", "all")
MINC2500_EVERY = 7
MINC2500_VAL_OFFSET, MINC2500_CALIB_OFFSET = 0, 3
KTH_VAL_SCALES, KTH_CALIB_SCALES = frozenset({3, 7}), frozenset({5})

# The README's mapping of the KTH-TIPS classes into MINC names.
KTH_TO_MINC: dict[str, str] = {
    "aluminium_foil": "metal",
    "brown_bread": "food",
    "corduroy": "fabric",
    "cotton": "fabric",
    "cracker": "food",
    "linen": "fabric",
    "orange_peel": "food",
    "sandpaper": "other",
    "sponge": "other",
    "styrofoam": "plastic",
}

_MINC_NAME = re.compile(r"^(?P<cls>[a-z]+)_(?P<num>\d+)\.jpg$")
_KTH_NAME = re.compile(r"^(?P<sample>\d+[a-z]?)-scale_(?P<scale>\d+)_im_(?P<im>\d+)_col\.jpg$")


@dataclass(frozen=True)
class LabelledImage:
    path: Path
    label: int            # MINC index 0..22
    source_class: str     # the dataset's own class name


def read_rgb(path: str | Path) -> np.ndarray:
    """uint8 [H,W,3] RGB; FileNotFoundError naming the path when it cannot be decoded."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}; got {split!r}")


def _class_folders(root: Path, what: str) -> list[Path]:
    if not root.is_dir():
        raise FileNotFoundError(f"{what} root {root}: not a folder")
    folders = sorted(p for p in root.iterdir() if p.is_dir())
    if not folders:
        raise FileNotFoundError(f"{what} root {root}: no <class>/ folders")
    return folders


def minc2500_split_of(position: int) -> str:
    """Split of the file at `position` (0-based, name order within its class)."""
    k = position % MINC2500_EVERY
    return "val" if k == MINC2500_VAL_OFFSET else "calib" if k == MINC2500_CALIB_OFFSET else "train"


def kth_split_of(scale: int) -> str:
    return "val" if scale in KTH_VAL_SCALES else "calib" if scale in KTH_CALIB_SCALES else "train"


class Minc2500Patches:
    """MINC-2500 patches of one split; `items` in class then name order, `read(i)` -> RGB uint8."""

    def __init__(self, root: str | Path, split: str = "val"):
        _check_split(split)
        self.root = Path(root)
        images = self.root / "images" if (self.root / "images").is_dir() else self.root
        self.items: list[LabelledImage] = []
        for folder in _class_folders(images, "MINC-2500"):
            if folder.name not in MINC_CLASSES:
                raise ValueError(f"MINC-2500 {folder}: {folder.name!r} is not a MINC class "
                                 f"({', '.join(MINC_CLASSES)})")
            files = sorted(folder.glob("*.jpg"))
            for pos, path in enumerate(files):
                m = _MINC_NAME.match(path.name)
                if m is None or m["cls"] != folder.name:
                    raise ValueError(f"MINC-2500 {path}: expected {folder.name}_NNNNNN.jpg")
                if split in ("all", minc2500_split_of(pos)):
                    self.items.append(LabelledImage(path, to_minc_index(folder.name), folder.name))
        if not self.items:
            raise FileNotFoundError(f"MINC-2500 {images}: no <class>/<class>_NNNNNN.jpg files in split {split!r}")

    def __len__(self) -> int:
        return len(self.items)

    def read(self, index: int) -> np.ndarray:
        return read_rgb(self.items[index].path)


class KthTips:
    """KTH-TIPS photos of one split (by scale, see the module docstring), MINC-indexed."""

    def __init__(self, root: str | Path, split: str = "val"):
        _check_split(split)
        self.root = Path(root)
        self.items: list[LabelledImage] = []
        for folder in _class_folders(self.root, "KTH-TIPS"):
            if folder.name not in KTH_TO_MINC:
                raise ValueError(f"KTH-TIPS {folder}: no MINC mapping for class {folder.name!r}; known: "
                                 f"{', '.join(sorted(KTH_TO_MINC))}")
            label = to_minc_index(KTH_TO_MINC[folder.name])
            for path in sorted(folder.glob("*.jpg")):
                m = _KTH_NAME.match(path.name)
                if m is None:
                    raise ValueError(f"KTH-TIPS {path}: expected <sample>-scale_<s>_im_<i>_col.jpg")
                if split in ("all", kth_split_of(int(m["scale"]))):
                    self.items.append(LabelledImage(path, label, folder.name))
        if not self.items:
            raise FileNotFoundError(f"KTH-TIPS {self.root}: no <class>/*-scale_*_im_*_col.jpg files in split {split!r}")

    def __len__(self) -> int:
        return len(self.items)

    def read(self, index: int) -> np.ndarray:
        return read_rgb(self.items[index].path)
