"""Composite heap scenes: weakly labelled objects pasted onto real backgrounds.

TrashNet gives objects with an image label and a derived mask, SMDRA gives samples (the
material in its petri dish) with polygon masks; pasted, overlapping, onto real backgrounds
(SMDRA's tile floor photos with their labels, or the brick / grass / gravel photos of
scikit-image), they make cluttered scenes with a label for every pixel: what the robot
sees when it looks down onto a heap of waste.

An object is (rgb uint8 [h,w,3], labels uint8 [h,w]) with 255 outside the object.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from matmap.export.data.labels import IGNORE_INDEX
from matmap.export.data.textures import TEXTURES, texture_label, texture_rgb


@dataclass
class ObjectBank:
    """Cut-out objects; `add` crops to the mask's bounding box."""
    objects: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    def add(self, rgb: np.ndarray, labels: np.ndarray) -> bool:
        ys, xs = np.nonzero(labels != IGNORE_INDEX)
        if len(ys) < 64:
            return False
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        self.objects.append((np.ascontiguousarray(rgb[y0:y1, x0:x1]), np.ascontiguousarray(labels[y0:y1, x0:x1])))
        return True

    def __len__(self) -> int:
        return len(self.objects)


def texture_background(size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A size x size background of one or two texture photos (a random straight seam)."""
    names = list(TEXTURES)
    first = names[int(rng.integers(len(names)))]
    rgb, labels = _texture_crop(first, size, rng)
    if rng.random() < 0.5:
        second = names[int(rng.integers(len(names)))]
        rgb2, lab2 = _texture_crop(second, size, rng)
        yy, xx = np.mgrid[:size, :size]
        a = rng.uniform(0, np.pi)
        side = (np.cos(a) * (xx - size / 2) + np.sin(a) * (yy - size / 2)) > rng.uniform(-0.3, 0.3) * size
        rgb[side], labels[side] = rgb2[side], lab2[side]
    return rgb, labels


def _texture_crop(name: str, size: int, rng: np.random.Generator):
    tex = texture_rgb(name, rng)
    scale = rng.uniform(0.35, 1.0)
    tex = cv2.resize(tex, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    reps = int(np.ceil(size / tex.shape[0])) + 1
    tiled = np.tile(tex, (reps, reps, 1))
    y0, x0 = (int(rng.integers(0, tex.shape[0])) for _ in range(2))
    rgb = np.ascontiguousarray(tiled[y0:y0 + size, x0:x0 + size])
    return rgb, np.full((size, size), texture_label(name), np.uint8)


def paste(scene_rgb: np.ndarray, scene_labels: np.ndarray, obj: tuple[np.ndarray, np.ndarray],
          rng: np.random.Generator, *, size_range=(0.2, 0.5)) -> None:
    """Paste one object in place: random size (fraction of the scene side), turn, flip, spot.

    Pixels of the object replace the scene's pixels and labels; the scene stays fully labelled
    where it was.
    """
    rgb, labels = obj
    side = scene_rgb.shape[0]
    target = rng.uniform(*size_range) * side
    s = target / max(rgb.shape[:2])
    size = (max(2, int(rgb.shape[1] * s)), max(2, int(rgb.shape[0] * s)))
    rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    labels = cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST)
    k = int(rng.integers(0, 4))
    rgb, labels = np.rot90(rgb, k), np.rot90(labels, k)
    if rng.random() < 0.5:
        rgb, labels = rgb[:, ::-1], labels[:, ::-1]
    h, w = labels.shape
    H, W = scene_labels.shape
    y0 = int(rng.integers(-h // 4, max(1, H - 3 * h // 4)))
    x0 = int(rng.integers(-w // 4, max(1, W - 3 * w // 4)))
    sy0, sx0 = max(0, y0), max(0, x0)
    sy1, sx1 = min(H, y0 + h), min(W, x0 + w)
    if sy1 <= sy0 or sx1 <= sx0:
        return
    o_rgb = rgb[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0]
    o_lab = labels[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0]
    m = o_lab != IGNORE_INDEX
    scene_rgb[sy0:sy1, sx0:sx1][m] = o_rgb[m]
    scene_labels[sy0:sy1, sx0:sx1][m] = o_lab[m]


def make_heap(bank: ObjectBank, rng: np.random.Generator, *, size: int,
              backgrounds: list[tuple[np.ndarray, np.ndarray]] | None = None,
              objects_range=(2, 7), texture_prob: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """One size x size heap scene: (rgb uint8 [size,size,3], labels uint8 [size,size]).

    Background: a texture photo (prob texture_prob) or a crop of one of `backgrounds`
    (e.g. SMDRA photos with their labels). Then 2-6 objects from `bank`, overlapping.
    """
    if not len(bank):
        raise ValueError("make_heap: the object bank is empty")
    if backgrounds and rng.random() >= texture_prob:
        bg_rgb, bg_lab = backgrounds[int(rng.integers(len(backgrounds)))]
        from matmap.export.data.augment import random_crop, rescale
        scale = size / min(bg_rgb.shape[:2]) * rng.uniform(1.0, 1.6)
        bg_rgb, bg_lab = rescale(bg_rgb, bg_lab, scale)
        rgb, labels = random_crop(bg_rgb, bg_lab, size, rng)
        rgb, labels = rgb.copy(), labels.copy()
    else:
        rgb, labels = texture_background(size, rng)
    for _ in range(int(rng.integers(*objects_range))):
        paste(rgb, labels, bank.objects[int(rng.integers(len(bank)))], rng)
    return rgb, labels
