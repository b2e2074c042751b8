"""TrashNet adapter: image-level labels (weak), VOC boxes, object masks.

Layout: `train/<class>/*.jpg`, `val/<class>/*.jpg` (RGB photos on a white board, 384 wide x
512 high here) and `box_annotations_voc.zip` (`annotations/{train,test}/<name>.xml`).

Box orientation: the XML files say 512x384 (landscape) while the photos are portrait, i.e.
the photos were rotated after the boxes were drawn. `resolve_box` tries the box as written and
the two 90-degree rotations that map the XML frame onto the photo, and keeps the one whose box
agrees best (IoU) with the photo's non-white foreground. Measured on every 23rd train
photo: median best IoU 0.43, so many boxes belong to other crops of the photos; a box is
used only when its IoU >= 0.5, else the mask comes from the whole photo. `object_mask` then segments the
object inside the box from the white background: a colour distance to the board colour,
estimated from the image border, thresholded by Otsu, cleaned and reduced to its largest
component with holes filled.
"""
from __future__ import annotations

import re
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from matmap.export.data.labels import to_minc_index

TRASHNET_CLASSES = ("cardboard", "glass", "metal", "paper", "plastic", "trash")
BOX_ZIP = "box_annotations_voc.zip"


@dataclass(frozen=True)
class VocBox:
    """A box as written in the XML: frame size and corners (pixels, inclusive-exclusive)."""
    frame_width: int
    frame_height: int
    xmin: float
    ymin: float
    xmax: float
    ymax: float


def parse_voc(xml_text: str) -> tuple[str, list[VocBox]]:
    """VOC XML -> (filename, boxes). Raises ValueError naming the missing field."""
    root = ET.fromstring(xml_text)
    fname = root.findtext("filename")
    size = root.find("size")
    if fname is None or size is None:
        raise ValueError("VOC XML: missing <filename> or <size>")
    fw, fh = int(float(size.findtext("width"))), int(float(size.findtext("height")))
    boxes = []
    for obj in root.iter("object"):
        bb = obj.find("bndbox")
        if bb is None:
            raise ValueError(f"VOC XML {fname}: <object> without <bndbox>")
        boxes.append(VocBox(fw, fh, *(float(bb.findtext(k)) for k in ("xmin", "ymin", "xmax", "ymax"))))
    return fname, boxes


def load_boxes(zip_path: str | Path) -> dict[str, list[VocBox]]:
    """filename (e.g. 'glass12.jpg') -> boxes, from box_annotations_voc.zip."""
    out: dict[str, list[VocBox]] = {}
    with zipfile.ZipFile(zip_path) as z:
        for name in z.namelist():
            if name.endswith(".xml"):
                fname, boxes = parse_voc(z.read(name).decode("utf-8", "replace"))
                out[Path(fname).name] = boxes
    return out


def _candidates(box: VocBox, height: int, width: int) -> list[tuple[str, np.ndarray]]:
    """Box corners (x0, y0, x1, y1) in photo pixels under each plausible orientation."""
    b = np.array([box.xmin, box.ymin, box.xmax, box.ymax], np.float64)
    out = []
    if (box.frame_width, box.frame_height) == (width, height) or box.frame_width <= 0:
        out.append(("as-is", b))
    if (box.frame_width, box.frame_height) == (height, width):
        fw, fh = box.frame_width, box.frame_height
        # the four maps of a fw x fh frame onto an fh x fw photo (two rotations, two transposes)
        out.append(("cw", np.array([fh - b[3], b[0], fh - b[1], b[2]])))          # (x,y)->(fh-y, x)
        out.append(("ccw", np.array([b[1], fw - b[2], b[3], fw - b[0]])))         # (x,y)->(y, fw-x)
        out.append(("transpose", np.array([b[1], b[0], b[3], b[2]])))             # (x,y)->(y, x)
        out.append(("antitranspose", np.array([fh - b[3], fw - b[2], fh - b[1], fw - b[0]])))
    if not out:
        out.append(("as-is", b))
    return out


def foreground(rgb: np.ndarray, board: np.ndarray | None = None) -> np.ndarray:
    """bool [H,W]: pixels that are not the white board.

    `board` (bool [H,W]) marks pixels known to be board (e.g. outside the object's box); their
    median colour is the board model when they are >= 5% of the image. Otherwise the board is
    taken as bright and unsaturated (HSV S < 45 and V > 150), which holds for TrashNet's
    white board even when the object fills the frame.
    """
    if board is not None and board.mean() >= 0.05:
        lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB).astype(np.float32)
        dist = np.linalg.norm(lab - np.median(lab[board], 0), axis=-1)
        dist8 = np.clip(dist * 4, 0, 255).astype(np.uint8)
        thr, _ = cv2.threshold(cv2.GaussianBlur(dist8, (5, 5), 0), 0, 255,
                               cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        return dist8 > max(thr, 40)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    return ~((hsv[..., 1] < 45) & (hsv[..., 2] > 150))


def _iou(box: np.ndarray, mask: np.ndarray) -> float:
    h, w = mask.shape
    x0, y0, x1, y1 = np.clip(np.round(box), 0, [w, h, w, h]).astype(int)
    inside = int(mask[y0:y1, x0:x1].sum())
    area = max(0, x1 - x0) * max(0, y1 - y0)
    union = area + int(mask.sum()) - inside
    return inside / union if union else 0.0


BOX_MIN_IOU = 0.5  # a box that agrees less with the photo's foreground is not used


def resolve_box(box: VocBox, rgb: np.ndarray) -> tuple[np.ndarray, str, float]:
    """(x0, y0, x1, y1) int in the photo's pixels, the orientation chosen, and its IoU with
    the photo's non-white foreground (the agreement check)."""
    h, w = rgb.shape[:2]
    fg = foreground(rgb)
    scored = [(name, b, _iou(b, fg)) for name, b in _candidates(box, h, w)]
    name, b, iou = max(scored, key=lambda c: c[2])
    x0, y0, x1, y1 = np.clip(np.round(b), 0, [w, h, w, h]).astype(int)
    return np.array([x0, y0, x1, y1]), name, iou


def object_mask(rgb: np.ndarray, box_xyxy: np.ndarray | None = None) -> np.ndarray:
    """bool [H,W]: the object, from the non-white pixels inside the box (whole image if None)."""
    h, w = rgb.shape[:2]
    inside = np.ones((h, w), bool)
    if box_xyxy is not None:
        x0, y0, x1, y1 = box_xyxy
        inside[:] = False
        inside[y0:y1, x0:x1] = True
    fg = foreground(rgb, ~inside if box_xyxy is not None else None) & inside
    m = fg.astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, kernel)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, kernel)
    n, comp, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return np.zeros((h, w), bool)
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    m = (comp == largest).astype(np.uint8)
    # fill holes: flood the background from the border, everything not reached is object
    flood = np.pad(m, 1)
    ff_mask = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(flood, ff_mask, (0, 0), 2)
    return flood[1:-1, 1:-1] != 2


@dataclass(frozen=True)
class TrashnetItem:
    path: Path
    source_class: str
    label: int  # MINC index


# The calib split: inside train/, per class in natural name order, position k with
# k % CALIB_EVERY == CALIB_OFFSET (the MINC-2500 rule, export/data/image_folders.py).
CALIB_EVERY, CALIB_OFFSET = 7, 3
SPLITS = ("train", "train-calib", "calib", "val")


def trashnet_split_of(position: int) -> str:
    """'calib' or 'train-calib' for the file at `position` (0-based, natural name order in its
    class folder under train/)."""
    return "calib" if position % CALIB_EVERY == CALIB_OFFSET else "train-calib"


class TrashnetDataset:
    """Image-level labels of one split, MINC-indexed, in class then natural name order.

    Splits: 'val' (the source's val/ folder, the reported one); 'train' (the whole train/
    folder: what the lab stages and the FCN's composite heaps learn from, none of which is
    scored on TrashNet, and the shipped classifier); 'calib' (every 7th photo of train/, for
    decisions about the patch classifier) and 'train-calib' (train/ without calib: what the
    classifier learns from when RealContextConfig.cls_trashnet_split holds calib out)."""

    def __init__(self, root: str | Path, split: str):
        self.root = Path(root)
        if split not in SPLITS:
            raise ValueError(f"split must be one of {', '.join(SPLITS)}; got {split!r}")
        folder = self.root / ("val" if split == "val" else "train")
        if not folder.is_dir():
            raise FileNotFoundError(f"TrashNet root {self.root}: no {folder.name}/ folder")
        self.items = [TrashnetItem(p, c, to_minc_index(c))
                      for c in TRASHNET_CLASSES if (folder / c).is_dir()
                      for k, p in enumerate(sorted((folder / c).glob("*.jpg"), key=_natural))
                      if split in ("train", "val") or trashnet_split_of(k) == split]
        if not self.items:
            raise FileNotFoundError(f"TrashNet {folder}: no <class>/*.jpg images")
        self._boxes: dict[str, list[VocBox]] | None = None

    def __len__(self) -> int:
        return len(self.items)

    def read(self, index: int) -> np.ndarray:
        """uint8 [H,W,3] RGB."""
        bgr = cv2.imread(str(self.items[index].path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(f"TrashNet: cannot read {self.items[index].path}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def boxes(self, index: int) -> list[VocBox]:
        if self._boxes is None:
            zp = self.root / BOX_ZIP
            self._boxes = load_boxes(zp) if zp.is_file() else {}
        return self._boxes.get(self.items[index].path.name, [])

    def mask(self, index: int, rgb: np.ndarray | None = None) -> np.ndarray:
        """bool [H,W] object mask.

        Inside the orientation-checked box when the box agrees with the photo (IoU >=
        BOX_MIN_IOU with the non-white foreground); otherwise (no box, or a box drawn on a
        different crop of the photo, which is common in this copy) the largest non-white
        region of the whole photo.
        """
        rgb = self.read(index) if rgb is None else rgb
        resolved = [resolve_box(b, rgb) for b in self.boxes(index)]
        good = [r[0] for r in resolved if r[2] >= BOX_MIN_IOU]
        if not good:
            return object_mask(rgb)
        r = np.array(good)
        union = np.array([r[:, 0].min(), r[:, 1].min(), r[:, 2].max(), r[:, 3].max()])
        return object_mask(rgb, union)


def _natural(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]
