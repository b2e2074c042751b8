"""The 23 MINC material classes (Bell et al. 2015) in MINC order, and a display palette.

Every model, map and message in matmap indexes classes in this order.
"""
from __future__ import annotations

MINC_CLASSES: tuple[str, ...] = (
    "brick", "carpet", "ceramic", "fabric", "foliage", "food", "glass", "hair",
    "leather", "metal", "mirror", "other", "painted", "paper", "plastic",
    "polishedstone", "skin", "sky", "stone", "tile", "wallpaper", "water", "wood",
)

# One distinguishable RGB colour per class (used for overlays, PLY colours and legends).
MINC_PALETTE: tuple[tuple[int, int, int], ...] = (
    (178, 34, 34),    # brick: firebrick
    (128, 0, 128),    # carpet: purple
    (240, 230, 140),  # ceramic: khaki
    (255, 105, 180),  # fabric: hot pink
    (34, 139, 34),    # foliage: forest green
    (255, 165, 0),    # food: orange
    (0, 255, 255),    # glass: cyan
    (101, 67, 33),    # hair: dark brown
    (139, 69, 19),    # leather: saddle brown
    (112, 128, 144),  # metal: slate grey
    (224, 255, 255),  # mirror: light cyan
    (64, 64, 64),     # other: dark grey
    (70, 130, 180),   # painted: steel blue
    (255, 250, 205),  # paper: lemon chiffon
    (255, 0, 0),      # plastic: red
    (199, 21, 133),   # polishedstone: medium violet red
    (255, 218, 185),  # skin: peach
    (135, 206, 235),  # sky: sky blue
    (169, 169, 169),  # stone: grey
    (0, 128, 128),    # tile: teal
    (218, 165, 32),   # wallpaper: goldenrod
    (0, 0, 255),      # water: blue
    (222, 184, 135),  # wood: burlywood
)

NUM_CLASSES = len(MINC_CLASSES)
IGNORE_INDEX = 255  # label value for "no label / ignore" in uint8 label maps

_INDEX = {name: i for i, name in enumerate(MINC_CLASSES)}


def class_index(name: str) -> int:
    """Index of a MINC class name; raises KeyError listing the valid names."""
    try:
        return _INDEX[name]
    except KeyError:
        raise KeyError(f"unknown material {name!r}; valid: {', '.join(MINC_CLASSES)}") from None


def palette_array(palette, num_classes: int):
    """uint8 [num_classes, 3] colours: `palette` (default MINC_PALETTE), a grey for classes past its end."""
    import numpy as np
    pal = np.asarray(MINC_PALETTE if palette is None else palette, dtype=np.uint8).reshape(-1, 3)
    if pal.shape[0] < num_classes:  # more classes than colours: repeat a grey
        pal = np.vstack([pal, np.full((num_classes - pal.shape[0], 3), 128, np.uint8)])
    return pal
