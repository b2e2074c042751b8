"""`matmap train classify|fcn|crf|all` and `matmap eval`. torch is imported inside command
bodies only (`matmap eval` needs no torch at all: it runs the ONNX file with onnxruntime)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

train_app = typer.Typer(help="Staged training on real data (ImageNet -> patches -> FCN -> FCN + CRF-RNN).",
                        no_args_is_help=True)

DATA_HELP = "Data folder with smdra/ and trashnet/ (e.g. ../shared/data)."
OUT_HELP = "Run folder: stage checkpoints, train_log.txt, loss_curves.png (resumes if present)."


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    from matmap.export.eval_cli import eval_app

    app.add_typer(train_app, name="train")
    app.add_typer(eval_app, name="eval")


def _check_data(data: Path) -> None:
    for sub in ("smdra", "trashnet"):
        if not (data / sub).is_dir():
            raise typer.BadParameter(f"{data} has no {sub}/ folder", param_hint="--data")


def _quick_real(quick: bool) -> dict:
    """RealContextConfig overrides of --quick: every phase 1 epoch of 2 iterations, tiny crops."""
    if not quick:
        return {}
    from dataclasses import replace

    from matmap.export.train.real import default_cls_phases, default_fcn_phases

    return {"cls_size": 64, "cls_batch": 4, "fcn_crop": 64, "fcn_batch": 2, "max_trashnet": 24, "max_smdra": 6,
            "max_real": 12, "trashnet_per_class": 3, "real_backgrounds": 4,
            "cls_phases": tuple(replace(p, epochs=1, iters=2) for p in default_cls_phases()),
            "fcn_phases": tuple(replace(p, epochs=1, iters=2) for p in default_fcn_phases())}


def _quick_expert(quick: bool) -> dict:
    """ExpertConfig overrides of --quick: three steps of 1 epoch of 2 iterations, tiny images."""
    if not quick:
        return {}
    from matmap.export.train.expert import EXPERT_STEPS

    return {"size": 64, "batch_size": 4, "iters_per_epoch": 2, "max_trashnet": 24, "texture_entries": 6,
            "smdra_points_per_class": 1,
            "steps": tuple((name, k + 1, lr, shares) for k, (name, _, lr, shares) in enumerate(EXPERT_STEPS))}


def _quick_overrides(quick: bool):
    """Tiny settings for smoke runs and tests (seconds, not minutes)."""
    if not quick:
        return {}, {}, None
    from matmap.export.train.segment import StageSchedule

    sched = {s: StageSchedule(1, 2, 1e-3) for s in ("fcn32s", "fcn16s", "fcn8s", "crf")}
    return ({"size": 64, "batch_size": 4, "epochs": 1, "iters_per_epoch": 2, "max_trashnet": 24,
             "smdra_points_per_class": 1, "texture_entries": 6},
            {"crop": 64, "batch_size": 2, "trashnet_per_class": 3, "max_smdra": 6, "crf_working_size": 96,
             "crf_crop": 64, "crf_heaps": 2, "crf_heap_size": 64}, sched)


@train_app.command("classify")
def classify_command(data: Path = typer.Option(..., help=DATA_HELP), out: Path = typer.Option(..., help=OUT_HELP),
                     epochs: int = typer.Option(4, min=1), iters_per_epoch: int = typer.Option(80, min=1),
                     size: int = typer.Option(192, min=32, help="Input side in px."),
                     batch_size: int = typer.Option(16, min=1), seed: int = typer.Option(0),
                     threads: int = typer.Option(2, min=1), quick: bool = typer.Option(False, "--quick"),
                     init_from: Optional[Path] = typer.Option(None, help="Continue from this classifier.pt "
                                                              "(its epochs count; the LR schedule restarts)."),
                     trashnet_share: Optional[float] = typer.Option(None, min=0.0, max=1.0,
                                                                    help="Share of each batch from TrashNet; the "
                                                                    "rest SMDRA:texture 3:1.")):
    """Stage 1: ImageNet EfficientNet-Lite0 -> 23-class material patch classifier (classifier.pt)."""
    _check_data(data)
    from matmap.export.train.classify import ClassifierConfig, train_classifier

    over = _quick_overrides(quick)[0] or {"epochs": epochs, "iters_per_epoch": iters_per_epoch, "size": size,
                                          "batch_size": batch_size}
    if trashnet_share is not None:
        rest = 1.0 - trashnet_share
        over["source_shares"] = {"trashnet": trashnet_share, "smdra": round(0.75 * rest, 6),
                                "texture": round(0.25 * rest, 6)}
    train_classifier(ClassifierConfig(data_root=data, out_dir=out, seed=seed, threads=threads, init_from=init_from,
                                      **over))


@train_app.command("fcn")
def fcn_command(data: Path = typer.Option(..., help=DATA_HELP), out: Path = typer.Option(..., help=OUT_HELP),
                seed: int = typer.Option(0), threads: int = typer.Option(2, min=1),
                quick: bool = typer.Option(False, "--quick")):
    """Stage 2: FCN-32s -> 16s -> 8s from the classifier's convolution stack (needs classifier.pt in --out)."""
    _check_data(data)
    from matmap.export.train.classify import load_classifier
    from matmap.export.train.segment import FCN_STAGES, SegmenterConfig, default_schedules, train_stage

    _, seg_over, sched = _quick_overrides(quick)
    cfg = SegmenterConfig(data_root=data, out_dir=out, seed=seed, threads=threads,
                          schedules=sched or default_schedules(), **seg_over)
    prev, d = load_classifier(out / "classifier.pt"), None
    for stage in FCN_STAGES:
        prev, _, d = train_stage(stage, cfg, prev, d)


@train_app.command("crf")
def crf_command(data: Path = typer.Option(..., help=DATA_HELP), out: Path = typer.Option(..., help=OUT_HELP),
                crf_iterations: Optional[int] = typer.Option(None, min=1, help="Mean-field steps T (default 3; "
                                                             "joint mode 5)."),
                seed: int = typer.Option(0),
                threads: int = typer.Option(2, min=1), quick: bool = typer.Option(False, "--quick"),
                mode: str = typer.Option("frozen", help="frozen: fit the CRF on the fixed FCN-8s (the recipe); "
                                         "joint: the v2 end-to-end stage."),
                grid_stride: Optional[int] = typer.Option(None, min=1, help="Frozen mode: CRF grid in px (default 4)."),
                window: Optional[int] = typer.Option(None, min=1, help="Frozen mode: bilateral window in grid "
                                                     "cells, odd (default 3)."),
                validation_every: int = typer.Option(0, min=0, help="Frozen mode: keep every k-th training photo "
                                                     "out of the fit and log its mIoU with/without the CRF."),
                validation_offset: int = typer.Option(-1, min=-1, help="Frozen mode: position of the first kept-out "
                                                      "photo (-1: k//2, the recipe's fold; e.g. 4 for a second fold).")):
    """Stage 3: CRF-RNN on the FCN-8s (needs fcn8s.pt and classifier.pt in --out); writes final.ckpt."""
    _check_data(data)
    from matmap.export.models.checkpoint import save_checkpoint
    from matmap.export.train.classify import load_classifier
    from matmap.export.train.pipeline import TRAINING_LINE
    from matmap.export.train.segment import (SegmenterConfig, default_schedules, joint_crf_schedule, load_segmenter,
                                      train_stage)

    if mode not in ("frozen", "joint"):
        raise typer.BadParameter("must be frozen or joint", param_hint="--mode")
    _, seg_over, sched = _quick_overrides(quick)
    sched = sched or default_schedules()
    if mode == "joint" and not quick:
        sched["crf"] = joint_crf_schedule()
    shape = {k: v for k, v in (("crf_grid_stride", grid_stride), ("crf_window", window)) if v is not None}
    if crf_iterations is not None or mode == "joint":
        shape["crf_iterations"] = crf_iterations or 5
    cfg = SegmenterConfig(data_root=data, out_dir=out, seed=seed, threads=threads, schedules=sched, crf_mode=mode,
                          crf_validation_every=validation_every, crf_validation_offset=validation_offset,
                          **(seg_over | shape))
    model, _, _ = train_stage("crf", cfg, load_segmenter(out / "fcn8s.pt"))
    save_checkpoint(out / "final.ckpt", segmenter=model, classifier=load_classifier(out / "classifier.pt"),
                    training=TRAINING_LINE.format(t=model.crf_iterations))


@train_app.command("all")
def all_command(data: Path = typer.Option(..., help=DATA_HELP), out: Path = typer.Option(..., help=OUT_HELP),
                export_dir: Optional[Path] = typer.Option(None, "--export",
                                                          help="Also export the ONNX models into this folder."),
                int8: bool = typer.Option(False, "--int8", help="With --export: also *.int8.onnx, calibrated "
                                          "on training photos only."),
                final_classifier_epochs: Optional[int] = typer.Option(
                    None, min=0, help="Epochs of the shipped classifier (it continues after the FCN took its "
                    "backbone); default 10, --quick 2; <= the first stage's 4: no continuation."),
                polish_classifier_epochs: Optional[int] = typer.Option(
                    None, min=0, help="Then a second warm restart (lr 4e-4, 90% TrashNet) up to this epoch; "
                    "default 18, --quick 3; <= the continuation's epochs: no polish."),
                warm_start: Optional[Path] = typer.Option(
                    None, "--warm-start", help="A model folder (fcn.onnx, classifier.onnx; e.g. deploy/models/v3-lab): "
                    "start the real-context stage from it instead of running the lab stages."),
                real: bool = typer.Option(True, "--real/--lab-only", help="Run the real-context stage (MINC-2500, "
                                          "KTH-TIPS) and calibration after the lab stages."),
                mixture: bool = typer.Option(True, "--mixture/--no-mixture", help="Ship the classifier as a "
                                             "gated mixture with the lab expert (export/train/expert.py); "
                                             "--no-mixture: the real-context classifier alone (v5)."),
                seed: int = typer.Option(0), threads: int = typer.Option(2, min=1),
                quick: bool = typer.Option(False, "--quick", help="Tiny smoke run (seconds).")):
    """The whole recipe: classify -> fcn32s -> fcn16s -> fcn8s -> (crf) -> real context -> crf -> calibrate
    -> final.ckpt [-> ONNX]."""
    _check_data(data)
    from matmap.export.train.pipeline import RecipeConfig, calibration_folder, export_recipe, run_all
    from matmap.export.train.segment import default_schedules

    from matmap.export.train.pipeline import FINAL_CLASSIFIER_EPOCHS, POLISH_CLASSIFIER_EPOCHS

    clf_over, seg_over, sched = _quick_overrides(quick)
    if final_classifier_epochs is None:
        final_classifier_epochs = 2 if quick else FINAL_CLASSIFIER_EPOCHS
    if polish_classifier_epochs is None:
        polish_classifier_epochs = 3 if quick else POLISH_CLASSIFIER_EPOCHS
    final = run_all(RecipeConfig(data_root=data, out_dir=out, seed=seed, threads=threads, classifier=clf_over,
                                 segmenter=seg_over, schedules=sched or default_schedules(),
                                 final_classifier_epochs=final_classifier_epochs,
                                 polish_classifier_epochs=polish_classifier_epochs, real=real,
                                 warm_start=warm_start, real_overrides=_quick_real(quick),
                                 lab_expert=mixture, expert_overrides=_quick_expert(quick),
                                 calibration_limit=6 if quick else None))
    typer.echo(str(final))
    if export_dir is not None:
        calib = calibration_folder(data, out) if int8 else None
        for path in export_recipe(out, export_dir, int8_calib_dir=calib):
            typer.echo(str(path))
