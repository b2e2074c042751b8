"""Source-dataset class names -> MINC's 23 classes (the order of `mapper.classes`).

Every adapter in `export.data` emits MINC indices (uint8, 255 = ignore) so one model, one
metric and one confusion matrix serve all datasets.
"""
from __future__ import annotations

from matmap.mapper.classes import IGNORE_INDEX, MINC_CLASSES, NUM_CLASSES, class_index

# The mapping, one line per source name (TrashNet + SMDRA + texture backgrounds).
SOURCE_TO_MINC: dict[str, str] = {
    # TrashNet
    "glass": "glass",
    "paper": "paper",
    "cardboard": "paper",
    "plastic": "plastic",
    "metal": "metal",
    "trash": "other",
    # SMDRA
    "stainless_steel": "metal",
    "rubber": "other",
    "carpet": "carpet",
    "grass": "foliage",
    "wood": "wood",
    "concrete": "stone",
    "sand": "stone",
    "floor": "tile",
    # scikit-image texture photos used as backgrounds
    "brick": "brick",
    "foliage": "foliage",
    "gravel": "stone",
    "stone": "stone",
    "tile": "tile",
}

__all__ = ["IGNORE_INDEX", "MINC_CLASSES", "NUM_CLASSES", "SOURCE_TO_MINC", "to_minc_index",
           "to_minc_name"]


def to_minc_name(source_name: str) -> str:
    """MINC name of a source class (MINC names map to themselves); KeyError names the input."""
    if source_name in SOURCE_TO_MINC:
        return SOURCE_TO_MINC[source_name]
    if source_name in MINC_CLASSES:
        return source_name
    raise KeyError(f"no MINC mapping for source class {source_name!r}; known: "
                   f"{', '.join(sorted(SOURCE_TO_MINC))}")


def to_minc_index(source_name: str) -> int:
    """MINC index (0..22) of a source class."""
    return class_index(to_minc_name(source_name))
