"""Checkpoint file shared by training (export/train) and export (`matmap export --checkpoint`).

A checkpoint is one `torch.save` dict:
  {"format": "matmap-checkpoint/1",
   "segmenter": {"config": Segmenter.config(), "state_dict": ...} | None,
   "classifier": {"config": {"num_classes": C, ...}, "state_dict": ...} | None
                 (config {"kind": "mixture", ...}: export/models/mixture.py's two experts and gate),
   "training": "one line on data and recipe", "classes": [names], "extra": {...}}
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from matmap.export.models.segmenter import Classifier, Segmenter

FORMAT = "matmap-checkpoint/1"


@dataclass
class Checkpoint:
    segmenter: Segmenter | None
    classifier: Classifier | None
    training: str = ""
    classes: list[str] | None = None
    extra: dict = field(default_factory=dict)


def save_checkpoint(path: str | Path, *, segmenter: Segmenter | None = None, classifier: Classifier | None = None,
                    training: str = "", classes: list[str] | None = None, extra: dict | None = None) -> Path:
    if segmenter is None and classifier is None:
        raise ValueError("save_checkpoint needs a segmenter, a classifier or both")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "segmenter": None if segmenter is None else {"config": segmenter.config(),
                                                      "state_dict": segmenter.state_dict()},
        "classifier": None if classifier is None else {"config": _classifier_config(classifier),
                                                        "state_dict": classifier.state_dict()},
        "training": " ".join(training.split()), "classes": classes, "extra": extra or {},
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)  # never leave a half-written checkpoint
    return path


def _classifier_config(classifier) -> dict:
    """A Classifier's constructor arguments and calibration; a MixtureClassifier's own config()."""
    from matmap.export.models.mixture import MixtureClassifier   # lazy: mixture imports this package

    if isinstance(classifier, MixtureClassifier):
        return classifier.config()
    return {"num_classes": classifier.num_classes, "calibration": classifier.calibration.config(),
            "flip_average": bool(classifier.flip_average)}


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Rebuild the networks of a checkpoint (no ImageNet load: the weights come from the file)."""
    from matmap.export.models.builders import build_classifier, build_segmenter

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: no file at {path}")
    payload = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"checkpoint: {path} is not a {FORMAT} file")
    segmenter = classifier = None
    if payload.get("segmenter"):
        config = dict(payload["segmenter"]["config"])
        calibration = config.pop("calibration", None)
        fcn_calibration = config.pop("fcn_calibration", None)
        segmenter = build_segmenter(config.pop("arch"), num_classes=config.pop("num_classes"),
                                    crf_iterations=config.pop("crf_iterations"), backbone_weights=None, **config)
        segmenter.load_state_dict(payload["segmenter"]["state_dict"], strict=True)
        if calibration:
            segmenter.calibration.set(**calibration)
        segmenter.fcn_calibration = fcn_calibration
    if payload.get("classifier") and payload["classifier"]["config"].get("kind") == "mixture":
        from matmap.export.models.mixture import build_mixture

        classifier = build_mixture(payload["classifier"]["config"], payload["classifier"]["state_dict"])
    elif payload.get("classifier"):
        classifier = build_classifier(num_classes=payload["classifier"]["config"]["num_classes"], pretrained=False)
        classifier.load_state_dict(payload["classifier"]["state_dict"], strict=True)
        if payload["classifier"]["config"].get("calibration"):
            classifier.calibration.set(**payload["classifier"]["config"]["calibration"])
        classifier.flip_average = bool(payload["classifier"]["config"].get("flip_average", False))
    return Checkpoint(segmenter, classifier, payload.get("training", ""), payload.get("classes"),
                      payload.get("extra", {}))
