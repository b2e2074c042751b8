"""Stages 2-3: FCN-32s -> FCN-16s -> FCN-8s (backbone from the patch classifier, each net
initialised from the coarser one), then the CRF-RNN on top of the FCN-8s.

CRF stage, `crf_mode`:
  "frozen" (default): the FCN-8s stays exactly as trained alone and only the CRF's parameters
    (log thetas, per-class kernel weights, compatibility) are fitted on cached FCN unaries of
    the SMDRA training photos at the working size (export/train/crf_fit.py); `crf_heaps` adds
    composite heaps (off by default: with 48 heaps the validation-fold gain was +0.40 instead of
    +0.86). `fcn.onnx` is then the FCN-alone baseline itself. With
    `crf_validation_every` = k the training photos at positions k//2, k//2 + k, ... (from
    `crf_validation_offset` instead: a second fold) are kept out of the fit and the log
    reports their mIoU with and without the CRF (hyper-parameter choice without the held-out
    photos).
  "joint" (the v2 recipe): the first `crf_warmup_epochs` train only the CRF parameters on the
    fixed FCN, then everything end to end with an auxiliary loss on the FCN scores
    (`fcn_aux_weight`). Measured: +0.04 mIoU over its own FCN at 500 px, and the joint updates
    cost the FCN 0.76 points (92.10 -> 91.34), so it is kept for reproduction only.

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

from matmap.export.data.labels import IGNORE_INDEX
from matmap.export.train.classify import cosine_lr, freeze_early
from matmap.export.train.common import (History, Timer, get_logger, load_checkpoint, optimizer_step, save_checkpoint,
                                  setup_torch, to_batch)
from matmap.export.train.samples import SegmentationSamples

FCN_STAGES = ("fcn32s", "fcn16s", "fcn8s")
ALL_STAGES = FCN_STAGES + ("crf",)


@dataclass
class StageSchedule:
    epochs: int
    iters_per_epoch: int
    lr: float


def default_schedules() -> dict[str, StageSchedule]:
    return {"fcn32s": StageSchedule(1, 60, 1e-3), "fcn16s": StageSchedule(1, 60, 1e-3),
            "fcn8s": StageSchedule(14, 50, 1e-3), "crf": StageSchedule(4, 75, 1e-3)}


def joint_crf_schedule() -> StageSchedule:
    """The v2 recipe's end-to-end CRF stage (crf_mode="joint")."""
    return StageSchedule(4, 40, 2e-4)


@dataclass
class SegmenterConfig:
    data_root: Path
    out_dir: Path
    crop: int = 224
    batch_size: int = 4
    crf_iterations: int = 3          # mean-field steps T (3 on the stride-4 grid costs what T=5 did on stride 8)
    frozen_blocks: int = 3
    backbone_lr_scale: float = 0.3   # backbone learns slower than the new FCN head
    crf_lr_scale: float = 50.0       # CRF kernel weights/thetas/compatibility (O(1) values) learn faster
    crf_mode: str = "frozen"         # "frozen": fit the CRF on the fixed FCN-8s; "joint": the v2 end-to-end stage
    crf_grid_stride: int = 4         # CRF grid, pixels per cell (the FCN-8s map is resampled onto it)
    crf_window: int = 3              # bilateral window, grid cells (odd)
    crf_spatial_radius: int = 1      # spatial Gaussian taps each side, grid cells
    crf_theta_beta: float = 10.0     # initial bilateral colour scale (0..255 levels); learned from there
    crf_working_size: int = 500      # frozen mode: SMDRA photos resized to this side, as `matmap eval` and the service
    crf_crop: int = 256              # frozen mode: training crops (multiple of 32) of the cached views
    crf_heaps: int = 0               # frozen mode: composite heaps cached next to the SMDRA photos (see the docstring)
    crf_heap_size: int = 256         # side of those heaps in px
    crf_real_views: int = 0          # frozen mode: + this many MINC-2500 and this many KTH-TIPS train photos
    crf_per_sample_loss: bool = False  # frozen mode: loss averaged per crop (centre-labelled MINC views count fully)
    crf_validation_every: int = 0    # frozen mode: > 0 keeps every k-th training photo out of the fit (validation)
    crf_validation_offset: int = -1  # position of the first validation photo (-1: k//2; e.g. 4 for a second fold)
    crf_warmup_epochs: int = 1       # joint mode: first epochs train the CRF parameters only (FCN fixed)
    fcn_aux_weight: float = 0.4      # joint mode: + this x cross-entropy of the FCN scores (keeps fcn.onnx sound)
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


def crf_options(cfg: SegmenterConfig) -> dict:
    """CrfRnn keyword arguments of the CRF stage (the grid shapes the exported graph)."""
    if cfg.crf_mode == "joint":  # the v2 recipe: CrfRnn's defaults
        return {}
    return {"grid_stride": cfg.crf_grid_stride, "window": cfg.crf_window,
            "spatial_radius": cfg.crf_spatial_radius, "theta_beta": cfg.crf_theta_beta}


def _build(stage: str, cfg: SegmenterConfig):
    from matmap.export.models import build_segmenter

    if stage != "crf":
        return build_segmenter(_arch(stage), num_classes=23, backbone_weights=None, crf_iterations=0)
    return build_segmenter(_arch(stage), num_classes=23, backbone_weights=None,
                           crf_iterations=cfg.crf_iterations, **crf_options(cfg))


def load_segmenter(ckpt_path: Path, crf_iterations: int | None = None):
    """Rebuild a segmenter from a stage checkpoint (eval mode)."""
    from matmap.export.models import build_segmenter

    state = load_checkpoint(Path(ckpt_path))
    if state is None:
        raise FileNotFoundError(f"no segmenter checkpoint at {ckpt_path}")
    t = state["crf_iterations"] if crf_iterations is None else crf_iterations
    shape = {k: state["model_config"][k] for k in ("grid_stride", "window", "spatial_radius")
             if k in state.get("model_config", {})}  # absent in checkpoints before the frozen CRF stage
    model = build_segmenter(state["arch"], num_classes=23, backbone_weights=None, crf_iterations=t, **shape)
    model.load_state_dict(state["model"])
    return model.eval()


def train_stage(stage: str, cfg: SegmenterConfig, init, data: SegmentationSamples | None = None):
    """Train one stage. init: a Classifier (fcn32s) or the previous stage's Segmenter.
    Returns (model in eval mode, checkpoint path, data) so the next stage reuses the data."""
    if stage not in ALL_STAGES:
        raise ValueError(f"stage must be one of {ALL_STAGES}, got {stage!r}")
    if stage == "crf" and cfg.crf_mode not in ("frozen", "joint"):
        raise ValueError(f"crf_mode must be 'frozen' or 'joint', got {cfg.crf_mode!r}")
    sched = cfg.schedules[stage]
    rng = setup_torch(cfg.threads, cfg.seed + ALL_STAGES.index(stage) + 1)
    log = get_logger(cfg.out_dir)
    ckpt_path = cfg.out_dir / f"{stage}.pt"
    if stage == "crf" and cfg.crf_mode == "frozen":
        return _train_crf_frozen(cfg, init, data, rng, log, ckpt_path)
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
        if state.get("crf_mode") == "frozen":
            raise ValueError(f"{ckpt_path} is a frozen-FCN CRF stage; use another --out for crf_mode='joint'")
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
                        model_config=model.config(), config={k: str(v) for k, v in asdict(cfg).items()})
        history.save()
        log.info("%s: epoch %d/%d mean loss %.4f, %.0f s so far", stage, epoch + 1, sched.epochs,
                 float(np.mean(running)), timer.seconds)
    return model.eval(), ckpt_path, data


def _load_fcn_into(model, fcn) -> None:
    """Copy every FCN weight (all but crf.*) of `fcn` into `model`; the CRF keeps its init."""
    state = {k: v for k, v in fcn.state_dict().items() if not k.startswith("crf.")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected or any(not k.startswith("crf.") for k in missing):
        raise ValueError(f"crf stage: FCN state mismatch (missing {missing}, unexpected {unexpected})")


def validation_positions(count: int, every: int, offset: int = -1) -> list[int]:
    """Training-photo positions kept out of the CRF fit: offset, offset + every, ... (< count);
    offset -1 means every // 2 (the recipe's fold); every 0: none."""
    if every <= 0:
        return []
    first = every // 2 if offset < 0 else offset
    if first >= every:
        raise ValueError(f"crf_validation_offset must be < crf_validation_every ({every}), got {offset}")
    return list(range(first, count, every))


def _crf_views(cfg: SegmenterConfig, model, data: SegmentationSamples | None, rng: np.random.Generator):
    """(fit views, validation views, data): SMDRA training photos at the working size (minus the
    validation fold) plus `crf_heaps` composite heaps, each with the frozen FCN's unaries."""
    from matmap.export.data.composites import make_heap
    from matmap.export.data.smdra import SmdraDataset
    from matmap.export.train.crf_fit import cache_views

    smdra = SmdraDataset(Path(cfg.data_root) / "smdra", "train", read_depth=False)
    count = len(smdra) if cfg.max_smdra is None else min(cfg.max_smdra, len(smdra))
    held = validation_positions(count, cfg.crf_validation_every, cfg.crf_validation_offset)
    photos = [(smdra[i].rgb, smdra[i].labels) for i in range(count)]
    fit = cache_views(model, [p for i, p in enumerate(photos) if i not in held], cfg.crf_working_size)
    val = cache_views(model, [photos[i] for i in held], cfg.crf_working_size)
    if cfg.crf_heaps > 0:
        if data is None:
            data = SegmentationSamples.build(cfg.data_root, rng, crop=cfg.crop, trashnet_per_class=cfg.trashnet_per_class,
                                             heap_prob=cfg.heap_prob, max_smdra=cfg.max_smdra,
                                             focus_prob=cfg.focus_prob)
        heaps = [make_heap(data.bank, rng, size=cfg.crf_heap_size, backgrounds=data.smdra)
                 for _ in range(cfg.crf_heaps)]
        fit += cache_views(model, heaps, None)
    if cfg.crf_real_views > 0:
        fit += cache_views(model, _real_views(cfg, rng), None)
    return fit, val, data


def _real_views(cfg: SegmenterConfig, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """`crf_real_views` MINC-2500 train patches (centre third labelled) and as many KTH-TIPS train
    photos (dense), resized to crf_crop x crf_crop so every crop of a batch has one size."""
    import cv2

    from matmap.export.data.real_samples import RealPhotos, centre_labels

    real = RealPhotos.load(Path(cfg.data_root), max_per_source=cfg.crf_real_views)
    side = cfg.crf_crop
    out = []
    for rows, dense in ((real.minc, False), (real.kth, True)):
        for rgb, label in rows:
            image = cv2.resize(rgb, (side, side), interpolation=cv2.INTER_LINEAR)
            out.append((image, np.full((side, side), label, np.uint8) if dense else centre_labels(side, label)))
    return out


def _crf_summary(crf) -> str:
    return (f"theta alpha {crf.theta_alpha.item():.1f} beta {crf.theta_beta.item():.2f} gamma "
            f"{crf.theta_gamma.item():.2f}, mean w_s {crf.spatial_weight.mean().item():.3f} "
            f"w_b {crf.bilateral_weight.mean().item():.3f}")


def _train_crf_frozen(cfg: SegmenterConfig, init, data, rng: np.random.Generator, log, ckpt_path: Path):
    """crf_mode="frozen": the FCN-8s weights of `init` stay fixed; the CRF parameters are fitted
    on crops of cached views (export/train/crf_fit.py). Returns (model, ckpt_path, data)."""
    from matmap.export.train.crf_fit import crf_step_loss, draw_crop, views_miou

    sched = cfg.schedules["crf"]
    model = _build("crf", cfg)
    _load_fcn_into(model, init)
    for p in model.parameters():
        p.requires_grad_(False)
    crf_params = list(model.crf.parameters())
    for p in crf_params:
        p.requires_grad_(True)
    base_lr = sched.lr * cfg.crf_lr_scale
    opt = torch.optim.Adam(crf_params, lr=base_lr)
    history = History(cfg.out_dir)
    state = load_checkpoint(ckpt_path)
    start_epoch = 0
    if state is not None:
        if state.get("crf_mode") != "frozen":
            raise ValueError(f"{ckpt_path} is a {state.get('crf_mode', 'joint')} CRF stage; use another --out")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        start_epoch = state["epoch"]
        rng.bit_generator.state = state["rng"]
        history.truncate("crf", "loss", start_epoch * sched.iters_per_epoch)
        log.info("crf: resumed from %s at epoch %d", ckpt_path, start_epoch)
    else:
        history.truncate("crf", "loss", 0)
    if start_epoch >= sched.epochs:
        log.info("crf: already trained (%d epochs), skipping", start_epoch)
        return model.eval(), ckpt_path, data
    model.eval()  # nothing but the CRF runs, and it has no dropout or batch norm
    fit, val, data = _crf_views(cfg, model, data, rng)
    log.info("crf (frozen FCN): %d fit views, %d validation views, %s, config %s", len(fit), len(val),
             model.crf.extra_repr(), {k: str(v) for k, v in asdict(cfg).items() if k != "schedules"}
             | {"schedule": asdict(sched)})
    if val and start_epoch == 0:
        log.info("crf: validation mIoU before fitting: FCN %.2f, FCN + CRF (init) %.2f",
                 100 * views_miou(model, val, 0), 100 * views_miou(model, val))
    total = sched.epochs * sched.iters_per_epoch
    timer = Timer()
    for epoch in range(start_epoch, sched.epochs):
        bar = tqdm(range(sched.iters_per_epoch), desc=f"crf epoch {epoch + 1}/{sched.epochs}")
        running = []
        for it in bar:
            lr = cosine_lr(base_lr, epoch * sched.iters_per_epoch + it, total, warmup=min(10, total // 5))
            for g in opt.param_groups:
                g["lr"] = lr
            batch = [draw_crop(fit[int(rng.integers(len(fit)))], cfg.crf_crop, rng) for _ in range(cfg.batch_size)]
            optimizer_step(opt, crf_step_loss(model, batch, per_sample=cfg.crf_per_sample_loss), running=running,
                           history=history, stage="crf", bar=bar)
        save_checkpoint(ckpt_path, model=model.state_dict(), optimizer=opt.state_dict(), epoch=epoch + 1,
                        rng=rng.bit_generator.state, arch=_arch("crf"), crf_iterations=model.crf_iterations,
                        crf_mode="frozen", model_config=model.config(),
                        config={k: str(v) for k, v in asdict(cfg).items()})
        history.save()
        msg = f"crf: epoch {epoch + 1}/{sched.epochs} mean loss {np.mean(running):.4f}, {timer.seconds:.0f} s so far; " \
              f"{_crf_summary(model.crf)}"
        if val:
            msg += f"; validation mIoU FCN {100 * views_miou(model, val, 0):.2f}, FCN + CRF {100 * views_miou(model, val):.2f}"
        log.info(msg)
    return model.eval(), ckpt_path, data
