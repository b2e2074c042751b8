"""Fit the mixture classifier (export/models/mixture.py): the lab expert's temperature and the gate.

- Expert temperature: calibrate_classifier on TrashNet's *calib* photos (the expert trained on
  train-calib), known classes = those of its own sources (TrashNet, SMDRA, textures, floor).
- Gate: a logistic regression on the general expert's pooled features [N,1280] of whole
  training photos resized to `size` (as `matmap eval` reads them): TrashNet train-calib = lab (1),
  MINC-2500 and KTH-TIPS train = real (0); balanced domain weights, L2 by cross-validation on
  those training rows (export/bench_backbones.fit_probe). Nothing here reads a val split.
- `routing_report`: how the gate routes each source's calib photos (the check, not a fit).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from matmap.export.models.mixture import LAB_SHARE

LAB, REAL = 1, 0


@dataclass
class MixtureReport:
    expert_temperature: float
    expert_known_classes: list[int]
    gate_l2: float
    gate_cv_balanced_accuracy: dict
    gate_rows: dict            # {source: rows fitted on}
    routing: dict              # {source: {"to_expert": fraction of calib photos with g > 0.5, "mean_gate": ...}}

    def to_dict(self) -> dict:
        return asdict(self)


def lab_known_classes(data_root: Path) -> list[int]:
    """MINC indices the lab expert has training examples of (TrashNet, SMDRA, textures, floor)."""
    from matmap.export.train.calibrate import known_classes

    return known_classes(Path(data_root), real=False)


def pooled_features(mixture, images: list[np.ndarray], size: int) -> np.ndarray:
    """float32 [N,1280]: the general expert's pooled features of photos resized to size x size."""
    from matmap.export.train.calibrate import apply_resized

    if not images:
        return np.zeros((0, mixture.gate.in_features), np.float32)
    return apply_resized(mixture.pooled, images, size).numpy()


def gate_training_rows(data_root: Path, limit: int | None = None) -> dict[str, tuple[list[np.ndarray], int]]:
    """{source: (photos, domain)} of the training splits only."""
    from matmap.export.data.image_folders import KthTips, Minc2500Patches
    from matmap.export.data.trashnet import TrashnetDataset
    from matmap.export.train.calibrate import labelled_rows

    root = Path(data_root)
    rows = {"trashnet": ([rgb for rgb, _ in labelled_rows(TrashnetDataset(root / "trashnet", "train-calib"), limit)],
                         LAB)}
    for name, kind, sub in (("minc2500", Minc2500Patches, "minc2500"), ("kth-tips", KthTips, "kth_tips")):
        if (root / sub).is_dir():
            rows[name] = ([rgb for rgb, _ in labelled_rows(kind(root / sub, "train"), limit)], REAL)
    if len({d for _, d in rows.values()}) < 2:
        raise FileNotFoundError(f"mixture gate: needs real photos (minc2500/ or kth_tips/) under {root}")
    return rows


def fit_gate(mixture, rows: dict[str, tuple[list[np.ndarray], int]], size: int) -> dict:
    """Fit and load the gate; returns fit_probe's record (l2, cross-validated balanced accuracy)."""
    from matmap.export.bench_backbones import fit_probe

    feats, domains = [], []
    for images, domain in rows.values():
        feats.append(pooled_features(mixture, images, size))
        domains += [domain] * len(images)
    x, y = np.concatenate(feats).astype(np.float64), np.array(domains)
    probe = fit_probe(x, y, np.arange(len(y)))
    lab = list(probe["classes"]).index(LAB)
    real = 1 - lab
    w = (probe["w"][:, lab] - probe["w"][:, real]) / probe["std"]      # back to raw feature units
    b = float(probe["b"][lab] - probe["b"][real] - probe["mean"] @ w)
    mixture.set_gate(w, b)
    return probe


def routing_report(mixture, data_root: Path, size: int, limit: int | None = None) -> dict:
    """{source: {"photos", "to_expert", "mean_gate"}} on each source's calib split."""
    from matmap.export.data.trashnet import TrashnetDataset
    from matmap.export.train.calibrate import apply_resized, calib_images, labelled_rows

    data = calib_images(Path(data_root), limit)
    data["trashnet"] = labelled_rows(TrashnetDataset(Path(data_root) / "trashnet", "calib"), limit)
    out = {}
    for name, rows in data.items():
        g = apply_resized(mixture.gate_probability, [rgb for rgb, _ in rows], size).numpy()
        out[name] = {"photos": len(rows), "to_expert": round(float((g > 0.5).mean()), 4),
                     "mean_gate": round(float(g.mean()), 4)}
    return out


def build_lab_mixture(general, expert, data_root: Path, *, size: int = 192, limit: int | None = None,
                      lab_share: float = LAB_SHARE, log=print):
    """(MixtureClassifier, MixtureReport): `general` keeps its calibration; the expert's temperature
    and the gate are fitted here (both experts are left in eval mode, weights unchanged)."""
    from matmap.export.data.trashnet import TrashnetDataset
    from matmap.export.models.mixture import MixtureClassifier
    from matmap.export.train.calibrate import calibrate_classifier, labelled_rows

    if general.calibration.known_classes is None:
        raise ValueError("mixture: the general expert is not calibrated (no known classes); calibrate it first")
    root = Path(data_root)
    known = lab_known_classes(root)
    calib = {"trashnet": labelled_rows(TrashnetDataset(root / "trashnet", "calib"), limit)}
    t_expert, _ = calibrate_classifier(expert, calib, known, size=size, log=log)
    mixture = MixtureClassifier(general.eval(), expert.eval(), lab_share=lab_share)
    rows = gate_training_rows(root, limit)
    probe = fit_gate(mixture, rows, size)
    routing = routing_report(mixture, root, size, limit)
    log(f"mixture: expert T={t_expert:.3f}, gate l2={probe['l2']}, calib routing {routing}")
    report = MixtureReport(expert_temperature=t_expert, expert_known_classes=known, gate_l2=float(probe["l2"]),
                           gate_cv_balanced_accuracy=probe["cv_balanced_accuracy"],
                           gate_rows={k: len(v[0]) for k, v in rows.items()}, routing=routing)
    return mixture.eval(), report
