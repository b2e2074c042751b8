"""What a model says it knows, read from its ONNX metadata (written by export/, see docs/interfaces.md).

- `known_classes`: JSON list of the class names the model was trained on; the exported graph
  gives every other class probability 0 (export.models.segmenter.OutputCalibration). Absent:
  every class counts as known (older models).
- `class_validation`: JSON {class: {"accuracy": a, "samples": n, "data": "..."}}: each known
  class's accuracy on the validation splits (absent for classes without validation data).
- `temperature`: the calibration temperature baked into the graph (1 = uncalibrated).
- `class_temperatures`: JSON {class: temperature}, optional: a position predicting that class
  is divided by its own temperature instead (export.models.segmenter.OutputCalibration);
  `temperature` is then the single temperature fitted before them.
- `measurement_confidence`: the mapping sessions' default measurement confidence c in
  (0, 1], fitted with the model (export/train/calibrate.py); absent: 1.0.

Malformed metadata raises ValueError naming the key, so a bad model file fails at load.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class ClassKnowledge:
    name: str
    trained: bool
    validation_accuracy: float | None = None   # None: no validation data for this class
    validation_samples: int = 0
    validation_data: str = ""
    temperature: float | None = None   # this class's own calibration temperature; None: the model's


@dataclass(frozen=True)
class ModelKnowledge:
    classes: tuple[ClassKnowledge, ...]
    temperature: float = 1.0
    measurement_confidence: float = 1.0
    validation: dict = field(default_factory=dict)   # summary numbers (ECE, accuracies) as written

    @property
    def known_indices(self) -> tuple[int, ...]:
        return tuple(i for i, c in enumerate(self.classes) if c.trained)


def _json(metadata: dict[str, str], key: str, default):
    if key not in metadata or metadata[key] == "":
        return default
    try:
        return json.loads(metadata[key])
    except ValueError as exc:
        raise ValueError(f"model metadata {key!r} is not JSON: {exc}") from exc


def _unit_float(metadata: dict[str, str], key: str, default: float, *, upper_inclusive: float | None = None) -> float:
    raw = metadata.get(key, "")
    if raw == "":
        return default
    try:
        value = float(raw)
    except ValueError as exc:
        raise ValueError(f"model metadata {key!r} is not a number: {raw!r}") from exc
    if not math.isfinite(value) or value <= 0 or (upper_inclusive is not None and value > upper_inclusive):
        bound = f"(0, {upper_inclusive}]" if upper_inclusive is not None else "> 0"
        raise ValueError(f"model metadata {key!r} must be {bound}, got {raw!r}")
    return value


def read_knowledge(metadata: dict[str, str], classes: list[str]) -> ModelKnowledge:
    known = _json(metadata, "known_classes", None)
    if known is not None:
        if not isinstance(known, list) or not all(isinstance(n, str) for n in known):
            raise ValueError("model metadata 'known_classes' must be a JSON list of class names")
        unknown = sorted(set(known) - set(classes))
        if unknown:
            raise ValueError(f"model metadata 'known_classes' names classes the model lacks: {unknown}")
    known_set = set(classes if known is None else known)
    temps = _json(metadata, "class_temperatures", {})
    if not isinstance(temps, dict) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
            for v in temps.values()):
        raise ValueError("model metadata 'class_temperatures' must be a JSON object {class: temperature > 0}")
    if set(temps) - known_set:
        raise ValueError(f"model metadata 'class_temperatures' names classes the model was not trained on: "
                         f"{sorted(set(temps) - known_set)}")
    per_class = _json(metadata, "class_validation", {})
    if not isinstance(per_class, dict):
        raise ValueError("model metadata 'class_validation' must be a JSON object")
    rows = []
    for name in classes:
        v = per_class.get(name) or {}
        acc = v.get("accuracy")
        t = temps.get(name)
        rows.append(ClassKnowledge(name, name in known_set, None if acc is None else float(acc),
                                   int(v.get("samples", 0)), str(v.get("data", "")),
                                   None if t is None else float(t)))
    return ModelKnowledge(tuple(rows), _unit_float(metadata, "temperature", 1.0),
                          _unit_float(metadata, "measurement_confidence", 1.0, upper_inclusive=1.0),
                          _json(metadata, "validation", {}))
