"""Stages 2-3: FCN-32s -> FCN-16s -> FCN-8s (backbone from the patch classifier, each net
initialised from the coarser one), then FCN-8s + CRF-RNN trained end to end.

CRF stage: the first `crf_warmup_epochs` train only the CRF parameters on the fixed FCN (a
CRF at its reference defaults first hurt this FCN: loss 0.40 -> 0.76), then everything end
to end with an auxiliary loss on the FCN scores (`fcn_aux_weight`), so `fcn.onnx` (the same
weights without the CRF) stays a sound baseline for the CRF's gain.

Each stage is one checkpoint `out_dir/<stage>.pt` written every epoch; a rerun resumes the
unfinished stage and skips finished ones. Loss: pixel cross-entropy (255 ignored) on the
network's final scores (the CRF output in the CRF stage, as the paper trains it).
Backbone batch norm stays in eval mode (small batches of crops on a CPU); the early blocks
stay frozen as in the classifier stage.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from export.data.labels import IGNORE_INDEX
from export.train.classify import cosine_lr, freeze_early
from export.train.common import (History, Timer, get_logger, load_checkpoint, optimizer_step, save_checkpoint,
                                  setup_torch, to_batch)
from export.train.samples import SegmentationSamples

FCN_STAGES = ("fcn32s", "fcn16s", "fcn8s")
ALL_STAGES = FCN_STAGES + ("crf",)


@dataclass
class StageSchedule:
    epochs: int
    iters_per_epoch: int
    lr: float


def default_schedules() -> dict[str, StageSchedule]:
    return {"fcn32s": StageSchedule(1, 60, 1e-3), "fcn16s": StageSchedule(1, 60, 1e-3),
            "fcn8s": StageSchedule(14, 50, 1e-3), "crf": StageSchedule(4, 40, 2e-4)}


@dataclass
class SegmenterConfig:
    data_root: Path
    out_dir: Path
    crop: int = 224
    batch_size: int = 4
    crf_iterations: int = 5
    frozen_blocks: int = 3
    backbone_lr_scale: float = 0.3   # backbone learns slower than the new FCN head
    crf_lr_scale: float = 50.0       # CRF kernel weights/thetas/compatibility (O(1) values) learn faster
    crf_warmup_epochs: int = 1       # CRF stage: first epochs train the CRF parameters only (FCN fixed)
    fcn_aux_weight: float = 0.4      # CRF stage: + this x cross-entropy of the FCN scores (keeps fcn.onnx sound)
    focus_prob: float = 0.5          # SMDRA crops centred on a non-floor pixel with this probability
    weight_decay: float = 1e-4
    heap_prob: float = 0.3
    trashnet_per_class: int = 80
    max_smdra: int | None = None
    seed: int = 0
    threads: int = 2
    schedules: dict[str, StageSchedule] = field(default_factory=default_schedules)


def _arch(stage: str) -> str:
    return "effnet_lite0_" + ("fcn8s" if stage == "crf" else stage)


def _build(stage: str, cfg: SegmenterConfig):
    from export.models import build_segmenter

    return build_segmenter(_arch(stage), num_classes=23, backbone_weights=None,
                           crf_iterations=cfg.crf_iterations if stage == "crf" else 0)


def load_segmenter(ckpt_path: Path, crf_iterations: int | None = None):
    """Rebuild a segmenter from a stage checkpoint (eval mode)."""
    from export.models import build_segmenter

    state = load_checkpoint(Path(ckpt_path))
    if state is None:
        raise FileNotFoundError(f"no segmenter checkpoint at {ckpt_path}")
    t = state["crf_iterations"] if crf_iterations is None else crf_iterations
    model = build_segmenter(state["arch"], num_classes=23, backbone_weights=None, crf_iterations=t)
    model.load_state_dict(state["model"])
    return model.eval()


def train_stage(stage: str, cfg: SegmenterConfig, init, data: SegmentationSamples | None = None):
    """Train one stage. init: a Classifier (fcn32s) or the previous stage's Segmenter.
    Returns (model in eval mode, checkpoint path, data) so the next stage reuses the data."""
    if stage not in ALL_STAGES:
        raise ValueError(f"stage must be one of {ALL_STAGES}, got {stage!r}")
    sched = cfg.schedules[stage]
    rng = setup_torch(cfg.threads, cfg.seed + ALL_STAGES.index(stage) + 1)
    log = get_logger(cfg.out_dir)
    ckpt_path = cfg.out_dir / f"{stage}.pt"
    model = _build(stage, cfg)
    state = load_checkpoint(ckpt_path)
    if state is None:
        if stage == "fcn32s":
            model.load_backbone_from_classifier(init)
        elif stage == "crf":
            model.load_state_dict(init.state_dict())
        else:
            model.init_from(init)
    frozen = freeze_early(model.backbone, cfg.frozen_blocks)
    backbone = [p for p in model.backbone.parameters() if p.requires_grad]
    crf = [p for p in model.crf.parameters() if p.requires_grad]
    rest = [p for n, p in model.named_parameters()
            if not n.startswith(("backbone.", "crf.")) and p.requires_grad]
    groups = [{"params": backbone, "scale": cfg.backbone_lr_scale}, {"params": rest, "scale": 1.0}]
    if stage == "crf":  # before this stage T=0 and the CRF parameters get no gradient
        groups.append({"params": crf, "scale": cfg.crf_lr_scale, "weight_decay": 0.0, "crf": True})
    opt = torch.optim.AdamW(groups, lr=sched.lr, weight_decay=cfg.weight_decay)
    history = History(cfg.out_dir)
    start_epoch = 0
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        start_epoch = state["epoch"]
        rng.bit_generator.state = state["rng"]
        history.truncate(stage, "loss", start_epoch * sched.iters_per_epoch)
        log.info("%s: resumed from %s at epoch %d", stage, ckpt_path, start_epoch)
    else:
        history.truncate(stage, "loss", 0)
    if start_epoch >= sched.epochs:
        log.info("%s: already trained (%d epochs), skipping", stage, start_epoch)
        return model.eval(), ckpt_path, data
    if data is None:
        data = SegmentationSamples.build(cfg.data_root, rng, crop=cfg.crop, trashnet_per_class=cfg.trashnet_per_class,
                                         heap_prob=cfg.heap_prob, max_smdra=cfg.max_smdra,
                                         focus_prob=cfg.focus_prob)
        log.info("segmenter data: %d SMDRA photos, %d objects in the heap bank", len(data.smdra), len(data.bank))
    log.info("%s: %s, T=%d, config %s", stage, _arch(stage), model.crf_iterations,
             {k: str(v) for k, v in asdict(cfg).items() if k != "schedules"} | {"schedule": asdict(sched)})
    total = sched.epochs * sched.iters_per_epoch
    timer = Timer()
    for epoch in range(start_epoch, sched.epochs):
        model.train()
        for m in model.backbone.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.eval()
        bar = tqdm(range(sched.iters_per_epoch), desc=f"{stage} epoch {epoch + 1}/{sched.epochs}")
        running = []
        for it in bar:
            step = epoch * sched.iters_per_epoch + it
            lr = cosine_lr(sched.lr, step, total, warmup=min(10, total // 5))
            warm = stage == "crf" and epoch < cfg.crf_warmup_epochs
            for g in opt.param_groups:
                g["lr"] = lr * g["scale"] * (0.0 if warm and not g.get("crf") else 1.0)
            batch = [data.draw(rng) for _ in range(cfg.batch_size)]
            x = to_batch([b[0] for b in batch])
            y = torch.from_numpy(np.stack([b[1] for b in batch]).astype(np.int64))
            out = model(x)
            loss = F.cross_entropy(out["scores"], y, ignore_index=IGNORE_INDEX)
            if stage == "crf" and cfg.fcn_aux_weight > 0 and not warm:
                loss = loss + cfg.fcn_aux_weight * F.cross_entropy(out["logits"], y, ignore_index=IGNORE_INDEX)
            optimizer_step(opt, loss, running=running, history=history, stage=stage, bar=bar)
        save_checkpoint(ckpt_path, model=model.state_dict(), optimizer=opt.state_dict(), epoch=epoch + 1,
                        rng=rng.bit_generator.state, arch=_arch(stage), crf_iterations=model.crf_iterations,
                        config={k: str(v) for k, v in asdict(cfg).items()})
        history.save()
        log.info("%s: epoch %d/%d mean loss %.4f, %.0f s so far", stage, epoch + 1, sched.epochs,
                 float(np.mean(running)), timer.seconds)
    return model.eval(), ckpt_path, data
