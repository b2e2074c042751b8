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

from export.train.classify import ClassifierConfig, train_classifier
from export.train.common import get_logger
from export.train.segment import FCN_STAGES, SegmenterConfig, StageSchedule, default_schedules, train_stage

TRAINING_LINE = ("matmap staged recipe on ../shared/data: ImageNet EfficientNet-Lite0 -> patch classifier "
                 "(TrashNet train + SMDRA train patches + skimage brick/grass/gravel) -> FCN-32s/16s/8s -> "
                 "CRF-RNN T={t} fitted on the frozen FCN-8s (SMDRA train photos at 500 px); "
                 "held out: SMDRA every 5th image by id, TrashNet val")


FINAL_CLASSIFIER_EPOCHS = 10
FINAL_CLASSIFIER_SHARES = {"trashnet": 0.8, "smdra": 0.15, "texture": 0.05}
# then a second warm restart at a lower rate, more TrashNet per batch (epochs 11-18):
# out_dir/classifier_polish/classifier.pt is the shipped classifier
POLISH_CLASSIFIER_EPOCHS = 18
POLISH_CLASSIFIER_LR = 4e-4
POLISH_CLASSIFIER_SHARES = {"trashnet": 0.9, "smdra": 0.075, "texture": 0.025}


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


def run_all(cfg: RecipeConfig) -> Path:
    """Run (or resume) every stage; returns the path of final.ckpt."""
    from export.models.checkpoint import save_checkpoint

    out = Path(cfg.out_dir)
    log = get_logger(out)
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
    final = out / "final.ckpt"
    save_checkpoint(final, segmenter=prev, classifier=classifier,
                    training=TRAINING_LINE.format(t=prev.crf_iterations),
                    extra={"stage_seconds": times, "seed": cfg.seed})
    log.info("recipe done: %s (stage seconds %s)", final, {k: round(v) for k, v in times.items()})
    return final


def stage_checkpoint_to_matmap(stage_ckpt: Path, out: Path, training: str) -> Path:
    """Wrap one stage checkpoint (e.g. fcn8s.pt, the FCN trained alone) as a matmap checkpoint,
    so `matmap export` can write its ONNX for the FCN-alone baseline."""
    from export.models.checkpoint import save_checkpoint
    from export.train.segment import load_segmenter

    return save_checkpoint(out, segmenter=load_segmenter(stage_ckpt), training=training)


def calibration_folder(data_root: Path, run_dir: Path, per_source: int = 24) -> Path:
    """run_dir/calib: symlinks to training photos only (SMDRA train, TrashNet train), so int8
    calibration never sees a held-out image."""
    from export.data.smdra import SmdraDataset
    from export.data.trashnet import TrashnetDataset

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
    from export.onnx_export import export_all

    run_dir, export_dir = Path(run_dir), Path(export_dir)
    written = export_all(export_dir, checkpoint=run_dir / "final.ckpt",  # the T it was trained with
                         int8=int8_calib_dir is not None, calib_dir=int8_calib_dir)
    alone = stage_checkpoint_to_matmap(run_dir / "fcn8s.pt", run_dir / "fcn8s_alone.ckpt",
                                       training="FCN-8s stage alone (before CRF-RNN end-to-end training)")
    written += export_all(run_dir / "fcn8s_alone", checkpoint=alone, crf_iterations=5)
    return written
