"""Real-texture backgrounds from scikit-image's shipped photos (no download).

skimage.data.brick() -> brick, grass() -> foliage, gravel() -> stone. They are 512x512
grayscale photos; `texture_rgb` tints them (random per call) so the model learns the
texture, not one colour. matmap's demo scene (devkit/synthetic.py) is textured with the same
photos, so the default model knows those materials.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from matmap.export.data.labels import to_minc_index

TEXTURES = {"brick": "brick", "grass": "foliage", "gravel": "stone"}  # skimage name -> MINC name
# Plausible base tints (RGB multipliers) per texture; jitter is added on top.
_TINTS = {"brick": (1.25, 0.75, 0.6), "grass": (0.7, 1.15, 0.6), "gravel": (1.0, 0.97, 0.92)}


@lru_cache(maxsize=None)
def texture_gray(name: str) -> np.ndarray:
    """uint8 [512,512] photo from skimage.data."""
    import skimage.data

    if name not in TEXTURES:
        raise KeyError(f"unknown texture {name!r}; known: {', '.join(TEXTURES)}")
    img = getattr(skimage.data, name)()
    return img if img.ndim == 2 else img.mean(-1).astype(np.uint8)


def texture_label(name: str) -> int:
    return to_minc_index(TEXTURES[name])


def texture_rgb(name: str, rng: np.random.Generator, *, gray_prob: float = 0.3) -> np.ndarray:
    """uint8 [512,512,3]: the photo as gray RGB (prob gray_prob) or tinted with jitter."""
    g = texture_gray(name).astype(np.float32)
    if rng.random() < gray_prob:
        tint = np.ones(3, np.float32)
    else:
        tint = np.asarray(_TINTS[name], np.float32) * rng.uniform(0.85, 1.15, 3).astype(np.float32)
    return np.clip(g[..., None] * tint, 0, 255).astype(np.uint8)
