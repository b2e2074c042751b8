"""`matmap eval report`: measure a model folder on every validation split and write what the
model knows into its ONNX metadata (read back by service/model_knowledge.py and GetModelInfo).

Per file (segmenter.onnx, fcn.onnx, classifier.onnx):
- `class_validation`: per known class, the accuracy pooled over the real-photo validation
  splits where the class occurs (MINC-2500 val, KTH-TIPS val: patch-centre for the
  segmenters, image accuracy for the classifier); classes that occur in none of them fall
  back to SMDRA held-out pixel accuracy (segmenters) or TrashNet val (classifier); a known
  class with no validation data at all gets no entry.
- `validation`: the summary (accuracy, ECE per split, SMDRA mIoU / TrashNet accuracy).
- `measurement_confidence`: copied from the run's calibration.json (export/train/calibrate.py).

Only metadata_props change; the graph and its weights stay byte-for-byte the same tensors.
Everything here reads the val / holdout splits and nothing here selects or fits anything.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from matmap.export.evaluate import OnnxModel, evaluate
from matmap.export.evaluate_real import evaluate_real

REAL = (("minc2500", "minc2500"), ("kth-tips", "kth_tips"))


def _per_class_counts(result: dict, classes) -> dict[str, tuple[int, int]]:
    cm = np.asarray(result["confusion"])
    return {classes[i]: (int(cm[i, i]), int(cm[i].sum())) for i in range(len(classes)) if cm[i].sum() > 0}


def measure(path: Path, data_root: Path) -> tuple[dict, dict]:
    """(class_validation, validation summary) of one ONNX file."""
    model = OnnxModel(path)
    pooled: dict[str, list] = {}
    summary: dict = {}
    for name, sub in REAL:
        r = evaluate_real(model, name, data_root / sub, split="val")
        summary[name + "_val"] = {"accuracy": round(r["accuracy"], 4), "ece": round(r["ece"], 4),
                                  "mean_confidence": round(r["mean_confidence"], 4), "samples": r["samples"]}
        for cls, (right, total) in _per_class_counts(r, model.classes).items():
            row = pooled.setdefault(cls, [0, 0, []])
            row[0] += right
            row[1] += total
            row[2].append(f"{name} val")
    if model.kind == "segmenter":
        lab = evaluate(path, "smdra", data_root / "smdra", size=500)
        summary["smdra_holdout_500px"] = {"mean_iou": round(lab["mean_iou"], 4), "pixel_acc": round(lab["pixel_acc"], 4)}
        fallback = {c: (v["accuracy"], int(v.get("pixels", 0)), "smdra holdout pixels") for c, v in lab["per_class"].items()}
    else:
        lab = evaluate(path, "trashnet", data_root / "trashnet")
        summary["trashnet_val_192px"] = {"accuracy": round(lab["accuracy"], 4)}
        fallback = {c: (v["accuracy"], int(v.get("samples", 0)), "trashnet val") for c, v in lab["per_class"].items()}
    known = set(json.loads(model.metadata.get("known_classes", json.dumps(list(model.classes)))))
    per_class = {}
    for cls in model.classes:
        if cls not in known:
            continue
        if cls in pooled:
            right, total, data = pooled[cls]
            per_class[cls] = {"accuracy": round(right / total, 4), "samples": total, "data": " + ".join(data)}
        elif cls in fallback:
            acc, n, data = fallback[cls]
            per_class[cls] = {"accuracy": round(float(acc), 4), "samples": n, "data": data}
    return per_class, summary


def write_report(model_dir: str | Path, data_root: str | Path, *, calibration_json: str | Path | None = None) -> dict:
    """Measure every ONNX file of model_dir and write the metadata; returns {file: summary}."""
    import onnx

    model_dir, data_root = Path(model_dir), Path(data_root)
    confidence = None
    if calibration_json is not None:
        confidence = json.loads(Path(calibration_json).read_text())["measurement_confidence"]
    out = {}
    for name in ("segmenter.onnx", "fcn.onnx", "classifier.onnx"):
        path = model_dir / name
        if not path.is_file():
            continue
        per_class, summary = measure(path, data_root)
        model = onnx.load(str(path))
        props = {p.key: p.value for p in model.metadata_props}
        props["class_validation"] = json.dumps(per_class)
        props["validation"] = json.dumps(summary)
        if confidence is not None and name != "classifier.onnx":
            props["measurement_confidence"] = f"{float(confidence):.6g}"
        del model.metadata_props[:]
        for key, value in props.items():
            model.metadata_props.add(key=key, value=value)
        tmp = path.with_suffix(".onnx.tmp")
        onnx.save(model, str(tmp))
        tmp.replace(path)
        out[name] = {"validation": summary, "class_validation": per_class}
    return out
