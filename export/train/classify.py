"""Stage 1: ImageNet EfficientNet-Lite0 -> material patch classifier (23 MINC classes).

Class-balanced sampling over TrashNet photos, SMDRA patches and texture patches; AdamW with
a cosine schedule; the stem and first blocks frozen (they are generic edges and blobs, and
freezing them saves most of the backward pass on a 2-core CPU). One checkpoint per epoch in
out_dir/classifier.pt; a rerun resumes from it.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from matmap.export.train.common import (History, Timer, get_logger, load_checkpoint, optimizer_step, save_checkpoint,
                                  setup_torch, to_batch)
from matmap.export.train.samples import ClassifierSamples, mixed_weights

STAGE = "classify"
# The lab recipe's classifier continues after the FCN took its backbone (pipeline.run_all): a warm
# restart of the cosine schedule with more TrashNet per batch up to FINAL_CLASSIFIER_EPOCHS
# (out_dir/classifier_final/), then a second at a lower rate (epochs 11-18: out_dir/classifier_polish/,
# the lab model's classifier). The lab expert (expert.py) runs the same schedule.
FINAL_CLASSIFIER_EPOCHS = 10
FINAL_CLASSIFIER_SHARES = {"trashnet": 0.8, "smdra": 0.15, "texture": 0.05}
POLISH_CLASSIFIER_EPOCHS = 18
POLISH_CLASSIFIER_LR = 4e-4
POLISH_CLASSIFIER_SHARES = {"trashnet": 0.9, "smdra": 0.075, "texture": 0.025}


@dataclass
class ClassifierConfig:
    data_root: Path
    out_dir: Path
    size: int = 192             # input side (px) of every training image/patch
    batch_size: int = 16
    epochs: int = 4
    iters_per_epoch: int = 80
    lr: float = 1e-3
    weight_decay: float = 1e-4
    frozen_blocks: int = 3      # stem + this many MBConv blocks stay at their ImageNet weights
    seed: int = 0
    threads: int = 2
    pretrained: bool = True
    max_trashnet: int | None = None   # tests use a handful
    trashnet_split: str = "train"     # or "train-calib": TrashNet's calib photos held out (the mixture's expert)
    smdra_points_per_class: int = 6
    texture_entries: int = 120
    # share of each batch per source (class-balanced inside a source): TrashNet objects,
    # SMDRA surface patches, texture patches
    source_shares: dict = field(default_factory=lambda: {"trashnet": 0.6, "smdra": 0.3, "texture": 0.1})
    ckpt_name: str = "classifier.pt"
    init_from: Path | None = None     # a classifier checkpoint to continue from (its epoch count carries on)


def freeze_early(backbone: torch.nn.Module, blocks: int) -> list[torch.nn.Module]:
    """requires_grad=False for the stem and the first `blocks` MBConv blocks; returns them
    (callers keep them in eval mode so their batch-norm statistics stay ImageNet's)."""
    frozen = [m for name, m in backbone.named_children() if name in ("_conv_stem", "_bn0")]
    frozen += list(getattr(backbone, "_blocks"))[:blocks]
    for m in frozen:
        for p in m.parameters():
            p.requires_grad_(False)
    return frozen


def cosine_lr(base: float, step: int, total: int, warmup: int = 10) -> float:
    if step < warmup:
        return base * (step + 1) / warmup
    return base * 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total - warmup))))


def train_classifier(cfg: ClassifierConfig):
    """Train (or resume) the classifier; returns the model (eval mode) and its checkpoint path."""
    from matmap.export.models import build_classifier

    rng = setup_torch(cfg.threads, cfg.seed)
    log = get_logger(cfg.out_dir)
    ckpt_path = cfg.out_dir / cfg.ckpt_name
    stage = STAGE if cfg.ckpt_name == "classifier.pt" else Path(cfg.ckpt_name).stem
    model = build_classifier(num_classes=23, pretrained=cfg.pretrained)
    frozen = freeze_early(model.backbone, cfg.frozen_blocks)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    history = History(cfg.out_dir)
    start_epoch = 0
    init_epochs = 0   # epochs done in the init_from checkpoint (their losses live under "classify")
    if cfg.init_from is not None:
        init_state = load_checkpoint(Path(cfg.init_from))
        init_epochs = init_state["epoch"] if init_state else 0
    state = load_checkpoint(ckpt_path)
    if state is None and cfg.init_from is not None:
        state = load_checkpoint(Path(cfg.init_from))
        if state is None:
            raise FileNotFoundError(f"init_from: no classifier checkpoint at {cfg.init_from}")
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        start_epoch = state["epoch"]
        rng.bit_generator.state = state["rng"]
        history.truncate(stage, "loss", (start_epoch - init_epochs) * cfg.iters_per_epoch)
        log.info("%s: resumed from %s at epoch %d", stage, ckpt_path if ckpt_path.is_file() else cfg.init_from,
                 start_epoch)
    else:
        history.truncate(stage, "loss", 0)
    if start_epoch >= cfg.epochs:
        log.info(f"{stage}: already trained (%d epochs), skipping", start_epoch)
        return model.eval(), ckpt_path

    data = ClassifierSamples.build(cfg.data_root, rng, size=cfg.size, max_trashnet=cfg.max_trashnet,
                                   smdra_points_per_class=cfg.smdra_points_per_class,
                                   texture_entries=cfg.texture_entries, trashnet_split=cfg.trashnet_split)
    counts = {int(c): int(n) for c, n in zip(*np.unique(data.labels, return_counts=True))}
    log.info(stage + ": %d entries, per MINC class %s; config %s", len(data.entries), counts,
             {k: str(v) for k, v in asdict(cfg).items()})
    probs = mixed_weights(data.labels, data.sources, cfg.source_shares)
    total = cfg.epochs * cfg.iters_per_epoch
    timer = Timer()
    for epoch in range(start_epoch, cfg.epochs):
        model.train()
        for m in frozen:
            m.eval()
        bar = tqdm(range(cfg.iters_per_epoch), desc=f"{stage} epoch {epoch + 1}/{cfg.epochs}")
        running = []
        for it in bar:
            step = epoch * cfg.iters_per_epoch + it
            for g in opt.param_groups:
                g["lr"] = cosine_lr(cfg.lr, step, total)
            idx = rng.choice(len(data.entries), size=cfg.batch_size, p=probs)
            batch = [data.draw(int(i), rng) for i in idx]
            x = to_batch([b[0] for b in batch])
            y = torch.tensor([b[1] for b in batch])
            logits = model(x)
            loss = F.cross_entropy(logits, y, label_smoothing=0.05)
            optimizer_step(opt, loss, running=running, history=history, stage=stage, bar=bar)
        save_checkpoint(ckpt_path, model=model.state_dict(), optimizer=opt.state_dict(), epoch=epoch + 1,
                        rng=rng.bit_generator.state, config=asdict(cfg))
        history.save()
        log.info(stage + ": epoch %d/%d mean loss %.4f, %.0f s so far", epoch + 1, cfg.epochs,
                 float(np.mean(running)), timer.seconds)
    return model.eval(), ckpt_path


def load_classifier(ckpt_path: Path):
    from matmap.export.models import build_classifier

    state = load_checkpoint(Path(ckpt_path))
    if state is None:
        raise FileNotFoundError(f"no classifier checkpoint at {ckpt_path}")
    model = build_classifier(num_classes=23, pretrained=False)
    model.load_state_dict(state["model"])
    return model.eval()
