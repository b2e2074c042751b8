"""Markdown tables for MODEL_CARD.md from `matmap eval --out` results (metrics.json files),
so every number in the card is one that `matmap eval` printed.

    python -m export.train.card runs/default/eval/segmenter runs/default/eval/fcn ...
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def _pct(x: float) -> str:
    return f"{100 * x:.2f}"


def segmentation_table(results: dict[str, dict]) -> str:
    """One row per model: the four metrics; then per-class IoU / accuracy (Table 4 style)."""
    lines = ["| model | T | pixel acc | mean acc | mean IoU | fw IoU | images |", "|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['crf_iterations']} | {_pct(r['pixel_acc'])} | {_pct(r['mean_acc'])} | "
                     f"{_pct(r['mean_iou'])} | {_pct(r['fw_iou'])} | {r['images']} |")
    classes = list(next(iter(results.values()))["per_class"])
    lines += ["", "| class (IoU / accuracy %) | " + " | ".join(results) + " |",
              "|---|" + "---|" * len(results)]
    for c in classes:
        cells = [f"{_pct(r['per_class'][c]['iou'])} / {_pct(r['per_class'][c]['accuracy'])}"
                 if c in r["per_class"] else "-" for r in results.values()]
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def classification_table(results: dict[str, dict]) -> str:
    lines = ["| model | dataset | accuracy | mean class acc | samples |", "|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['dataset']} | {_pct(r['accuracy'])} | {_pct(r['mean_acc'])} | {r['samples']} |")
    for name, r in results.items():
        lines += ["", f"{name} on {r['dataset']}, per class:", "", "| class | accuracy % | samples |", "|---|---|---|"]
        lines += [f"| {c} | {_pct(v['accuracy'])} | {v['samples']} |" for c, v in r["per_class"].items()]
        if "accuracy_by_patch_size" in r:
            lines += ["", "| patch size (px) | accuracy % | patches |", "|---|---|---|"]
            lines += [f"| {s} | {_pct(a)} | {r['patches_by_size'][s]} |" for s, a in r["accuracy_by_patch_size"].items()]
    return "\n".join(lines)


def real_photo_table(results: dict[str, dict]) -> str:
    """`matmap eval minc2500|kth-tips` results: accuracy, mean class accuracy, ECE, mean
    confidence, samples per model; then accuracy per class."""
    lines = ["| model | dataset | split | accuracy | mean class acc | ECE (10 bins) | mean confidence | samples |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['dataset']} | {r['split']} | {_pct(r['accuracy'])} | {_pct(r['mean_acc'])} | "
                     f"{r['ece']:.4f} | {r['mean_confidence']:.3f} | {r['samples']} |")
    classes = sorted({c for r in results.values() for c in r["per_class"]})
    lines += ["", "| class (accuracy %, samples) | " + " | ".join(results) + " |", "|---|" + "---|" * len(results)]
    for c in classes:
        cells = [f"{_pct(r['per_class'][c]['accuracy'])} ({r['per_class'][c]['samples']})" if c in r["per_class"]
                 else "-" for r in results.values()]
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(folders: list[str]) -> None:
    results = {Path(f).name: json.loads((Path(f) / "metrics.json").read_text()) for f in folders}
    real = {k: v for k, v in results.items() if "ece" in v}
    if real:
        print(real_photo_table(real) + "\n")
    results = {k: v for k, v in results.items() if k not in real}
    seg = {k: v for k, v in results.items() if v["kind"] == "segmenter"}
    clf = {k: v for k, v in results.items() if v["kind"] == "classifier"}
    if seg:
        print(segmentation_table(seg) + "\n")
    if clf:
        print(classification_table(clf))


if __name__ == "__main__":
    main(sys.argv[1:])
