"""`matmap eval`: run an exported ONNX model with onnxruntime (no torch) on a real dataset.

Segmenters (outputs `labels`, `probs`): the paper's four metrics over the classes present
(export.metrics), per-class accuracy and IoU (the paper's Table 4), a confusion-matrix PNG.
  smdra    held-out images (every 5th by id) by default; `--split all|train|holdout`
  minc     MINC-S photos of a segment list (`--split` = file name, default segments.txt)
Classifiers (output `probs` only): accuracy and per-class accuracy.
  trashnet the `val` split by default (photos squashed to size x size)
  smdra    patches of 56/156/256/356 px centred on labelled points of the held-out images,
           none crossing the border; accuracy per patch size (the paper's Table 2)
  minc     MINC patch list (`--split` = file name, default test.txt), accuracy per patch size

Preprocessing: a segmenter sees the photo resized (area) to `size` x `size` (default 500,
the service's working size); its labels are resized back (nearest) to the label map. A
classifier sees the photo or patch resized to `size` x `size` (default 192, its training size).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import cv2
import numpy as np

from matmap.export.metrics import classification_metrics, confusion_matrix, segmentation_metrics
from matmap.mapper.classes import MINC_CLASSES

DATASETS = ("smdra", "trashnet", "minc")
DEFAULT_SEGMENTER_SIZE = 500
DEFAULT_CLASSIFIER_SIZE = 192
PATCH_POINTS_PER_CLASS = 10  # SMDRA patch table: points per class per held-out image


class OnnxModel:
    """onnxruntime session + contract metadata; `kind` is 'segmenter' or 'classifier'."""

    def __init__(self, path: str | Path, threads: int | None = None):
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"--model: no ONNX file at {self.path}")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads or len(os.sched_getaffinity(0))
        opts.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        self.classes = tuple(json.loads(meta["classes"])) if "classes" in meta else MINC_CLASSES
        self.metadata = dict(meta)
        outputs = {o.name for o in self.session.get_outputs()}
        self.kind = "segmenter" if "labels" in outputs else "classifier"

    def segment(self, rgb: np.ndarray) -> np.ndarray:
        """uint8 [H,W,3] -> labels uint8 [H,W]."""
        labels, _ = self.session.run(["labels", "probs"], {"image": rgb[None]})
        return labels[0]

    def classify(self, rgbs: np.ndarray) -> np.ndarray:
        """uint8 [N,S,S,3] -> predicted class int [N]."""
        (probs,) = self.session.run(["probs"], {"image": np.ascontiguousarray(rgbs)})
        return probs.argmax(1)


def _progress(items, desc):
    from tqdm import tqdm

    return tqdm(items, desc=desc, leave=False)


def _segmentation_pairs(dataset: str, root: Path, split: str | None):
    if dataset == "smdra":
        from matmap.export.data.smdra import SmdraDataset

        ds = SmdraDataset(root, split or "holdout", read_depth=False)
        for i in range(len(ds)):
            s = ds[i]
            yield s.image_id, s.rgb, s.labels
    elif dataset == "minc":
        from matmap.export.data.minc import MincSegments

        ds = MincSegments(root, segment_list=split or "segments.txt")
        for i in range(len(ds)):
            rgb, labels = ds[i]
            yield ds.photo_ids[i], rgb, labels
    else:
        raise ValueError(f"--dataset {dataset}: a segmenter is evaluated on smdra or minc")


def evaluate_segmenter(model: OnnxModel, dataset: str, root: Path, *, split: str | None = None,
                       size: int = DEFAULT_SEGMENTER_SIZE) -> dict:
    n = len(model.classes)
    cm = np.zeros((n, n), np.int64)
    ids, seconds = [], 0.0
    for image_id, rgb, truth in _progress(list(_segmentation_pairs(dataset, root, split)), "eval"):
        x = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA) if size else rgb
        t0 = time.perf_counter()
        pred = model.segment(x)
        seconds += time.perf_counter() - t0
        pred = cv2.resize(pred, (truth.shape[1], truth.shape[0]), interpolation=cv2.INTER_NEAREST)
        cm += confusion_matrix(truth, pred, n)
        ids.append(image_id)
    if not ids:
        raise ValueError(f"--dataset {dataset}: no images in {root} (split {split})")
    result = segmentation_metrics(cm, model.classes)
    result.update(images=len(ids), image_ids=ids, input_size=size, mean_inference_ms=1000 * seconds / len(ids))
    return result | {"confusion": cm.tolist()}


def _classification_items(dataset: str, root: Path, split: str | None, size: int):
    """Yields (uint8 [size,size,3], true label, patch size or None)."""
    if dataset == "trashnet":
        from matmap.export.data.trashnet import TrashnetDataset

        ds = TrashnetDataset(root, split or "val")
        for i in range(len(ds)):
            yield cv2.resize(ds.read(i), (size, size), interpolation=cv2.INTER_AREA), ds.items[i].label, None
    elif dataset == "smdra":
        from matmap.export.data.smdra import SmdraDataset
        from matmap.export.train.samples import centred_patch, smdra_points
        from matmap.export.data.minc import PATCH_SIZES

        ds = SmdraDataset(root, split or "holdout", read_depth=False)
        rng = np.random.default_rng(1234)  # fixed points: the table is reproducible
        for i in range(len(ds)):
            s = ds[i]
            for y, x, c in smdra_points(s.labels, rng, PATCH_POINTS_PER_CLASS):
                for ps in PATCH_SIZES:
                    p = centred_patch(s.rgb, y, x, ps)
                    if p is not None:
                        yield cv2.resize(p, (size, size), interpolation=cv2.INTER_AREA), c, ps
    elif dataset == "minc":
        from matmap.export.data.minc import MincPatches

        for patch, label, ps in MincPatches(root, patch_list=split or "test.txt"):
            yield cv2.resize(patch, (size, size), interpolation=cv2.INTER_AREA), label, ps
    else:
        raise ValueError(f"--dataset must be one of {DATASETS}, got {dataset!r}")


def evaluate_classifier(model: OnnxModel, dataset: str, root: Path, *, split: str | None = None,
                        size: int = DEFAULT_CLASSIFIER_SIZE, batch: int = 16) -> dict:
    n = len(model.classes)
    cm = np.zeros((n, n), np.int64)
    by_size: dict[int, list[int]] = {}
    items = list(_classification_items(dataset, root, split, size))
    if not items:
        raise ValueError(f"--dataset {dataset}: no samples in {root} (split {split})")
    for k in _progress(range(0, len(items), batch), "eval"):
        chunk = items[k:k + batch]
        pred = model.classify(np.stack([c[0] for c in chunk]))
        for (_, truth, ps), p in zip(chunk, pred):
            cm[truth, p] += 1
            if ps is not None:
                by_size.setdefault(int(ps), [0, 0])
                by_size[int(ps)][0] += int(truth == p)
                by_size[int(ps)][1] += 1
    result = classification_metrics(cm, model.classes)
    if by_size:
        result["accuracy_by_patch_size"] = {str(s): c / t for s, (c, t) in sorted(by_size.items())}
        result["patches_by_size"] = {str(s): t for s, (_, t) in sorted(by_size.items())}
    result["input_size"] = size
    return result | {"confusion": cm.tolist()}


def evaluate(model_path: str | Path, dataset: str, root: str | Path, *, split: str | None = None,
             size: int | None = None, out_dir: str | Path | None = None, threads: int | None = None) -> dict:
    """Evaluate one ONNX model; writes metrics.json and confusion.png into out_dir if given."""
    if dataset not in DATASETS:
        raise ValueError(f"--dataset must be one of {DATASETS}, got {dataset!r}")
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"--root: no folder at {root}")
    model = OnnxModel(model_path, threads)
    if model.kind == "segmenter":
        result = evaluate_segmenter(model, dataset, root, split=split, size=size or DEFAULT_SEGMENTER_SIZE)
    else:
        result = evaluate_classifier(model, dataset, root, split=split, size=size or DEFAULT_CLASSIFIER_SIZE)
    result = {"model": str(model_path), "kind": model.kind, "dataset": dataset, "split": split or "default",
              "crf_iterations": model.metadata.get("crf_iterations")} | result
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "metrics.json").write_text(json.dumps(result, indent=1))
        plot_confusion(np.asarray(result["confusion"]), model.classes, out_dir / "confusion.png",
                       title=f"{Path(model_path).name} on {dataset}")
    return result


def plot_confusion(cm: np.ndarray, classes, path: Path, title: str = "") -> Path:
    """Row-normalised confusion matrix over the classes that occur (truth or prediction)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keep = np.flatnonzero((cm.sum(0) + cm.sum(1)) > 0)
    sub = cm[np.ix_(keep, keep)].astype(np.float64)
    norm = sub / np.maximum(sub.sum(1, keepdims=True), 1)
    names = [classes[i] for i in keep]
    fig, ax = plt.subplots(figsize=(1.0 + 0.55 * len(keep), 0.8 + 0.5 * len(keep)))
    im = ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(keep)), names, rotation=45, ha="right")
    ax.set_yticks(range(len(keep)), names)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    for i in range(len(keep)):
        for j in range(len(keep)):
            if norm[i, j] >= 0.005:
                ax.text(j, i, f"{100 * norm[i, j]:.0f}", ha="center", va="center", fontsize=7,
                        color="white" if norm[i, j] > 0.5 else "black")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046, label="fraction of the true class (%)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def per_class_table(result: dict):
    """rich Table: per class accuracy (and IoU for segmenters), like the paper's Table 4."""
    from rich.table import Table

    seg = result["kind"] == "segmenter"
    table = Table(title=f"{result['model']} on {result['dataset']}")
    table.add_column("class")
    table.add_column("accuracy %", justify="right")
    if seg:
        table.add_column("IoU %", justify="right")
    table.add_column("pixels" if seg else "samples", justify="right")
    for name, v in result["per_class"].items():
        row = [name, f"{100 * v['accuracy']:.1f}"] + ([f"{100 * v['iou']:.1f}"] if seg else [])
        table.add_row(*row, str(v.get("pixels", v.get("samples"))))
    if seg:
        for key in ("pixel_acc", "mean_acc", "mean_iou", "fw_iou"):
            table.add_row(key, f"{100 * result[key]:.2f}", "", "")
    else:
        table.add_row("accuracy", f"{100 * result['accuracy']:.2f}", "")
        for s, a in result.get("accuracy_by_patch_size", {}).items():
            table.add_row(f"patch {s} px", f"{100 * a:.2f}", str(result["patches_by_size"][s]))
    return table
