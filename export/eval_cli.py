"""`matmap eval ...`: the lab datasets (`matmap eval --model M --dataset smdra|trashnet|minc`),
the real photos (`matmap eval minc2500|kth-tips`), calibration (`matmap eval calibration`) and
a panel of overlays of the real RGB-D frames (`matmap eval frames`). onnxruntime only, no torch."""
from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

eval_app = typer.Typer(help="Evaluate exported ONNX models with onnxruntime on real data.",
                       invoke_without_command=True)

MODEL_HELP = "ONNX file (segmenter.onnx, fcn.onnx or classifier.onnx)."


def _fail(exc: Exception) -> None:
    typer.echo(f"error: {exc}", err=True)
    raise typer.Exit(2)


def _print_result(result: dict, json_output: bool) -> None:
    if json_output:
        typer.echo(json.dumps({k: v for k, v in result.items() if k not in ("confusion", "image_ids", "reliability")},
                              indent=1))
        return
    from rich.console import Console

    from matmap.export.evaluate import per_class_table

    Console(width=120).print(per_class_table(result))
    if "ece" in result:
        typer.echo(f"ECE (10 bins) {result['ece']:.4f}, mean confidence {result['mean_confidence']:.4f}, "
                   f"NLL {result['nll']:.4f}")


@eval_app.callback()
def eval_lab(ctx: typer.Context,
             model: Optional[Path] = typer.Option(None, help=MODEL_HELP),
             dataset: Optional[str] = typer.Option(None, help="smdra | trashnet | minc (lab data sets)"),
             root: Optional[Path] = typer.Option(None, help="Dataset folder (e.g. ../shared/data/smdra)."),
             split: Optional[str] = typer.Option(None, help="smdra: holdout (default) | train | all; trashnet: val "
                                                 "(default) | train; minc: list file name."),
             size: Optional[int] = typer.Option(None, min=16, help="Input side in px (default 500 segmenter, "
                                                "192 classifier)."),
             json_output: bool = typer.Option(False, "--json", help="Print the JSON result."),
             out: Optional[Path] = typer.Option(None, help="Write metrics.json and confusion.png here.")):
    """Lab data sets (with --model/--dataset/--root), or one of the commands below."""
    if ctx.invoked_subcommand is not None:
        return
    from matmap.export.evaluate import DATASETS, evaluate

    if model is None or dataset is None or root is None:
        typer.echo(ctx.get_help())
        raise typer.Exit(0 if model is dataset is root is None else 2)
    if dataset not in DATASETS:
        raise typer.BadParameter(f"must be one of {', '.join(DATASETS)} (real photos: matmap eval minc2500 | "
                                 "kth-tips)", param_hint="--dataset")
    try:
        result = evaluate(model, dataset, root, split=split, size=size, out_dir=out)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        _fail(exc)
    _print_result(result, json_output)


def _real(dataset: str, model: Path, root: Path, split: str, size: Optional[int], json_output: bool,
          out: Optional[Path]) -> None:
    from matmap.export.evaluate_real import evaluate_real_file

    try:
        result = evaluate_real_file(model, dataset, root, split=split, size=size, out_dir=out)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        _fail(exc)
    _print_result(result, json_output)


SPLIT_HELP = "val (default, reported) | calib (the temperature was fitted on it) | train | all"


@eval_app.command("minc2500")
def eval_minc2500(model: Path = typer.Option(..., help=MODEL_HELP),
                  root: Path = typer.Option(Path("../shared/data/minc2500"), help="MINC-2500 folder (images/<class>/)."),
                  split: str = typer.Option("val", help=SPLIT_HELP),
                  size: Optional[int] = typer.Option(None, min=16, help="Resize patches to this side (segmenter "
                                                     "default: native 224; classifier 192)."),
                  json_output: bool = typer.Option(False, "--json"),
                  out: Optional[Path] = typer.Option(None, help="metrics.json, confusion.png, reliability.png")):
    """Patch-centre accuracy (segmenter: majority of the central third), per class, ECE, on MINC-2500."""
    _real("minc2500", model, root, split, size, json_output, out)


@eval_app.command("kth-tips")
def eval_kth(model: Path = typer.Option(..., help=MODEL_HELP),
             root: Path = typer.Option(Path("../shared/data/kth_tips"), help="KTH-TIPS folder (<class>/)."),
             split: str = typer.Option("val", help=SPLIT_HELP),
             size: Optional[int] = typer.Option(None, min=16),
             json_output: bool = typer.Option(False, "--json"),
             out: Optional[Path] = typer.Option(None, help="metrics.json, confusion.png, reliability.png")):
    """Accuracy (segmenter: majority of the central third), per class and ECE on KTH-TIPS (MINC names)."""
    _real("kth-tips", model, root, split, size, json_output, out)


@eval_app.command("calibration")
def eval_calibration(models: List[Path] = typer.Argument(..., help="ONNX files to compare (e.g. the shipped "
                                                         "segmenter and runs/v4/uncalibrated/segmenter.onnx)."),
                     data: Path = typer.Option(Path("../shared/data"), help="Folder with minc2500/ and kth_tips/."),
                     split: str = typer.Option("val", help=SPLIT_HELP),
                     out: Optional[Path] = typer.Option(None, help="calibration.json + reliability_<dataset>.png"),
                     json_output: bool = typer.Option(False, "--json")):
    """Expected calibration error (10 bins), NLL and accuracy of each model on MINC-2500 and KTH-TIPS."""
    from matmap.export.evaluate_real import evaluate_calibration

    try:
        report = evaluate_calibration(models, data, split=split, out_dir=out)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        _fail(exc)
    if json_output:
        typer.echo(json.dumps(report, indent=1))
        return
    for path, row in report["models"].items():
        for dataset in ("minc2500", "kth-tips"):
            r = row[dataset]
            typer.echo(f"{path}  {dataset:9s} accuracy {100 * r['accuracy']:5.1f}%  ECE {r['ece']:.4f}  "
                       f"mean confidence {r['mean_confidence']:.3f}  NLL {r['nll']:.3f}  (T={row['temperature']})")


@eval_app.command("frames")
def eval_frames(model: Path = typer.Option(Path("deploy/models/default/segmenter.onnx"), help=MODEL_HELP),
                rgbd: Path = typer.Option(Path("../shared/data/rgbd"), help="Folder with single_frames/ and "
                                          "redwood_livingroom/."),
                out: Path = typer.Option(Path("docs/images/real_frames.png"), help="PNG panel to write."),
                size: int = typer.Option(500, min=16, help="Working size (the service's default 500)."),
                uncertain_below: float = typer.Option(0.5, min=0.0, max=1.0, help="Grey out pixels whose "
                                                      "confidence is below this (the third column).")):
    """A panel of the real RGB-D frames (TUM, NYU, SUN, Redwood): photo, labels, labels where sure."""
    from matmap.export.frame_panel import write_frame_panel

    try:
        summary = write_frame_panel(model, rgbd, out, size=size, uncertain_below=uncertain_below)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        _fail(exc)
    typer.echo(json.dumps(summary, indent=1))


@eval_app.command("report")
def eval_report(model_dir: Path = typer.Option(Path("deploy/models/default"), help="Model folder to measure."),
                data: Path = typer.Option(Path("../shared/data"), help="Folder with minc2500/, kth_tips/, smdra/, "
                                          "trashnet/."),
                calibration: Optional[Path] = typer.Option(None, help="The run's calibration.json (its "
                                                           "measurement_confidence becomes the sessions' default).")):
    """Measure every model file on the validation splits and write class_validation / validation
    (and measurement_confidence) into its ONNX metadata."""
    from matmap.export.model_report import write_report

    try:
        report = write_report(model_dir, data, calibration_json=calibration)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        _fail(exc)
    typer.echo(json.dumps(report, indent=1))
