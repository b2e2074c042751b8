"""The lab expert of the mixture classifier: the v3 lab recipe's classifier, retrained.

The lab recipe (stage 1, then `classifier_final`, then `classifier_polish`: 4 + 6 + 8 epochs of
80 iterations, ever more TrashNet per batch) specialises an ImageNet EfficientNet-Lite0 on
single objects on a plain board (TrashNet) and SMDRA's petri dish; it loses real rooms doing so
(docs/training.md, v4). Here it runs with TrashNet's calib photos held out
(`trashnet_split="train-calib"`), so the expert's temperature and the mixture's gate can be
checked on photos it never trained on. Three resumable folders under out_dir:
`cls_expert/`, `cls_expert_final/`, `cls_expert_polish/`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from matmap.export.train.classify import (FINAL_CLASSIFIER_EPOCHS, FINAL_CLASSIFIER_SHARES, POLISH_CLASSIFIER_EPOCHS,
                                          POLISH_CLASSIFIER_LR, POLISH_CLASSIFIER_SHARES, ClassifierConfig,
                                          train_classifier)
from matmap.export.train.common import get_logger

_STAGE1 = ClassifierConfig(data_root=Path(), out_dir=Path())   # the lab recipe's stage 1: the defaults
# the lab recipe's schedule, read from it (stage 1, classify.py's FINAL_/POLISH_CLASSIFIER_*):
# (folder, epochs at the end of the step, lr, shares)
EXPERT_STEPS = (
    ("cls_expert", _STAGE1.epochs, _STAGE1.lr, dict(_STAGE1.source_shares)),
    ("cls_expert_final", FINAL_CLASSIFIER_EPOCHS, _STAGE1.lr, dict(FINAL_CLASSIFIER_SHARES)),
    ("cls_expert_polish", POLISH_CLASSIFIER_EPOCHS, POLISH_CLASSIFIER_LR, dict(POLISH_CLASSIFIER_SHARES)),
)


@dataclass
class ExpertConfig:
    data_root: Path
    out_dir: Path
    seed: int = 0
    threads: int = 2
    trashnet_split: str = "train-calib"
    steps: tuple = field(default_factory=lambda: EXPERT_STEPS)
    iters_per_epoch: int = 80
    size: int = 192
    batch_size: int = 16
    max_trashnet: int | None = None     # tests use a handful
    texture_entries: int = 120
    smdra_points_per_class: int = 6


def train_lab_expert(cfg: ExpertConfig):
    """Run (or resume) the expert's steps; returns the last step's classifier (eval mode).

    Each step continues from the previous step's checkpoint with a warm restart of the cosine
    schedule (train_classifier's init_from); step k draws with seed cfg.seed + k (the lab
    recipe's pipeline used seed, seed, seed + 1)."""
    out = Path(cfg.out_dir)
    log = get_logger(out)
    previous: Path | None = None
    model = None
    for k, (folder, epochs, lr, shares) in enumerate(cfg.steps):
        ccfg = ClassifierConfig(data_root=Path(cfg.data_root), out_dir=out / folder, seed=cfg.seed + k,
                                threads=cfg.threads, epochs=epochs, lr=lr, source_shares=dict(shares),
                                iters_per_epoch=cfg.iters_per_epoch, size=cfg.size, batch_size=cfg.batch_size,
                                init_from=previous,
                                trashnet_split=cfg.trashnet_split, max_trashnet=cfg.max_trashnet,
                                texture_entries=cfg.texture_entries,
                                smdra_points_per_class=cfg.smdra_points_per_class)
        model, previous = train_classifier(ccfg)
        log.info("lab expert: step %s done (%d epochs)", folder, epochs)
    if model is None:
        raise ValueError("ExpertConfig.steps is empty")
    return model
