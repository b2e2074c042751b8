"""Augmentation on numpy arrays (uint8 RGB [H,W,3], uint8 labels [H,W], 255 = ignore).

Scale, flips, 90-degree turns (the robot looks down onto the heap, so there is no "up"),
crops and colour jitter (brightness, contrast, saturation, hue). All randomness comes from
the caller's numpy Generator, so a seed reproduces a run.
"""
from __future__ import annotations

import cv2
import numpy as np

from matmap.export.data.labels import IGNORE_INDEX


def rescale(rgb: np.ndarray, labels: np.ndarray | None, scale: float):
    h, w = rgb.shape[:2]
    size = (max(1, int(round(w * scale))), max(1, int(round(h * scale))))
    rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    if labels is not None:
        labels = cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST)
    return rgb, labels


def random_crop(rgb: np.ndarray, labels: np.ndarray | None, crop: int, rng: np.random.Generator,
                focus: np.ndarray | None = None):
    """crop x crop window; pads (rgb 0, labels IGNORE) when the image is smaller. focus (bool
    [H,W], optional): the window is centred (as far as the border allows) on one of its pixels."""
    h, w = rgb.shape[:2]
    ph, pw = max(0, crop - h), max(0, crop - w)
    if ph or pw:
        rgb = np.pad(rgb, ((0, ph), (0, pw), (0, 0)))
        if labels is not None:
            labels = np.pad(labels, ((0, ph), (0, pw)), constant_values=IGNORE_INDEX)
        h, w = rgb.shape[:2]
    y0 = int(rng.integers(0, h - crop + 1))
    x0 = int(rng.integers(0, w - crop + 1))
    if focus is not None and focus.any():
        ys, xs = np.nonzero(focus)
        k = int(rng.integers(len(ys)))
        y0 = int(np.clip(ys[k] - crop // 2, 0, h - crop))
        x0 = int(np.clip(xs[k] - crop // 2, 0, w - crop))
    rgb = rgb[y0:y0 + crop, x0:x0 + crop]
    return rgb, None if labels is None else labels[y0:y0 + crop, x0:x0 + crop]


def random_flip_turn(rgb: np.ndarray, labels: np.ndarray | None, rng: np.random.Generator, *, turns: bool = True):
    """Horizontal flip (p=0.5) and, if turns, a random multiple of 90 degrees."""
    if rng.random() < 0.5:
        rgb = rgb[:, ::-1]
        labels = None if labels is None else labels[:, ::-1]
    if turns:
        k = int(rng.integers(0, 4))
        rgb = np.rot90(rgb, k)
        labels = None if labels is None else np.rot90(labels, k)
    return np.ascontiguousarray(rgb), None if labels is None else np.ascontiguousarray(labels)


def color_jitter(rgb: np.ndarray, rng: np.random.Generator, *, brightness: float = 0.25,
                 contrast: float = 0.25, saturation: float = 0.25, hue_deg: float = 6.0) -> np.ndarray:
    """torchvision-style ColorJitter on uint8 RGB."""
    x = rgb.astype(np.float32)
    x *= rng.uniform(1 - brightness, 1 + brightness)
    mean = x.mean()
    x = (x - mean) * rng.uniform(1 - contrast, 1 + contrast) + mean
    gray = x.mean(-1, keepdims=True)
    x = (x - gray) * rng.uniform(1 - saturation, 1 + saturation) + gray
    x = np.clip(x, 0, 255).astype(np.uint8)
    if hue_deg:
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)
        shift = int(round(rng.uniform(-hue_deg, hue_deg) / 2))  # OpenCV hue is 0..179
        hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + shift) % 180).astype(np.uint8)
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return x


def augment_segmentation(rgb, labels, rng, *, crop: int, scale_range=(0.5, 1.0), focus=None):
    """Scale -> crop (centred on a `focus` pixel if given) -> flip/turn -> colour jitter;
    returns (rgb [crop,crop,3], labels [crop,crop])."""
    scale = float(rng.uniform(*scale_range))
    rgb, labels = rescale(rgb, labels, scale)
    if focus is not None:
        focus = cv2.resize(focus.astype(np.uint8), (labels.shape[1], labels.shape[0]),
                           interpolation=cv2.INTER_NEAREST) > 0
    rgb, labels = random_crop(rgb, labels, crop, rng, focus)
    rgb, labels = random_flip_turn(rgb, labels, rng)
    return color_jitter(rgb, rng), labels


def augment_classification(rgb, rng, *, size: int, scale_range=(0.8, 1.0), turns: bool = False):
    """Random-area crop (fraction of the side in scale_range) -> resize to size -> flip -> jitter."""
    h, w = rgb.shape[:2]
    f = float(rng.uniform(*scale_range))
    ch, cw = max(1, int(h * f)), max(1, int(w * f))
    y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    rgb = cv2.resize(rgb[y0:y0 + ch, x0:x0 + cw], (size, size), interpolation=cv2.INTER_AREA)
    rgb, _ = random_flip_turn(rgb, None, rng, turns=turns)
    return color_jitter(rgb, rng)
