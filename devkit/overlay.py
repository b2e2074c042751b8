"""Pictures of label maps: colour overlays and side-by-side panels with a legend.

Used by the demo and `matmap segment --out`; matplotlib (Agg) draws the legend.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from matmap.mapper.classes import IGNORE_INDEX


def colorize(labels: np.ndarray, palette: Sequence[Sequence[int]]) -> np.ndarray:
    """uint8 [H,W] class indices -> uint8 [H,W,3] RGB; IGNORE_INDEX (and unknown) -> black."""
    lut = np.zeros((256, 3), np.uint8)
    lut[: len(palette)] = np.asarray(palette, np.uint8)
    return lut[labels]


def blend(rgb: np.ndarray, labels: np.ndarray, palette: Sequence[Sequence[int]],
          alpha: float = 0.55) -> np.ndarray:
    """Label colours over the photo; ignored pixels keep the photo."""
    colour = colorize(labels, palette).astype(np.float32)
    out = rgb.astype(np.float32)
    mask = labels != IGNORE_INDEX
    out[mask] = (1 - alpha) * out[mask] + alpha * colour[mask]
    return out.clip(0, 255).astype(np.uint8)


def save_panels(path: Path, panels: Sequence[tuple[str, np.ndarray]], *,
                class_names: Sequence[str], palette: Sequence[Sequence[int]],
                legend_labels: Sequence[np.ndarray] = (), title: str = "") -> Path:
    """Save RGB panels side by side with a legend of the classes present in legend_labels."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    present: set[int] = set()
    for labels in legend_labels:
        present.update(int(v) for v in np.unique(labels) if v != IGNORE_INDEX and v < len(class_names))
    columns = 8
    rows = -(-len(present) // columns)
    legend_h = 0.32 * rows  # inches
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.0 + legend_h), squeeze=False)
    for ax, (name, image) in zip(axes[0], panels):
        ax.imshow(image)
        ax.set_title(name, fontsize=11)
        ax.axis("off")
    handles = [Patch(facecolor=np.asarray(palette[i]) / 255.0, edgecolor="black", label=class_names[i])
               for i in sorted(present)]
    if handles:
        fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), columns), fontsize=10,
                   frameon=False)
    if title:
        fig.suptitle(title, fontsize=12)
    fig.tight_layout(rect=(0, (legend_h + 0.1) / (4.0 + legend_h) if handles else 0, 1, 0.95 if title else 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
