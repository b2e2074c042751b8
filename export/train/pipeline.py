"""The whole recipe in one call: classify -> fcn32s -> fcn16s -> fcn8s -> crf -> final checkpoint.

The crf stage fits the CRF-RNN on the frozen FCN-8s (export/train/segment.py, crf_mode), so the
segmenter's FCN is the FCN-8s trained alone and `fcn.onnx` is its exact no-CRF baseline.

`run_all` writes into out_dir: one resumable checkpoint per stage (classifier.pt, fcn32s.pt,
..., crf.pt), history.json + loss_curves.png, train_log.txt, stage_times.json, and
`final.ckpt`, the matmap checkpoint (export/models/checkpoint.py) that `matmap export
--checkpoint` turns into segmenter.onnx / fcn.onnx / classifier.onnx.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from matmap.export.train.classify import (FINAL_CLASSIFIER_EPOCHS, FINAL_CLASSIFIER_SHARES,
                                          POLISH_CLASSIFIER_EPOCHS, POLISH_CLASSIFIER_LR, POLISH_CLASSIFIER_SHARES,
                                          ClassifierConfig, train_classifier)
from matmap.export.train.common import get_logger
from matmap.export.train.segment import (FCN_STAGES, SegmenterConfig, StageSchedule, default_schedules, load_segmenter,
                                  train_stage)

REAL_CRF_VIEWS = 150   # MINC-2500 and KTH-TIPS train photos each, next to the SMDRA photos in the CRF fit
MIXTURE_TRAINING_LINE = ("; classifier: a gated mixture of that classifier and the lab recipe's classifier "
                         "(TrashNet train minus its calib photos, SMDRA train, textures), the gate a logistic "
                         "regression on training photos (TrashNet vs MINC-2500/KTH-TIPS), the expert's temperature "
                         "fitted on TrashNet calib")
REAL_TRAINING_LINE = ("matmap real-context stage on ../shared/data, from {start}: classifier and FCN-8s "
                      "fine-tuned on MINC-2500 + KTH-TIPS train (+ TrashNet train, SMDRA train, heaps on real "
                      "photos) -> CRF-RNN T={t} fitted on the frozen FCN-8s (SMDRA train photos + MINC-2500/KTH-TIPS train) -> temperature "
                      "and known-class mask fitted on the calib splits; held out: MINC-2500 every 7th file per "
                      "class, KTH-TIPS scales 3 and 7, SMDRA every 5th image by id, TrashNet val")
TRAINING_LINE = ("matmap staged recipe on ../shared/data: ImageNet EfficientNet-Lite0 -> patch classifier "
                 "(TrashNet train + SMDRA train patches + skimage brick/grass/gravel) -> FCN-32s/16s/8s -> "
                 "CRF-RNN T={t} fitted on the frozen FCN-8s (SMDRA train photos at 500 px); "
                 "held out: SMDRA every 5th image by id, TrashNet val")


@dataclass
class RecipeConfig:
    data_root: Path
    out_dir: Path
    seed: int = 0
    threads: int = 2
    classifier: dict = field(default_factory=dict)    # ClassifierConfig overrides
    segmenter: dict = field(default_factory=dict)     # SegmenterConfig overrides
    schedules: dict[str, StageSchedule] = field(default_factory=default_schedules)
    # The shipped classifier keeps training after the FCN took its backbone (warm restart of the
    # cosine schedule, more TrashNet per batch): out_dir/classifier_final/classifier.pt.
    final_classifier_epochs: int = FINAL_CLASSIFIER_EPOCHS
    final_classifier_shares: dict = field(default_factory=lambda: dict(FINAL_CLASSIFIER_SHARES))
    polish_classifier_epochs: int = POLISH_CLASSIFIER_EPOCHS   # <= final_classifier_epochs: no polish
    polish_classifier_lr: float = POLISH_CLASSIFIER_LR
    polish_classifier_shares: dict = field(default_factory=lambda: dict(POLISH_CLASSIFIER_SHARES))
    # The real-context stage (export/train/real.py) after the lab stages; warm_start (a model
    # folder with fcn.onnx + classifier.onnx, e.g. deploy/models/v3-lab) replaces the lab stages.
    real: bool = True
    warm_start: Path | None = None
    real_overrides: dict = field(default_factory=dict)   # RealContextConfig overrides
    calibration_limit: int | None = None                 # tests: calib images per source
    # The shipped classifier is a mixture (export/models/mixture.py): the real-context classifier,
    # the lab recipe's classifier retrained without TrashNet's calib photos (export/train/expert.py)
    # and a domain gate. False: ship the real-context classifier alone (v5).
    lab_expert: bool = True
    expert_overrides: dict = field(default_factory=dict)   # ExpertConfig overrides


def _timer(out: Path):
    times_path = out / "stage_times.json"
    times = json.loads(times_path.read_text()) if times_path.is_file() else {}

    def timed(name, fn):
        t0 = time.perf_counter()
        result = fn()
        spent = time.perf_counter() - t0
        if spent > 1.0:  # a skipped (already trained) stage costs < 1 s; keep its first time
            times[name] = times.get(name, 0.0) + spent
        times_path.write_text(json.dumps(times, indent=1))
        return result
    return timed, times


def run_all(cfg: RecipeConfig) -> Path:
    """Run (or resume) every stage; returns the path of final.ckpt."""
    from matmap.export.models.checkpoint import save_checkpoint

    if cfg.real and cfg.warm_start is not None:
        return run_real(cfg)
    out = Path(cfg.out_dir)
    log = get_logger(out)
    timed, times = _timer(out)

    ccfg = ClassifierConfig(data_root=Path(cfg.data_root), out_dir=out, seed=cfg.seed, threads=cfg.threads,
                            **cfg.classifier)
    classifier, _ = timed("classify", lambda: train_classifier(ccfg))
    scfg = SegmenterConfig(data_root=Path(cfg.data_root), out_dir=out, seed=cfg.seed, threads=cfg.threads,
                           schedules=cfg.schedules, **cfg.segmenter)
    prev, data = classifier, None
    for stage in FCN_STAGES + ("crf",):
        prev, _, data = timed(stage, lambda s=stage, p=prev, d=data: train_stage(s, scfg, p, d))
    if cfg.final_classifier_epochs > ccfg.epochs:
        fcfg = ClassifierConfig(**{**ccfg.__dict__, "out_dir": out / "classifier_final",
                                   "epochs": cfg.final_classifier_epochs, "init_from": out / "classifier.pt",
                                   "source_shares": cfg.final_classifier_shares})
        classifier, _ = timed("classify_final", lambda: train_classifier(fcfg))
        if cfg.polish_classifier_epochs > cfg.final_classifier_epochs:
            pcfg = ClassifierConfig(**{**fcfg.__dict__, "out_dir": out / "classifier_polish",
                                       "epochs": cfg.polish_classifier_epochs, "lr": cfg.polish_classifier_lr,
                                       "seed": cfg.seed + 1, "init_from": out / "classifier_final" / "classifier.pt",
                                       "source_shares": cfg.polish_classifier_shares})
            classifier, _ = timed("classify_polish", lambda: train_classifier(pcfg))
    if cfg.real:
        fcn8s = load_segmenter(out / "fcn8s.pt")
        return run_real(cfg, classifier_init=classifier, fcn_init=fcn8s, start="the lab stages above")
    final = out / "final.ckpt"
    save_checkpoint(final, segmenter=prev, classifier=classifier,
                    training=TRAINING_LINE.format(t=prev.crf_iterations),
                    extra={"stage_seconds": times, "seed": cfg.seed})
    log.info("recipe done: %s (stage seconds %s)", final, {k: round(v) for k, v in times.items()})
    return final


def run_real(cfg: RecipeConfig, *, classifier_init=None, fcn_init=None, start: str | None = None) -> Path:
    """The real-context stage: fine-tune classifier and FCN-8s (export/train/real.py), fit the CRF
    on the frozen FCN-8s (out/crf_real/crf.pt), calibrate (export/train/calibrate.py), write
    final.ckpt and calibration.json. Inits: the given models, else cfg.warm_start's ONNX files."""
    from matmap.export.models.checkpoint import save_checkpoint
    from matmap.export.train.calibrate import calibrate
    from matmap.export.train.real import RealContextConfig, finetune_classifier, finetune_fcn

    out = Path(cfg.out_dir)
    log = get_logger(out)
    timed, times = _timer(out)
    rcfg = RealContextConfig(data_root=Path(cfg.data_root), out_dir=out, warm_start=cfg.warm_start, seed=cfg.seed,
                             threads=cfg.threads, **cfg.real_overrides)
    classifier = timed("cls_real", lambda: finetune_classifier(rcfg, init=classifier_init))
    fcn = timed("fcn_real", lambda: finetune_fcn(rcfg, init=fcn_init))
    # the CRF fitted on SMDRA photos alone lowered the calib patch-centre accuracy of the phase-2 FCN
    # (MINC-2500 84.6% -> 76.8%, KTH-TIPS 85.2% -> 75.3%): it is fitted on real photos too
    seg_over = {"crf_real_views": REAL_CRF_VIEWS, "crf_per_sample_loss": True, **cfg.segmenter}
    scfg = SegmenterConfig(data_root=Path(cfg.data_root), out_dir=out / "crf_real", seed=cfg.seed, threads=cfg.threads,
                           schedules=cfg.schedules, **seg_over)
    segmenter, _, _ = timed("crf_real", lambda: train_stage("crf", scfg, fcn))
    report = timed("calibrate", lambda: calibrate(segmenter, classifier, Path(cfg.data_root),
                                                  limit=cfg.calibration_limit, seed=cfg.seed, log=log.info,
                                                  cache=out / "calibration_segmenter.json"))
    record = json.loads(report.to_json())
    if cfg.lab_expert:
        classifier, mixture = timed("cls_mixture", lambda: lab_mixture(cfg, classifier, rcfg.cls_size, log))
        record["mixture"] = mixture.to_dict()
    (out / "calibration.json").write_text(json.dumps(record, indent=1))
    final = out / "final.ckpt"
    start = start or f"the shipped model in {cfg.warm_start}"
    training = REAL_TRAINING_LINE.format(start=start, t=segmenter.crf_iterations)
    if cfg.lab_expert:
        training += MIXTURE_TRAINING_LINE
    save_checkpoint(final, segmenter=segmenter, classifier=classifier, training=training,
                    extra={"stage_seconds": times, "seed": cfg.seed,
                           "measurement_confidence": report.measurement_confidence})
    log.info("real-context recipe done: %s (stage seconds %s)", final, {k: round(v) for k, v in times.items()})
    return final


def lab_mixture(cfg: RecipeConfig, general, size: int, log):
    """Train (or resume) the lab expert in cfg.out_dir, then fit its temperature and the gate
    (export/train/mixture.py); returns (MixtureClassifier, MixtureReport)."""
    from matmap.export.train.expert import ExpertConfig, train_lab_expert
    from matmap.export.train.mixture import build_lab_mixture

    ecfg = ExpertConfig(data_root=Path(cfg.data_root), out_dir=Path(cfg.out_dir), seed=cfg.seed, threads=cfg.threads,
                        **cfg.expert_overrides)
    expert = train_lab_expert(ecfg)
    return build_lab_mixture(general, expert, Path(cfg.data_root), size=size, limit=cfg.calibration_limit,
                             log=log.info)


def stage_checkpoint_to_matmap(stage_ckpt: Path, out: Path, training: str) -> Path:
    """Wrap one stage checkpoint (e.g. fcn8s.pt, the FCN trained alone) as a matmap checkpoint,
    so `matmap export` can write its ONNX for the FCN-alone baseline."""
    from matmap.export.models.checkpoint import save_checkpoint
    from matmap.export.train.segment import load_segmenter

    return save_checkpoint(out, segmenter=load_segmenter(stage_ckpt), training=training)


def calibration_folder(data_root: Path, run_dir: Path, per_source: int = 24) -> Path:
    """run_dir/calib: symlinks to training photos only (SMDRA train, TrashNet train), so int8
    calibration never sees a held-out image."""
    from matmap.export.data.smdra import SmdraDataset
    from matmap.export.data.trashnet import TrashnetDataset

    folder = Path(run_dir) / "calib"
    folder.mkdir(parents=True, exist_ok=True)
    smdra = SmdraDataset(Path(data_root) / "smdra", "train", read_depth=False)
    trash = TrashnetDataset(Path(data_root) / "trashnet", "train")
    picks = [Path(data_root) / "smdra" / r["rgb"] for r in smdra.records[:: max(1, len(smdra) // per_source)]]
    picks += [it.path for it in trash.items[:: max(1, len(trash) // per_source)]]
    for k, src in enumerate(picks):
        link = folder / f"{k:03d}_{src.name}"
        if not link.exists():
            link.symlink_to(src.resolve())
    return folder


def export_recipe(run_dir: Path, export_dir: Path, *, int8_calib_dir: Path | None = None) -> list[Path]:
    """ONNX of final.ckpt into export_dir (segmenter with the T it was trained with, fcn, classifier;
    int8 if calib dir given), and the FCN-8s trained alone (before the CRF stage) into
    run_dir/fcn8s_alone/fcn.onnx."""
    from matmap.export.onnx_export import export_all

    run_dir, export_dir = Path(run_dir), Path(export_dir)
    written = export_all(export_dir, checkpoint=run_dir / "final.ckpt",  # the T it was trained with
                         int8=int8_calib_dir is not None, calib_dir=int8_calib_dir)
    real = run_dir / "fcn_real" / "fcn8s.pt"
    stage = real if real.is_file() else run_dir / "fcn8s.pt"
    alone = stage_checkpoint_to_matmap(stage, run_dir / "fcn8s_alone.ckpt",
                                       training="FCN-8s stage alone (before the CRF stage)")
    written += export_all(run_dir / "fcn8s_alone", checkpoint=alone, crf_iterations=5)
    written += export_uncalibrated(run_dir)
    return written


def export_uncalibrated(run_dir: Path) -> list[Path]:
    """final.ckpt without its calibration (temperature 1, every class allowed) into
    run_dir/uncalibrated/: the "before" of `matmap eval calibration`."""
    from matmap.export.models import load_checkpoint
    from matmap.export.models.checkpoint import save_checkpoint
    from matmap.export.onnx_export import export_all

    ckpt = load_checkpoint(Path(run_dir) / "final.ckpt")
    ckpt.segmenter.calibration.set(1.0, None)
    ckpt.segmenter.fcn_calibration = None
    for part in (getattr(ckpt.classifier, "general", None), getattr(ckpt.classifier, "expert", None), ckpt.classifier):
        if part is not None:   # a mixture: both experts too
            part.calibration.set(1.0, None)
    raw = save_checkpoint(Path(run_dir) / "uncalibrated.ckpt", segmenter=ckpt.segmenter, classifier=ckpt.classifier,
                          training=ckpt.training + " (uncalibrated: temperature 1, no class mask)")
    return export_all(Path(run_dir) / "uncalibrated", checkpoint=raw)
