"""`matmap eval frames`: what the segmenter sees on the real RGB-D frames of ../shared/data/rgbd.

One row per frame (TUM, NYU, SUN RGB-D office frames; a Redwood living-room frame): the
photo, the label overlay, and the overlay kept only where the model is sure (confidence >=
`uncertain_below`; the rest greyed), with the classes covering >= 2% of the frame and their
mean confidence in the row title. The segmenter runs as the service runs it: the frame
resized to `size` x `size`, labels resized back (nearest).
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from matmap.export.evaluate import OnnxModel
from matmap.mapper.classes import MINC_PALETTE

FRAMES = (("TUM RGB-D", "single_frames/TUM_color.png"), ("NYU Depth v2", "single_frames/NYU_color.ppm"),
          ("SUN RGB-D", "single_frames/SUN_color.jpg"), ("Redwood living room (rendered)",
                                                          "redwood_livingroom/color/00000.jpg"))
MIN_SHARE = 0.02


def segment_frame(model: OnnxModel, rgb: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(labels uint8 [H,W], confidence float32 [H,W]) at the frame's size."""
    x = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
    labels, probs = model.session.run(["labels", "probs"], {"image": x[None]})
    h, w = rgb.shape[:2]
    lab = cv2.resize(labels[0], (w, h), interpolation=cv2.INTER_NEAREST)
    conf = cv2.resize(probs[0].max(axis=0), (w, h), interpolation=cv2.INTER_LINEAR)
    return lab, conf


def frame_summary(labels: np.ndarray, confidence: np.ndarray, classes) -> list[dict]:
    """Classes covering >= MIN_SHARE of the frame: share of pixels and mean confidence, largest first."""
    out = []
    counts = np.bincount(labels.ravel(), minlength=len(classes))
    for c in np.argsort(-counts):
        share = counts[c] / labels.size
        if share < MIN_SHARE:
            break
        out.append({"class": classes[c], "share": round(float(share), 4),
                    "mean_confidence": round(float(confidence[labels == c].mean()), 4)})
    return out


def write_frame_panel(model_path: str | Path, rgbd_root: str | Path, out: str | Path, *, size: int = 500,
                      uncertain_below: float = 0.5) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from matmap.devkit.overlay import blend

    model = OnnxModel(model_path)
    if model.kind != "segmenter":
        raise ValueError(f"--model {model_path}: not a segmenter (no labels output)")
    rgbd_root = Path(rgbd_root)
    rows = []
    for name, rel in FRAMES:
        path = rgbd_root / rel
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(f"--rgbd: cannot read {path}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        labels, conf = segment_frame(model, rgb, size)
        rows.append((name, rgb, labels, conf))
    palette = MINC_PALETTE if len(model.classes) == len(MINC_PALETTE) else [(128, 128, 128)] * len(model.classes)
    fig, axes = plt.subplots(len(rows), 3, figsize=(12.5, 3.3 * len(rows) + 0.8), squeeze=False)
    summary, present = {}, set()
    for r, (name, rgb, labels, conf) in enumerate(rows):
        over = blend(rgb, labels, palette)
        sure = over.copy()
        grey = conf < uncertain_below
        sure[grey] = (0.35 * rgb[grey].mean(axis=-1, keepdims=True) + 120).astype(np.uint8)
        rows_summary = frame_summary(labels, conf, model.classes)
        summary[name] = {"classes": rows_summary, "mean_confidence": round(float(conf.mean()), 4),
                         "share_below_threshold": round(float(grey.mean()), 4)}
        present.update(int(v) for v in np.unique(labels))
        text = ", ".join(f"{c['class']} {100 * c['share']:.0f}% (p {c['mean_confidence']:.2f})" for c in rows_summary[:4])
        for c, (img, title) in enumerate(((rgb, name), (over, "labels: " + text),
                                          (sure, f"confidence >= {uncertain_below:g} "
                                                 f"({100 * (1 - grey.mean()):.0f}% of pixels)"))):
            axes[r, c].imshow(img)
            axes[r, c].set_title(title, fontsize=8)
            axes[r, c].axis("off")
    handles = [Patch(facecolor=np.asarray(palette[i]) / 255.0, edgecolor="black", label=model.classes[i])
               for i in sorted(present) if i < len(model.classes)]
    fig.legend(handles=handles, loc="lower center", ncol=min(8, max(1, len(handles))), fontsize=9, frameon=False)
    own = sorted(json.loads(model.metadata.get("class_temperatures") or "{}").values())
    temperature = f"T per class {own[0]:g}-{own[-1]:g}" if own else f"T={model.metadata.get('temperature', '1')}"
    fig.suptitle(f"{Path(model_path).name} ({temperature}) on real RGB-D frames, "
                 f"{size}x{size} working size", fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return {"model": str(model_path), "out": str(out), "frames": summary}
