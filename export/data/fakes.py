"""Tiny datasets in the real on-disk formats (SMDRA, TrashNet, MINC, MINC-2500, KTH-TIPS), written for tests and
smoke runs. Every file is generated: coloured shapes with known labels, so tests can check
adapters against the truth they were drawn from.
"""
from __future__ import annotations

import json
import zipfile
from pathlib import Path

import cv2
import numpy as np

SMDRA_SIDE = 96
TRASHNET_W, TRASHNET_H = 96, 128   # portrait, like the real photos (384x512)
# A distinct colour per source class, so a mask can be checked against the drawing.
COLOURS = {"cardboard": (170, 120, 60), "carpet": (40, 40, 90), "concrete": (130, 130, 125),
           "grass": (40, 150, 40), "rubber": (20, 20, 20), "sand": (210, 190, 140),
           "stainless_steel": (180, 185, 195), "wood": (150, 90, 40), "glass": (40, 160, 160),
           "metal": (120, 120, 140), "paper": (230, 60, 60), "plastic": (200, 40, 200), "trash": (90, 60, 20)}
FLOOR = (205, 200, 185)


def _noise(rng, shape, amp=8):
    return rng.integers(-amp, amp + 1, shape)


def write_smdra(root: str | Path, n_images: int = 10, seed: int = 0) -> Path:
    """root/annotations.json + rgb/*.jpg + depth/*.png: a dish (circle, plastic) with a square
    sample of one SMDRA class on a floor. Polygons follow the real file's conventions."""
    root = Path(root)
    (root / "rgb").mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    samples = ["cardboard", "carpet", "concrete", "grass", "rubber", "sand", "stainless_steel", "wood"]
    images = []
    for k in range(n_images):
        iid = f"{k + 2:08d}"
        cat = samples[k % len(samples)]
        img = np.clip(np.full((SMDRA_SIDE, SMDRA_SIDE, 3), FLOOR) + _noise(rng, (SMDRA_SIDE, SMDRA_SIDE, 3)), 0, 255)
        cx, cy, r = SMDRA_SIDE // 2 + int(rng.integers(-8, 9)), SMDRA_SIDE // 2 + int(rng.integers(-8, 9)), 30
        ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
        dish = np.stack([cx + r * np.cos(ang), cy + r * np.sin(ang)], 1)
        half = 14
        square = np.array([[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half], [cx - half, cy + half]],
                          np.float64)
        img = img.astype(np.uint8)
        cv2.fillPoly(img, [np.round(dish).astype(np.int32)], (230, 225, 235))
        cv2.fillPoly(img, [np.round(square).astype(np.int32)], COLOURS[cat])
        cv2.imwrite(str(root / "rgb" / f"{iid}.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        depth = np.full((SMDRA_SIDE, SMDRA_SIDE), 5000, np.uint16)
        cv2.fillPoly(depth, [np.round(square).astype(np.int32)], 4800)
        cv2.imwrite(str(root / "depth" / f"{iid}.png"), depth)
        images.append({"id": iid, "rgb": f"rgb/{iid}.jpg", "depth": f"depth/{iid}.png", "width": SMDRA_SIDE,
                       "height": SMDRA_SIDE, "annotations": [
                           {"category": "plastic", "polygons": [dish.ravel().round(1).tolist()], "friction_coeff": 0.3},
                           {"category": cat, "polygons": [square.ravel().tolist()], "friction_coeff": 0.5}]})
    (root / "annotations.json").write_text(json.dumps({"source": "generated", "classes": samples + ["plastic"],
                                                       "images": images}))
    return root


def trashnet_box(k: int) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of object k in the portrait photo."""
    x0 = 14 + (k * 7) % 20
    y0 = 20 + (k * 11) % 30
    return x0, y0, x0 + 50, y0 + 60


def write_trashnet(root: str | Path, per_class: int = 3, seed: int = 0) -> Path:
    """root/{train,val}/<class>/<class>N.jpg on a white board + box_annotations_voc.zip whose
    boxes are written in the rotated 512x384-style landscape frame (as the real file is)."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    classes = ["cardboard", "glass", "metal", "paper", "plastic", "trash"]
    xmls = {}
    for split in ("train", "val"):
        for c in classes:
            if split == "val" and c == "trash":
                continue
            (root / split / c).mkdir(parents=True, exist_ok=True)
            for j in range(per_class):
                n = j + 1 + (100 if split == "val" else 0)
                k = len(xmls)
                img = np.clip(np.full((TRASHNET_H, TRASHNET_W, 3), 242) + _noise(rng, (TRASHNET_H, TRASHNET_W, 3), 4),
                              0, 255).astype(np.uint8)
                x0, y0, x1, y1 = trashnet_box(k)
                cv2.ellipse(img, ((x0 + x1) // 2, (y0 + y1) // 2), ((x1 - x0) // 2, (y1 - y0) // 2), 0, 0, 360, COLOURS[c], -1)
                cv2.imwrite(str(root / split / c / f"{c}{n}.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, 95])
                # photo = landscape frame rotated 90 degrees clockwise: frame (x, y) -> photo (fh - y, x)
                fw, fh = TRASHNET_H, TRASHNET_W
                xmls[f"annotations/{split}/{c}{n}.xml"] = voc_xml(f"{c}{n}.jpg", c, fw, fh,
                                                                  (y0, fh - x1, y1, fh - x0))
    with zipfile.ZipFile(root / "box_annotations_voc.zip", "w") as z:
        for name, text in xmls.items():
            z.writestr(name, text)
    return root


def voc_xml(filename: str, name: str, width: int, height: int, box: tuple[int, int, int, int]) -> str:
    x0, y0, x1, y1 = box
    return (f"<annotation><folder>{name}</folder><filename>{filename}</filename><size><width>{width}</width>"
            f"<height>{height}</height><depth>3</depth></size><object><name>{name}</name><bndbox>"
            f"<xmin>{x0}</xmin><ymin>{y0}</ymin><xmax>{x1}</xmax><ymax>{y1}</ymax></bndbox></object></annotation>")


def write_minc(root: str | Path, *, photo_size=(640, 480), seed: int = 0) -> dict:
    """MINC-format folder: categories.txt, photos/, test.txt patch list, segments.txt + segments/.

    Photo 'p0' (photo_size w x h): left half brick, right half wood, a glass square straddling
    the middle. Returns what was drawn (for tests)."""
    from matmap.mapper.classes import MINC_CLASSES

    root = Path(root)
    (root / "photos").mkdir(parents=True, exist_ok=True)
    (root / "segments").mkdir(parents=True, exist_ok=True)
    (root / "categories.txt").write_text("\n".join(MINC_CLASSES) + "\n")
    w, h = photo_size
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2] = (178, 34, 34)
    img[:, w // 2:] = (222, 184, 135)
    img[h // 3: 2 * h // 3, w // 2 - w // 8: w // 2 + w // 8] = (0, 255, 255)
    cv2.imwrite(str(root / "photos" / "p0.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    b, wd, g = MINC_CLASSES.index("brick"), MINC_CLASSES.index("wood"), MINC_CLASSES.index("glass")
    # points: one near the top-left corner (only the small patches fit), one at the centre
    (root / "test.txt").write_text(f"{b},p0,0.1,0.1\n{g},p0,0.5,0.5\n{wd},p0,0.9,0.5\n")
    left = np.zeros((h, w), np.uint8)
    left[:, : w // 2 + w // 16] = 255           # brick segment overlaps the wood segment by w/8
    right = np.zeros((h, w), np.uint8)
    right[:, w // 2 - w // 16:] = 255
    cv2.imwrite(str(root / "segments" / "p0_1.png"), left)
    cv2.imwrite(str(root / "segments" / "p0_2.png"), right)
    (root / "segments.txt").write_text(f"{b},p0,1\n{wd},p0,2\n")
    return {"brick": b, "wood": wd, "glass": g}


MINC2500_COLOURS = {"brick": (178, 34, 34), "carpet": (128, 0, 128), "ceramic": (240, 230, 140),
                    "fabric": (255, 105, 180)}
KTH_COLOURS = {"aluminium_foil": (200, 200, 210), "cotton": (250, 250, 240), "cracker": (220, 180, 100),
               "styrofoam": (245, 245, 255), "sponge": (230, 210, 60)}


def write_minc2500(root: str | Path, *, per_class: int = 14, side: int = 64, seed: int = 0) -> Path:
    """root/images/<class>/<class>_NNNNNN.jpg: the class colour on the central third, another
    class's colour around it (the label is the centre material, the border is context)."""
    rng = np.random.default_rng(seed)
    names = list(MINC2500_COLOURS)
    for k, name in enumerate(names):
        folder = Path(root) / "images" / name
        folder.mkdir(parents=True, exist_ok=True)
        for i in range(per_class):
            img = np.zeros((side, side, 3), np.int64)
            img[:] = MINC2500_COLOURS[names[(k + 1 + i) % len(names)]]
            a, b = side // 3, side - side // 3
            img[a:b, a:b] = MINC2500_COLOURS[name]
            img = np.clip(img + _noise(rng, img.shape), 0, 255).astype(np.uint8)
            cv2.imwrite(str(folder / f"{name}_{1000 + 7 * i:06d}.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return Path(root)


def write_kth_tips(root: str | Path, *, scales=range(1, 10), images_per_scale: int = 2, side: int = 48,
                   seed: int = 0) -> Path:
    """root/<class>/<sample>-scale_<s>_im_<i>_col.jpg: one colour (the material) per photo,
    brightness varying with the scale."""
    rng = np.random.default_rng(seed)
    for k, (name, colour) in enumerate(KTH_COLOURS.items()):
        folder = Path(root) / name
        folder.mkdir(parents=True, exist_ok=True)
        for s in scales:
            for i in range(1, images_per_scale + 1):
                img = np.full((side, side, 3), colour, np.int64) * (0.8 + 0.03 * s)
                img = np.clip(img + _noise(rng, img.shape), 0, 255).astype(np.uint8)
                cv2.imwrite(str(folder / f"{10 + k}-scale_{s}_im_{i}_col.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return Path(root)


def write_all(root: str | Path, seed: int = 0) -> Path:
    """root/smdra, root/trashnet, root/minc, root/minc2500, root/kth_tips (the layout of
    ../shared/data plus MINC)."""
    root = Path(root)
    write_smdra(root / "smdra", seed=seed)
    write_trashnet(root / "trashnet", seed=seed)
    write_minc(root / "minc", seed=seed)
    write_minc2500(root / "minc2500", seed=seed)
    write_kth_tips(root / "kth_tips", seed=seed)
    return root
