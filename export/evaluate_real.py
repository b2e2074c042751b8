"""Real-photo evaluation with onnxruntime (no torch): MINC-2500 patches and KTH-TIPS photos.

Segmenter: **patch-centre accuracy**, the majority label of the central third of the label
map (MINC-2500 labels only the centre material; KTH-TIPS photos are one material, scored the
same way); its confidence is the largest class of the central third's mean probability, and
the expected calibration error (10 equal-width bins) compares that confidence with whether the
mean's argmax is right. Classifier: accuracy and ECE of its `probs` on the whole patch at
`size` (default 192, its training size).

Splits are the fixed ones of export/data/image_folders.py ("val" by default; "calib" holds
the images the temperature was fitted on and is never reported as a result).
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from matmap.export.evaluate import DEFAULT_CLASSIFIER_SIZE, OnnxModel, _progress, plot_confusion
from matmap.export.metrics import calibration_bins, classification_metrics, expected_calibration_error

REAL_DATASETS = ("minc2500", "kth-tips")
ECE_BINS = 10


def open_real_dataset(dataset: str, root: str | Path, split: str = "val"):
    from matmap.export.data.image_folders import KthTips, Minc2500Patches

    if dataset == "minc2500":
        return Minc2500Patches(root, split)
    if dataset == "kth-tips":
        return KthTips(root, split)
    raise ValueError(f"dataset must be one of {', '.join(REAL_DATASETS)}; got {dataset!r}")


def centre_third(array: np.ndarray) -> np.ndarray:
    """The central third (both axes) of [..., H, W]."""
    h, w = array.shape[-2:]
    return array[..., h // 3:h - h // 3, w // 3:w - w // 3]


def segmenter_centre(model: OnnxModel, rgb: np.ndarray) -> tuple[int, np.ndarray]:
    """(majority label of the central third, mean probabilities [C] of the central third)."""
    labels, probs = model.session.run(["labels", "probs"], {"image": rgb[None]})
    centre = centre_third(labels[0]).ravel()
    majority = int(np.bincount(centre, minlength=probs.shape[1]).argmax())
    return majority, centre_third(probs[0]).mean(axis=(1, 2))


def evaluate_real(model: OnnxModel, dataset: str, root: str | Path, *, split: str = "val",
                  size: int | None = None, batch: int = 16) -> dict:
    """Metrics of one model on one real dataset split (see the module docstring)."""
    ds = open_real_dataset(dataset, root, split)
    n = len(model.classes)
    cm = np.zeros((n, n), np.int64)
    conf, correct, mean_probs, truths = [], [], [], []
    if model.kind == "segmenter":
        for i in _progress(range(len(ds)), f"eval {dataset}"):
            rgb = ds.read(i)
            if size:
                rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
            majority, mean = segmenter_centre(model, rgb)
            truth = ds.items[i].label
            cm[truth, majority] += 1
            conf.append(float(mean.max()))
            correct.append(int(mean.argmax()) == truth)
            mean_probs.append(mean)
            truths.append(truth)
    else:
        side = size or DEFAULT_CLASSIFIER_SIZE
        for k in _progress(range(0, len(ds), batch), f"eval {dataset}"):
            idx = range(k, min(k + batch, len(ds)))
            x = np.stack([cv2.resize(ds.read(i), (side, side), interpolation=cv2.INTER_AREA) for i in idx])
            (probs,) = model.session.run(["probs"], {"image": x})
            for i, p in zip(idx, probs):
                truth = ds.items[i].label
                cm[truth, int(p.argmax())] += 1
                conf.append(float(p.max()))
                correct.append(int(p.argmax()) == truth)
                mean_probs.append(p)
                truths.append(truth)
    conf_a, correct_a = np.asarray(conf), np.asarray(correct, bool)
    result = classification_metrics(cm, model.classes)
    truths_a = np.asarray(truths)
    result.update({
        "samples": len(ds), "input_size": size or ("native" if model.kind == "segmenter" else DEFAULT_CLASSIFIER_SIZE),
        "metric": "patch-centre majority of the central third" if model.kind == "segmenter" else "image accuracy",
        "ece": expected_calibration_error(conf_a, correct_a, ECE_BINS),
        "mean_confidence": float(conf_a.mean()),
        "confidence_accuracy": float(correct_a.mean()),
        "nll": float(-np.mean(np.log(np.maximum(np.asarray(mean_probs)[np.arange(len(truths_a)), truths_a], 1e-12)))),
        "reliability": calibration_bins(conf_a, correct_a, ECE_BINS),
        "confusion": cm.tolist(),
    })
    return result


def evaluate_real_file(model_path: str | Path, dataset: str, root: str | Path, *, split: str = "val",
                       size: int | None = None, out_dir: str | Path | None = None,
                       threads: int | None = None) -> dict:
    """`matmap eval minc2500|kth-tips`: metrics.json, confusion.png, reliability.png in out_dir."""
    model = OnnxModel(model_path, threads)
    result = {"model": str(model_path), "kind": model.kind, "dataset": dataset, "split": split,
              "crf_iterations": model.metadata.get("crf_iterations"),
              "temperature": model.metadata.get("temperature")} | evaluate_real(model, dataset, root, split=split,
                                                                                size=size)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(result, indent=1))
        plot_confusion(np.asarray(result["confusion"]), model.classes, out / "confusion.png",
                       title=f"{Path(model_path).name} on {dataset} {split}")
        plot_reliability({Path(model_path).name: result["reliability"]}, out / "reliability.png",
                         title=f"{dataset} {split}")
    return result


def plot_reliability(curves: dict[str, list[dict]], path: Path, title: str = "") -> Path:
    """Reliability diagram: accuracy per confidence bin against the diagonal, one line per model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.6, 4.2))
    ax.plot([0, 1], [0, 1], color="grey", lw=1, ls="--", label="calibrated")
    for name, bins in curves.items():
        pts = [(b["confidence"], b["accuracy"]) for b in bins if b["count"]]
        if pts:
            xs, ys = zip(*pts)
            ax.plot(xs, ys, marker="o", label=name)
    ax.set_xlabel("confidence")
    ax.set_ylabel("accuracy")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def evaluate_calibration(models: list[str | Path], data_root: str | Path, *, split: str = "val",
                         out_dir: str | Path | None = None) -> dict:
    """`matmap eval calibration`: ECE (10 bins), NLL, accuracy of each model on the MINC-2500 and
    KTH-TIPS splits, with one reliability diagram per dataset (all models on it)."""
    data_root = Path(data_root)
    roots = {"minc2500": data_root / "minc2500", "kth-tips": data_root / "kth_tips"}
    report: dict = {"split": split, "bins": ECE_BINS, "models": {}}
    curves: dict[str, dict[str, list]] = {d: {} for d in roots}
    for path in models:
        model = OnnxModel(path)
        rows = {}
        for dataset, root in roots.items():
            r = evaluate_real(model, dataset, root, split=split)
            rows[dataset] = {k: r[k] for k in ("accuracy", "ece", "mean_confidence", "nll", "samples")}
            curves[dataset][Path(path).parent.name + "/" + Path(path).name] = r["reliability"]
        report["models"][str(path)] = {"kind": model.kind, "temperature": model.metadata.get("temperature"),
                                       **rows}
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "calibration.json").write_text(json.dumps(report, indent=1))
        for dataset, c in curves.items():
            plot_reliability(c, out / f"reliability_{dataset}.png", title=f"{dataset} {split}")
    return report
