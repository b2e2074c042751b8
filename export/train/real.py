"""Stage "real context": the shipped lab model learns real rooms and close-ups.

Warm start: the FCN-8s and the patch classifier of a shipped model folder (`warm_start`,
e.g. deploy/models/v3-lab: fcn.onnx, classifier.onnx), recovered exactly from the ONNX files
(export/models/from_onnx.py; batch norms folded, so they stay in eval mode here).

- Classifier: batches mixed by `cls_shares` over TrashNet train photos, SMDRA train patches,
  texture patches, MINC-2500 train patches (crops that keep the centre) and KTH-TIPS train
  photos, class-balanced inside each source (the paper's stage 2 on real MINC patches).
- FCN-8s: batches mixed by `fcn_shares` over SMDRA train crops (dense polygons), composite
  heaps on SMDRA floors, texture photos and the real photos (KTH fully labelled, MINC centre
  third), MINC-2500 train patches (centre third supervised, the rest ignored) and KTH-TIPS
  train photos (dense).

Checkpoints `cls_real/classifier.pt` and `fcn_real/fcn8s.pt` in out_dir (each with its own log
and loss curves, so the two can run at once in two processes), one per epoch; a rerun resumes.
The CRF is fitted afterwards on the frozen result (export/train/segment.py, crf stage), then
the outputs are calibrated (export/train/calibrate.py).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from matmap.export.data.augment import augment_segmentation, color_jitter, random_flip_turn
from matmap.export.data.composites import make_heap
from matmap.export.data.labels import IGNORE_INDEX
from matmap.export.data.real_samples import (RealPhotos, dense_segmentation_sample, minc_classification_sample,
                                      minc_segmentation_sample)
from matmap.export.train.samples import TILE, ClassifierSamples, SegmentationSamples, balanced_weights
from matmap.export.train.classify import cosine_lr, freeze_early
from matmap.export.train.common import (History, Timer, get_logger, load_checkpoint, optimizer_step, save_checkpoint,
                                  setup_torch, to_batch)

CLS_STAGE, FCN_STAGE = "cls_real", "fcn_real"


@dataclass(frozen=True)
class Phase:
    """One fine-tuning phase: its own checkpoint folder `out_dir/<name>/`, cosine schedule and
    source shares; a phase starts from the previous phase's result."""
    name: str
    epochs: int
    iters: int
    lr: float
    shares: dict
    # FCN: cross-entropy averaged per sample, then over the batch, so a MINC patch (only its
    # centre third labelled, 1/9 of its pixels) weighs as much as a densely labelled crop; False:
    # averaged over every labelled pixel of the batch (MINC then gets ~1/9 of its share)
    per_sample_loss: bool = False
    # classifier: the backbone's learning rate as a fraction of `lr` (0: the backbone is frozen,
    # only the linear layer learns: a linear probe); None: the whole net at `lr`
    backbone_lr_scale: float | None = None
    # classifier: knowledge distillation (Hinton et al. 2015) from the lab classifier
    # (RealContextConfig.cls_teacher) on the samples of these sources: their loss is
    # (1 - distill_weight) x cross-entropy with the label + distill_weight x T^2 x KL(teacher || student)
    # at temperature distill_temperature; other sources keep the label alone
    distill_sources: tuple = ()
    distill_weight: float = 0.0
    distill_temperature: float = 2.0
    # classifier: these sources' samples are distilled (same weight and temperature) from the
    # phase's own start, frozen: learning without forgetting (Li & Hoiem 2016), so a phase that
    # moves the backbone for one source keeps what the others taught
    retain_sources: tuple = ()


def default_cls_phases() -> tuple[Phase, ...]:
    """Linear probe, then fine-tuning (LP-FT, Kumar et al. 2022), from ImageNet weights.

    The v4 recipe fine-tuned the lab classifier (deploy/models/v3-lab), whose backbone had
    already given up much of what ImageNet taught it: a linear probe on its features reached
    90.7% on the MINC-2500 calib split against 93.1% for the ImageNet backbone, and the
    classifier itself stopped at 86.2%. So the classifier now starts from ImageNet: the linear
    layer learns on the frozen backbone first (a random head would send large gradients into
    the features), then the backbone follows at a tenth of the rate."""
    shares = {"trashnet": 0.45, "minc": 0.3, "kth": 0.1, "smdra": 0.1, "texture": 0.05}
    return (Phase(CLS_STAGE + "_probe", 3, 80, 3e-3, shares, backbone_lr_scale=0.0),
            Phase(CLS_STAGE, 10, 80, 1e-3, shares, backbone_lr_scale=0.1),
            # a warm restart with more MINC-2500: the fine-tuning phase ended at 88.9% on the
            # MINC-2500 calib split (KTH-TIPS calib 100%), its loss still falling
            Phase(CLS_STAGE + "_2", 6, 80, 4e-4,
                  {"trashnet": 0.4, "minc": 0.4, "kth": 0.08, "smdra": 0.08, "texture": 0.04}, backbone_lr_scale=0.25),
            # more TrashNet: after phase 2, TrashNet *val* was at 90.0% (v4: 95.5%), MINC-2500 val at
            # 91.9% (a look at val, disclosed in docs/training.md; v5 had no TrashNet calib split)
            Phase(CLS_STAGE + "_3", 6, 80, 3e-4,
                  {"trashnet": 0.6, "minc": 0.3, "kth": 0.04, "smdra": 0.04, "texture": 0.02}, backbone_lr_scale=0.3))


def trashnet_distill_phase() -> Phase:
    """The v7 trial's fifth classifier phase (not in the defaults; docs/training.md): phase 3's
    shares and rates for 8 x 80 iterations, its TrashNet samples distilled from the lab
    classifier (deploy/models/v3-lab, 95.5% on TrashNet val) at weight 0.8, temperature 2."""
    return Phase(CLS_STAGE + "_kd", 8, 80, 3e-4,
                 {"trashnet": 0.6, "minc": 0.3, "kth": 0.04, "smdra": 0.04, "texture": 0.02}, backbone_lr_scale=0.3,
                 distill_sources=("trashnet",), distill_weight=0.8, distill_temperature=2.0)


def default_fcn_phases() -> tuple[Phase, ...]:
    return (Phase(FCN_STAGE, 16, 60, 3e-4, {"smdra": 0.3, "heap": 0.2, "minc": 0.3, "kth": 0.2}),
            # phase 1 reached 76.0% patch-centre accuracy on the MINC-2500 *calib* split (carpet 59%):
            # its pixel-averaged loss gave MINC patches ~1/9 of their share; per-sample loss, more MINC
            Phase(FCN_STAGE + "_2", 7, 60, 3e-4, {"smdra": 0.25, "heap": 0.15, "minc": 0.4, "kth": 0.2},
                  per_sample_loss=True))


@dataclass
class RealContextConfig:
    data_root: Path
    out_dir: Path
    warm_start: Path | None           # a model folder with fcn.onnx and classifier.onnx (None: pass init models)
    seed: int = 0
    threads: int = 1
    frozen_blocks: int = 3
    cls_size: int = 192
    cls_batch: int = 16
    # where the classifier starts: "imagenet" (the shipped ImageNet weights, always) or
    # "previous" (the lab stages' classifier passed as `init`, else cfg.warm_start/classifier.onnx)
    cls_init: str = "imagenet"
    cls_phases: tuple = field(default_factory=default_cls_phases)
    fcn_crop: int = 224
    fcn_batch: int = 8
    fcn_phases: tuple = field(default_factory=default_fcn_phases)
    backbone_lr_scale: float = 0.3
    real_backgrounds: int = 150       # per real source, for the heaps
    max_trashnet: int | None = None   # tests use a handful
    max_smdra: int | None = None
    max_real: int | None = None
    trashnet_per_class: int = 80
    # the classifier's TrashNet photos: "train" (the whole train/ folder, the shipped model) or
    # "train-calib" (TrashNet's calib split, every 7th train/ photo, kept out, so classifier
    # decisions can be taken on it; docs/training.md has the trial and why it did not ship)
    cls_trashnet_split: str = "train"
    # True: the exported classifier averages its logits over the image and its mirror image
    # (Classifier.flip_average). Off: after the last phase it changed nothing on the calib
    # splits (docs/training.md) and it doubles the classifier's cost
    cls_flip_average: bool = False

    # the teacher of phases that distil: a classifier.onnx; None: the `init` classifier passed to
    # finetune_classifier (the lab stages'), else cfg.warm_start/classifier.onnx
    cls_teacher: Path | None = None

    def describe(self) -> dict:
        return {k: str(v) for k, v in asdict(self).items()}


def distillation_loss(logits: torch.Tensor, labels: torch.Tensor, teacher_logits: torch.Tensor | None,
                      distilled: torch.Tensor, *, weight: float, temperature: float,
                      label_smoothing: float = 0.05) -> torch.Tensor:
    """Batch mean of each sample's loss. logits [N,C] (student), labels [N] int64, distilled [N] bool,
    teacher_logits [distilled.sum(),C] (the distilled rows, in order; None when none is).
    A distilled sample: (1 - weight) x CE(label) + weight x T^2 x KL(softmax(t/T) || softmax(s/T));
    the others: CE(label). T^2 keeps the soft term's gradient on the scale of the hard one."""
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"distill_weight must be in [0, 1], got {weight}")
    if temperature <= 0:
        raise ValueError(f"distill_temperature must be > 0, got {temperature}")
    loss = F.cross_entropy(logits, labels, label_smoothing=label_smoothing, reduction="none")
    if teacher_logits is None or weight == 0.0 or not bool(distilled.any()):
        return loss.mean()
    if teacher_logits.shape != (int(distilled.sum()), logits.shape[1]):
        raise ValueError(f"teacher logits {tuple(teacher_logits.shape)} for {int(distilled.sum())} distilled rows "
                         f"of {logits.shape[1]} classes")
    soft = F.kl_div(F.log_softmax(logits[distilled] / temperature, dim=1),
                    F.log_softmax(teacher_logits / temperature, dim=1), log_target=True,
                    reduction="none").sum(1) * temperature ** 2
    loss = loss.clone()
    loss[distilled] = (1.0 - weight) * loss[distilled] + weight * soft
    return loss.mean()


def per_sample_cross_entropy(scores: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Pixel cross-entropy averaged over each sample's labelled pixels (255 ignored), then over
    the samples that label any pixel."""
    pixel = F.cross_entropy(scores, labels, ignore_index=IGNORE_INDEX, reduction="none")   # [N,H,W]
    valid = (labels != IGNORE_INDEX).flatten(1).sum(1)
    per_sample = pixel.flatten(1).sum(1) / valid.clamp_min(1)
    keep = valid > 0
    return per_sample[keep].mean() if keep.any() else pixel.sum() * 0.0


def _batchnorm_eval(model: torch.nn.Module) -> None:
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.eval()


def _source_weights(sources: list[str], labels: list[int], shares: dict[str, float]) -> np.ndarray:
    """Per-entry probability: sources by `shares` (renormalised over those present), classes
    balanced within a source."""
    sources, labels = np.asarray(sources), np.asarray(labels)
    present = {s: shares.get(s, 0.0) for s in np.unique(sources)}
    total = sum(present.values())
    if total <= 0:
        raise ValueError(f"no share for the sources present {sorted(present)}")
    p = np.zeros(len(labels))
    for s, share in present.items():
        m = sources == s
        if share > 0:
            p[m] = balanced_weights(labels[m]) * share / total
    return p


def _resume(path: Path, model, opt, rng, history: History, stage: str, iters: int, log) -> int:
    state = load_checkpoint(path)
    if state is None:
        history.truncate(stage, "loss", 0)
        return 0
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    rng.bit_generator.state = state["rng"]
    history.truncate(stage, "loss", state["epoch"] * iters)
    log.info("%s: resumed from %s at epoch %d", stage, path, state["epoch"])
    return int(state["epoch"])


def finetune_classifier(cfg: RealContextConfig, init=None):
    """Every classifier phase in turn; returns the result (eval mode). init: the lab stages'
    classifier, the start when cfg.cls_init == "previous" (None: cfg.warm_start's)."""
    from matmap.export.models import build_classifier
    from matmap.export.models.from_onnx import classifier_from_onnx

    if cfg.cls_init not in ("imagenet", "previous"):
        raise ValueError(f"cls_init must be 'imagenet' or 'previous', got {cfg.cls_init!r}")
    if cfg.cls_init == "imagenet":
        model = build_classifier(num_classes=23, pretrained=True)
    elif init is not None:
        model = init
    else:
        model = classifier_from_onnx(Path(cfg.warm_start) / "classifier.onnx")
    teacher = _teacher(cfg, init) if any(p.distill_weight > 0 and p.distill_sources for p in cfg.cls_phases) else None
    model.flip_average = False            # training and the per-phase calib accuracy: one view
    for k, phase in enumerate(cfg.cls_phases):
        model = _classifier_phase(cfg, model, phase, seed=cfg.seed + 10 * k, teacher=teacher)
    model.flip_average = cfg.cls_flip_average
    if cfg.cls_flip_average:
        get_logger(cfg.out_dir / cfg.cls_phases[-1].name).info(
            "classifier with test-time flip: calib accuracy %s",
            calib_accuracy(model, cfg.data_root, size=cfg.cls_size, limit=cfg.max_real,
                           trashnet=_trashnet_held_out(cfg)))
    return model


def _teacher(cfg: RealContextConfig, init):
    """The frozen teacher of distilling phases (a copy: eval mode, one view, no gradients)."""
    from matmap.export.models.from_onnx import classifier_from_onnx

    if cfg.cls_teacher is not None:
        teacher = classifier_from_onnx(cfg.cls_teacher)
    elif init is not None:
        teacher = init
    elif cfg.warm_start is not None:
        teacher = classifier_from_onnx(Path(cfg.warm_start) / "classifier.onnx")
    else:
        raise ValueError("a classifier phase distils but there is no teacher: set cls_teacher, pass init "
                         "or set warm_start")
    teacher = _frozen_copy(teacher)
    teacher.flip_average = False
    return teacher


def _frozen_copy(model):
    import copy

    frozen = copy.deepcopy(model).eval()
    for p in frozen.parameters():
        p.requires_grad_(False)
    return frozen


def _teacher_logits(x: torch.Tensor, taught: torch.Tensor, kept: torch.Tensor, teacher, own_start):
    """[N,C] soft-target logits: the teacher's on `taught` rows, the phase start's on `kept` rows
    (zeros elsewhere: those rows take the label only); None when no row is either."""
    out = None
    with torch.no_grad():
        for mask, net in ((taught, teacher), (kept, own_start)):
            if not bool(mask.any()):
                continue
            if net is None:
                raise ValueError("a distilling phase has samples to distil but no network to distil them from")
            z = net(x[mask])
            if out is None:
                out = z.new_zeros(len(x), z.shape[1])
            out[mask] = z
    return out


def _trashnet_held_out(cfg: RealContextConfig) -> bool:
    return cfg.cls_trashnet_split == "train-calib"


def _classifier_phase(cfg: RealContextConfig, model, phase: Phase, seed: int, teacher=None):
    stage = phase.name
    rng = setup_torch(cfg.threads, seed)
    out = cfg.out_dir / phase.name
    log = get_logger(out)
    opt = torch.optim.AdamW(_classifier_groups(model, phase, cfg.frozen_blocks), lr=phase.lr, weight_decay=1e-4)
    history = History(out)
    path = out / "classifier.pt"
    if set(phase.distill_sources) & set(phase.retain_sources):
        raise ValueError(f"{stage}: sources {sorted(set(phase.distill_sources) & set(phase.retain_sources))} "
                         "are both distilled from the teacher and retained")
    own_start = _frozen_copy(model) if phase.retain_sources and phase.distill_weight > 0 else None
    start = _resume(path, model, opt, rng, history, stage, phase.iters, log)
    if start >= phase.epochs:
        log.info("%s: already trained (%d epochs), skipping", stage, start)
        return model.eval()
    lab = ClassifierSamples.build(cfg.data_root, rng, size=cfg.cls_size, max_trashnet=cfg.max_trashnet,
                                  trashnet_split=cfg.cls_trashnet_split)
    real = RealPhotos.load(cfg.data_root, max_per_source=cfg.max_real)
    entries = [(kind, i) for i, (kind, _, _) in enumerate(lab.entries)]
    entries += [("minc", i) for i in range(len(real.minc))] + [("kth", i) for i in range(len(real.kth))]
    labels = [e[2] for e in lab.entries] + [r[1] for r in real.minc] + [r[1] for r in real.kth]
    probs = _source_weights([e[0] for e in entries], labels, phase.shares)
    log.info("%s: %d lab entries, %d MINC-2500, %d KTH-TIPS train; config %s", stage,
             len(lab.entries), len(real.minc), len(real.kth), cfg.describe())

    def draw(k: int) -> tuple[np.ndarray, int]:
        kind, i = entries[k]
        if kind == "minc":
            return minc_classification_sample(real.minc[i][0], rng, size=cfg.cls_size), real.minc[i][1]
        if kind == "kth":
            rgb, label = real.kth[i]
            return dense_segmentation_sample(rgb, label, rng, crop=cfg.cls_size)[0], label
        return lab.draw(i, rng)

    total, timer = phase.epochs * phase.iters, Timer()
    for epoch in range(start, phase.epochs):
        model.train()
        _batchnorm_eval(model)
        running = []
        bar = tqdm(range(phase.iters), desc=f"{stage} epoch {epoch + 1}/{phase.epochs}")
        for it in bar:
            lr = cosine_lr(phase.lr, epoch * phase.iters + it, total)
            for g in opt.param_groups:
                g["lr"] = lr * g["scale"]
            picks = [int(k) for k in rng.choice(len(entries), size=cfg.cls_batch, p=probs)]
            batch = [draw(k) for k in picks]
            x = to_batch([b[0] for b in batch])
            y = torch.tensor([b[1] for b in batch])
            taught = torch.tensor([entries[k][0] in phase.distill_sources for k in picks])
            kept = torch.tensor([entries[k][0] in phase.retain_sources for k in picks])
            distilled, teacher_logits = taught | kept, None
            if phase.distill_weight > 0 and bool(distilled.any()):
                teacher_logits = _teacher_logits(x, taught, kept, teacher, own_start)[distilled]
            loss = distillation_loss(model(x), y, teacher_logits, distilled, weight=phase.distill_weight,
                                     temperature=phase.distill_temperature)
            optimizer_step(opt, loss, running=running, history=history, stage=stage, bar=bar)
        save_checkpoint(path, model=model.state_dict(), optimizer=opt.state_dict(), epoch=epoch + 1,
                        rng=rng.bit_generator.state, config=cfg.describe())
        history.save()
        log.info("%s: epoch %d/%d mean loss %.4f, %.0f s so far", stage, epoch + 1, phase.epochs,
                 float(np.mean(running)), timer.seconds)
    model.eval()
    log.info("%s: calib accuracy %s", stage, calib_accuracy(model, cfg.data_root, size=cfg.cls_size,
                                                           limit=cfg.max_real, trashnet=_trashnet_held_out(cfg)))
    return model


def calib_accuracy(classifier, data_root: Path, *, size: int, limit: int | None = None,
                   trashnet: bool = True) -> dict[str, float]:
    """The classifier's accuracy on each source's *calib* split (MINC-2500, KTH-TIPS, TrashNet;
    never val): the whole photo resized to `size`, as `matmap eval` reads it. Progress of training,
    and the place for recipe decisions (val is for reporting)."""
    from matmap.export.data.trashnet import TrashnetDataset
    from matmap.export.train.calibrate import calib_images, classifier_logits, labelled_rows

    try:
        data = calib_images(Path(data_root), limit)
    except FileNotFoundError:   # neither source present
        data = {}
    try:   # trashnet False: the classifier trained on those photos (cls_trashnet_split "train")
        trash = TrashnetDataset(Path(data_root) / "trashnet", "calib") if trashnet else None
    except FileNotFoundError:   # no TrashNet, or too few photos for a calib split
        trash = None
    if trash is not None:
        data["trashnet"] = labelled_rows(trash, limit)
    out = {}
    for name, rows in data.items():
        pred = classifier_logits(classifier, [rgb for rgb, _ in rows], size).argmax(1).numpy()
        out[name] = round(float((pred == np.array([y for _, y in rows])).mean()), 4)
    return out


def _classifier_groups(model, phase: Phase, frozen_blocks: int) -> list[dict]:
    """AdamW parameter groups, each with its `scale` of the phase's rate: the backbone (past its
    `frozen_blocks` early blocks) at phase.backbone_lr_scale, the linear layer at 1. A scale of
    0 freezes the whole backbone (requires_grad False: no backward pass through it)."""
    for p in model.parameters():
        p.requires_grad_(True)
    freeze_early(model.backbone, frozen_blocks)
    if phase.backbone_lr_scale is None:
        return [{"params": [p for p in model.parameters() if p.requires_grad], "scale": 1.0}]
    if phase.backbone_lr_scale < 0:
        raise ValueError(f"backbone_lr_scale must be >= 0, got {phase.backbone_lr_scale}")
    head = [p for n, p in model.named_parameters() if not n.startswith("backbone.")]
    if phase.backbone_lr_scale == 0:
        for p in model.backbone.parameters():
            p.requires_grad_(False)
        return [{"params": head, "scale": 1.0}]
    backbone = [p for p in model.backbone.parameters() if p.requires_grad]
    return [{"params": backbone, "scale": phase.backbone_lr_scale}, {"params": head, "scale": 1.0}]


def finetune_fcn(cfg: RealContextConfig, init=None):
    """Every FCN phase in turn; returns the FCN-8s (T=0, eval mode). init: an FCN-8s Segmenter to
    start from; None: cfg.warm_start/fcn.onnx."""
    from matmap.export.models.from_onnx import segmenter_from_onnx

    model = segmenter_from_onnx(Path(cfg.warm_start) / "fcn.onnx") if init is None else init
    for k, phase in enumerate(cfg.fcn_phases):
        model = _fcn_phase(cfg, model, phase, seed=cfg.seed + 1 + 10 * k)
    return model


def _fcn_phase(cfg: RealContextConfig, model, phase: Phase, seed: int):
    stage = phase.name
    rng = setup_torch(cfg.threads, seed)
    out = cfg.out_dir / phase.name
    log = get_logger(out)
    freeze_early(model.backbone, cfg.frozen_blocks)
    backbone = [p for p in model.backbone.parameters() if p.requires_grad]
    rest = [p for n, p in model.named_parameters() if not n.startswith(("backbone.", "crf.")) and p.requires_grad]
    opt = torch.optim.AdamW([{"params": backbone, "scale": cfg.backbone_lr_scale}, {"params": rest, "scale": 1.0}],
                            lr=phase.lr, weight_decay=1e-4)
    history = History(out)
    path = out / "fcn8s.pt"
    start = _resume(path, model, opt, rng, history, stage, phase.iters, log)
    if start >= phase.epochs:
        log.info("%s: already trained (%d epochs), skipping", stage, start)
        return model.eval()
    lab = SegmentationSamples.build(cfg.data_root, rng, crop=cfg.fcn_crop, trashnet_per_class=cfg.trashnet_per_class,
                                    max_smdra=cfg.max_smdra)
    real = RealPhotos.load(cfg.data_root, max_per_source=cfg.max_real)
    backgrounds = lab.smdra + real.backgrounds(cfg.real_backgrounds, rng)
    entries = [("smdra", 0, 0), ("heap", 0, 0)]  # one entry each: drawn at random inside
    entries += [("minc", i, lab_) for i, (_, lab_) in enumerate(real.minc)]
    entries += [("kth", i, lab_) for i, (_, lab_) in enumerate(real.kth)]
    probs = _source_weights([e[0] for e in entries], [e[2] for e in entries], phase.shares)
    log.info("%s: warm start %s; %d SMDRA photos, %d heap objects, %d backgrounds, %d MINC-2500, %d KTH-TIPS; "
             "config %s", stage, cfg.warm_start, len(lab.smdra), len(lab.bank), len(backgrounds),
             len(real.minc), len(real.kth), cfg.describe())

    def draw(k: int) -> tuple[np.ndarray, np.ndarray]:
        kind, i, label = entries[k]
        if kind == "smdra":
            rgb, labels = lab.smdra[int(rng.integers(len(lab.smdra)))]
            focus = labels != TILE if rng.random() < lab.focus_prob else None
            return augment_segmentation(rgb, labels, rng, crop=cfg.fcn_crop, scale_range=lab.scale_range, focus=focus)
        if kind == "heap":
            rgb, labels = make_heap(lab.bank, rng, size=cfg.fcn_crop, backgrounds=backgrounds, texture_prob=0.25)
            rgb, labels = random_flip_turn(rgb, labels, rng)
            return color_jitter(rgb, rng), labels
        if kind == "minc":
            return minc_segmentation_sample(real.minc[i][0], label, rng, crop=cfg.fcn_crop)
        return dense_segmentation_sample(real.kth[i][0], label, rng, crop=cfg.fcn_crop)

    total, timer = phase.epochs * phase.iters, Timer()
    for epoch in range(start, phase.epochs):
        model.train()
        _batchnorm_eval(model)
        running = []
        bar = tqdm(range(phase.iters), desc=f"{stage} epoch {epoch + 1}/{phase.epochs}")
        for it in bar:
            lr = cosine_lr(phase.lr, epoch * phase.iters + it, total)
            for g in opt.param_groups:
                g["lr"] = lr * g["scale"]
            batch = [draw(int(k)) for k in rng.choice(len(entries), size=cfg.fcn_batch, p=probs)]
            x = to_batch([b[0] for b in batch])
            y = torch.from_numpy(np.stack([b[1] for b in batch]).astype(np.int64))
            scores = model(x)["scores"]
            loss = per_sample_cross_entropy(scores, y) if phase.per_sample_loss else \
                F.cross_entropy(scores, y, ignore_index=IGNORE_INDEX)
            optimizer_step(opt, loss, running=running, history=history, stage=stage, bar=bar)
        save_checkpoint(path, model=model.state_dict(), optimizer=opt.state_dict(), epoch=epoch + 1,
                        rng=rng.bit_generator.state, arch=model.arch, crf_iterations=0,
                        model_config=model.config(), config=cfg.describe())
        history.save()
        log.info("%s: epoch %d/%d mean loss %.4f, %.0f s so far", stage, epoch + 1, phase.epochs,
                 float(np.mean(running)), timer.seconds)
    return model.eval()
