"""`matmap bench model`: segmenter, CRF and paper-pipeline timings in ONE run, with ratios.

Rows per size (HxW): the default segmenter (EfficientNet-Lite0 FCN-8s + CRF-RNN) T=5 and T=10
in ORT fp32 and int8; VGG-16 FCN-8s + CRF T=5 in ORT fp32 and int8 (random weights: timing
only); the CRF alone (T=5, T=10) in ORT; torch eager on the same models; pydensecrf2 (5 iter.)
on the same unaries and image; and the "paper pipeline on CPU" baseline = VGG-16 FCN-8s in
ORT fp32 followed by pydensecrf2 with 5 iterations. Also: CRF agreement with pydensecrf2 on
real SMDRA photos (mIoU of both), and int8-vs-fp32 label agreement on real photos.

Timings are wall-clock medians and p90 of `repeats` runs after one warm-up; ORT and torch use
as many threads as this process may use (sched_getaffinity); pydensecrf2 is single-threaded by
design. The machine is shared: compare ratios within one run, not across runs.
All progress goes to stderr; with --json stdout carries only the JSON report.
"""
from __future__ import annotations

import itertools
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DEFAULT_SIZES = ((224, 224), (500, 500), (540, 960))
_FAST_REPEATS = {224: 10, 500: 5, 540: 3}  # by height; default rows
_SLOW_REPEATS = {224: 3, 500: 2, 540: 1}   # VGG, torch VGG, pydensecrf, paper pipeline
TARGETS_AT = (500, 500)


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """'224,500,540x960' -> [(224, 224), (500, 500), (540, 960)] (HxW)."""
    sizes = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        try:
            h, _, w = part.lower().partition("x")
            size = (int(h), int(w or h))
        except ValueError:
            raise ValueError(f"--sizes: {part!r} is not N or HxW") from None
        if min(size) < 32 or max(size) > 4096:
            raise ValueError(f"--sizes: {part!r} must be within 32..4096 pixels")
        sizes.append(size)
    if not sizes:
        raise ValueError("--sizes is empty")
    return sizes


def _log(message: str) -> None:
    print(f"[bench model {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def _threads() -> int:
    return len(os.sched_getaffinity(0))


def _time(fn, repeats: int) -> dict:
    fn()  # warm-up
    times = []
    for _ in range(max(1, repeats)):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1000.0)
    return {"median_ms": round(float(np.median(times)), 2), "p90_ms": round(float(np.percentile(times, 90)), 2),
            "repeats": len(times)}


def _shared_data() -> Path | None:
    here = Path(__file__).resolve().parents[2] / "shared" / "data"
    return here if here.is_dir() else None


def _bench_image(data: Path | None) -> tuple[np.ndarray, str]:
    """A real RGB photo (TUM frame if ../shared/data exists, else scikit-image's astronaut)."""
    import cv2

    if data is not None and (data / "rgbd/single_frames/TUM_color.png").is_file():
        bgr = cv2.imread(str(data / "rgbd/single_frames/TUM_color.png"), cv2.IMREAD_COLOR)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), "rgbd/single_frames/TUM_color.png"
    import skimage.data

    return skimage.data.astronaut(), "skimage.data.astronaut"


def _machine() -> dict:
    import onnxruntime
    import torch

    from matmap.export.quantize import cpu_has_vnni

    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), platform.processor())
    return {"cpus_usable": _threads(), "cpu": model, "vnni": cpu_has_vnni(), "onnxruntime": onnxruntime.__version__,
            "torch": torch.__version__, "python": platform.python_version(),
            "load_average_at_start": [round(x, 2) for x in os.getloadavg()]}


# ----------------------------------------------------------------------------- model preparation
def _prepare(workdir: Path, *, checkpoint: Path | None, calib_images: list[np.ndarray], data: Path | None,
             quick: bool) -> dict:
    import torch

    from matmap.export.models import build_segmenter, load_checkpoint
    from matmap.export.onnx_export import contract_metadata, export_crf, export_segmenter
    from matmap.export.quantize import quantize_model

    torch.manual_seed(0)
    notes = {}
    if checkpoint is not None:
        default = load_checkpoint(checkpoint).segmenter
        notes["default_weights"] = f"checkpoint {checkpoint}"
    else:
        default = build_segmenter(crf_iterations=5)
        notes["default_weights"] = "ImageNet backbone, untrained heads"
        if data is not None and not quick:
            notes["default_weights"] = _fit_probe(default, data)
    default.eval()
    vgg = build_segmenter("vgg16_fcn8s", crf_iterations=5, backbone_weights=None).eval()
    files = {}
    for name, model, t in [("default_t5", default, 5), ("default_t10", default, 10), ("vgg_t5", vgg, 5),
                           ("vgg_fcn", vgg, 0)]:
        model.set_crf_iterations(t)
        _log(f"export {name}")
        files[name] = export_segmenter(model, workdir / f"{name}.onnx", metadata=contract_metadata(
            arch=model.arch, crf_iterations=t, training="benchmark"))
    default.set_crf_iterations(5)
    vgg.set_crf_iterations(5)
    for name in ("default_t5", "default_t10", "vgg_t5"):
        _log(f"quantize {name} (int8 QDQ, {len(calib_images)} calibration images)")
        files[f"{name}_int8"] = quantize_model(files[name], workdir / f"{name}.int8.onnx", calib_images)
    for t in (5, 10):
        files[f"crf_t{t}"] = export_crf(_crf_copy(default, t), workdir / f"crf_t{t}.onnx")
    return {"files": files, "default": default, "vgg": vgg, "notes": notes, "shipped": _shipped_model()}


def _shipped_model() -> dict | None:
    """deploy/models/default/segmenter.onnx and its CRF iterations, when the checkout has it."""
    from matmap.export.onnx_export import read_metadata

    path = Path(__file__).resolve().parents[1] / "deploy" / "models" / "default" / "segmenter.onnx"
    if not path.is_file():
        return None
    return {"path": path, "crf_iterations": int(read_metadata(path).get("crf_iterations", "0") or 0)}


def _crf_copy(segmenter, iterations: int):
    import copy

    crf = copy.deepcopy(segmenter.crf)
    crf.set_iterations(iterations)
    return crf.eval()


def _fit_probe(model, data: Path) -> str:
    import cv2

    from matmap.export.crf_reference import smdra_samples
    from matmap.export.models.probe import fit_score_layers

    _log("fit a linear probe (score layers only) on 8 SMDRA photos for realistic predictions")
    train = list(itertools.islice(smdra_samples(data / "smdra"), 0, 40, 5))
    acc = fit_score_layers(model, [cv2.resize(i, (192, 192), interpolation=cv2.INTER_AREA) for i, _, _ in train],
                           [cv2.resize(l, (192, 192), interpolation=cv2.INTER_NEAREST) for _, l, _ in train],
                           steps=100)
    return f"ImageNet backbone + linear-probe score layers on 8 SMDRA photos (train pixel acc {acc:.3f})"


# ----------------------------------------------------------------------------- timing
def _rows_for_size(size, prepared, image_rgb, *, repeats, quick) -> list[dict]:
    import cv2
    import torch

    from matmap.export.crf_reference import dense_crf, params_from_crf_rnn
    from matmap.export.onnx_export import CrfContract
    from matmap.export.quantize import ort_session

    h, w = size
    label = f"{h}x{w}"
    fast = repeats or _FAST_REPEATS.get(h, 3)
    slow = repeats or _SLOW_REPEATS.get(h, 1)
    if quick:
        fast, slow = min(fast, 3), 1
    image = cv2.resize(image_rgb, (w, h), interpolation=cv2.INTER_AREA)
    feed = {"image": image[None]}
    rows = []

    def add(name, fn, n, **extra):
        _log(f"{label} {name} x{n}")
        rows.append({"name": name, "size": label, **_time(fn, n), **extra})

    sessions = {k: ort_session(v) for k, v in prepared["files"].items()}
    # unaries for the CRF-alone rows and pydensecrf: the default FCN's own output on this image
    fcn_probs = sessions["default_t5"].run(None, feed)[1]  # any realistic probability map works
    logits = np.log(np.clip(fcn_probs, 1e-6, 1.0)).astype(np.float32)
    for key in ("default_t5", "default_t10", "default_t5_int8", "default_t10_int8"):
        add(f"ort_{key}", lambda s=sessions[key]: s.run(None, feed), fast)
    shipped = prepared.get("shipped")
    if shipped is not None:  # the trained default model as shipped (its own CRF shape and T)
        add("ort_shipped_default", lambda s=ort_session(shipped["path"]): s.run(None, feed), fast,
            crf_iterations=shipped["crf_iterations"], model=str(shipped["path"]))
    for t in (5, 10):
        add(f"ort_crf_t{t}", lambda s=sessions[f"crf_t{t}"]: s.run(None, {"logits": logits, "image": image[None]}), fast)
    for key in ("vgg_t5", "vgg_t5_int8", "vgg_fcn"):
        add(f"ort_{key}", lambda s=sessions[key]: s.run(None, feed), slow)
    params = params_from_crf_rnn(prepared["default"].crf)
    add("pydensecrf_5", lambda: dense_crf(logits[0], image, params, 5), slow, threads=1)

    vgg_fcn = sessions["vgg_fcn"]

    def paper_pipeline():
        probs = vgg_fcn.run(None, feed)[1][0]
        return dense_crf(np.log(np.clip(probs, 1e-6, 1.0)), image, params, 5)

    add("paper_pipeline_vgg_ort_fp32_plus_pydensecrf_5", paper_pipeline, slow)

    torch.set_num_threads(_threads())
    x = torch.from_numpy(image).permute(2, 0, 1)[None].float()
    crf5 = CrfContract(_crf_copy(prepared["default"], 5)).eval()
    lt, it = torch.from_numpy(logits), torch.from_numpy(image[None])
    with torch.inference_mode():
        default, vgg = prepared["default"], prepared["vgg"]
        default.set_crf_iterations(5)
        add("torch_default_t5", lambda: default.forward_probs(x), fast)
        default.set_crf_iterations(10)
        add("torch_default_t10", lambda: default.forward_probs(x), fast)
        default.set_crf_iterations(5)
        add("torch_crf_t5", lambda: crf5(lt, it), fast)
        add("torch_vgg_t5", lambda: vgg.forward_probs(x), slow)
    return rows


def _ratios(rows: list[dict]) -> dict:
    by = {}
    for r in rows:
        by.setdefault(r["size"], {})[r["name"]] = r["median_ms"]
    out = {}
    pairs = {
        "default_t5_fp32_speedup_vs_paper_pipeline": ("paper_pipeline_vgg_ort_fp32_plus_pydensecrf_5", "ort_default_t5"),
        "shipped_default_speedup_vs_paper_pipeline": ("paper_pipeline_vgg_ort_fp32_plus_pydensecrf_5", "ort_shipped_default"),
        "default_t10_fp32_speedup_vs_paper_pipeline": ("paper_pipeline_vgg_ort_fp32_plus_pydensecrf_5", "ort_default_t10"),
        "default_t5_int8_speedup_vs_paper_pipeline": ("paper_pipeline_vgg_ort_fp32_plus_pydensecrf_5", "ort_default_t5_int8"),
        "crf_t5_speedup_vs_pydensecrf_5": ("pydensecrf_5", "ort_crf_t5"),
        "crf_t10_speedup_vs_pydensecrf_5": ("pydensecrf_5", "ort_crf_t10"),
        "vgg_crf_int8_speedup_vs_fp32": ("ort_vgg_t5", "ort_vgg_t5_int8"),
        "default_t5_int8_speedup_vs_fp32": ("ort_default_t5", "ort_default_t5_int8"),
        "default_t10_int8_speedup_vs_fp32": ("ort_default_t10", "ort_default_t10_int8"),
        "ort_speedup_vs_torch_default_t5": ("torch_default_t5", "ort_default_t5"),
        "ort_speedup_vs_torch_default_t10": ("torch_default_t10", "ort_default_t10"),
        "ort_speedup_vs_torch_crf_t5": ("torch_crf_t5", "ort_crf_t5"),
        "ort_speedup_vs_torch_vgg_t5": ("torch_vgg_t5", "ort_vgg_t5"),
    }
    for size, med in by.items():
        out[size] = {k: round(med[a] / med[b], 2) for k, (a, b) in pairs.items() if a in med and b in med and med[b] > 0}
    return out


# ----------------------------------------------------------------------------- accuracy side rows
def _crf_agreement(prepared, data: Path | None, count: int) -> dict:
    """Ours vs pydensecrf2 (same parameters, T=5) on real SMDRA photos at their native 557x557."""
    import torch

    from matmap.export.crf_reference import (dense_crf, fcn_like_logits, mean_iou, params_from_crf_rnn, pixel_agreement,
                                      smdra_samples)
    from matmap.export.models.crf_rnn import upsample_probs

    if data is None:
        return {"skipped": "../shared/data is absent"}
    crf = _crf_copy(prepared["default"], 5)
    params = params_from_crf_rnn(crf)
    rows = []
    step = max(1, 155 // max(count, 1))
    for image, truth, name in itertools.islice(smdra_samples(data / "smdra"), 3, 155, step):
        if len(rows) >= count:
            break
        coarse, full = fcn_like_logits(truth, crf.num_classes, noise=2.0, seed=int(name))
        with torch.no_grad():
            ours = upsample_probs(crf(torch.from_numpy(image).permute(2, 0, 1)[None].float(),
                                      coarse_logits=torch.from_numpy(coarse)[None]), truth.shape)[0].argmax(0).numpy()
        dense = dense_crf(full, image, params, 5).argmax(0)
        unary = full.argmax(0)
        rows.append({"image": name, "agreement": pixel_agreement(ours, dense), "unary_vs_dense": pixel_agreement(unary, dense),
                     "miou_unary": mean_iou(unary, truth, 23), "miou_ours": mean_iou(ours, truth, 23),
                     "miou_dense": mean_iou(dense, truth, 23)})
    keys = ("agreement", "unary_vs_dense", "miou_unary", "miou_ours", "miou_dense")
    return {"images": len(rows), "unaries": "FCN-like (one-hot averaged to stride 8, log, smooth noise 2.0)",
            "mean": {k: round(float(np.mean([r[k] for r in rows])), 4) for k in keys},
            "min_agreement": round(float(min(r["agreement"] for r in rows)), 4), "per_image": rows}


def _int8_agreement(prepared, data: Path | None, count: int) -> dict:
    from matmap.export.crf_reference import smdra_samples
    from matmap.export.quantize import ort_session

    if data is None:
        return {"skipped": "../shared/data is absent"}
    a, b = ort_session(prepared["files"]["default_t5"]), ort_session(prepared["files"]["default_t5_int8"])
    rows = []
    for image, truth, name in itertools.islice(smdra_samples(data / "smdra"), 2, 155, max(1, 150 // max(count, 1))):
        if len(rows) >= count:
            break
        la, lb = a.run(None, {"image": image[None]})[0][0], b.run(None, {"image": image[None]})[0][0]
        rows.append({"image": name, "agreement": float((la == lb).mean()), "acc_fp32": float((la == truth).mean()),
                     "acc_int8": float((lb == truth).mean())})
    return {"images": len(rows), "weights": prepared["notes"]["default_weights"],
            "mean_agreement": round(float(np.mean([r["agreement"] for r in rows])), 4),
            "min_agreement": round(float(min(r["agreement"] for r in rows)), 4),
            "mean_pixel_acc_fp32": round(float(np.mean([r["acc_fp32"] for r in rows])), 4),
            "mean_pixel_acc_int8": round(float(np.mean([r["acc_int8"] for r in rows])), 4), "per_image": rows}


def _targets(ratios: dict, rows: list[dict], agreement: dict) -> list[dict]:
    label = f"{TARGETS_AT[0]}x{TARGETS_AT[1]}"
    r = ratios.get(label, {})
    med = {x["name"]: x["median_ms"] for x in rows if x["size"] == label}
    checks = [
        ("default T=5 fp32 >= 15x faster than paper pipeline at 500x500", r.get("default_t5_fp32_speedup_vs_paper_pipeline"), 15.0, ">="),
        ("default T=5 fp32 median <= 100 ms at 500x500", med.get("ort_default_t5"), 100.0, "<="),
        ("shipped default model (deploy/models/default, its own T) median <= 100 ms at 500x500 (reported)",
         med.get("ort_shipped_default"), 100.0, "<="),
        ("CRF T=5 alone >= 30x faster than pydensecrf2 5 iterations at 500x500", r.get("crf_t5_speedup_vs_pydensecrf_5"), 30.0, ">="),
        ("CRF pixel agreement with pydensecrf2 >= 95% on real images", agreement.get("mean", {}).get("agreement"), 0.95, ">="),
        ("VGG-16 FCN-8s + CRF int8 >= 2.5x faster than fp32 at 500x500", r.get("vgg_crf_int8_speedup_vs_fp32"), 2.5, ">="),
    ]
    out = []
    for name, value, threshold, op in checks:
        met = None if value is None else (value >= threshold if op == ">=" else value <= threshold)
        out.append({"target": name, "value": value, "threshold": threshold, "met": met})
    return out


def run_bench(sizes=DEFAULT_SIZES, *, repeats: int | None = None, quick: bool = False, checkpoint: Path | None = None,
              calib_dir: Path | None = None, out: Path | None = None, print_json: bool = False) -> dict:
    from matmap.export.quantize import calibration_images

    started = time.time()
    data = _shared_data()
    image_rgb, image_name = _bench_image(data)
    if calib_dir is None and data is not None:
        calib_dir = data / "smdra" / "rgb"
    if calib_dir is not None:
        calib = calibration_images(calib_dir, count=4 if quick else 8, size=(256, 256))
        calib_source = str(calib_dir)
    else:  # no real images anywhere: scikit-image's photos
        import cv2
        import skimage.data

        calib = [cv2.resize(getattr(skimage.data, n)(), (256, 256)) for n in ("astronaut", "chelsea", "coffee", "rocket")]
        calib_source = "skimage.data photos"
    report: dict = {"benchmark": "model", "machine": _machine(), "image": image_name,
                    "config": {"sizes": [f"{h}x{w}" for h, w in sizes], "repeats": repeats or "per-size default",
                               "quick": quick, "calibration": calib_source, "ort_threads": _threads(),
                               "torch_threads": _threads(), "pydensecrf_threads": 1}}
    with tempfile.TemporaryDirectory(prefix="matmap-bench-") as tmp:
        prepared = _prepare(Path(tmp), checkpoint=checkpoint, calib_images=calib, data=data, quick=quick)
        report["config"]["default_weights"] = prepared["notes"]["default_weights"]
        rows = []
        for size in sizes:
            rows += _rows_for_size(size, prepared, image_rgb, repeats=repeats, quick=quick)
        _log("CRF agreement with pydensecrf2 on SMDRA photos")
        report["crf_agreement"] = _crf_agreement(prepared, data, 3 if quick else 10)
        _log("int8 vs fp32 label agreement on SMDRA photos")
        report["int8_agreement"] = _int8_agreement(prepared, data, 2 if quick else 6)
    report["rows"] = rows
    report["ratios"] = _ratios(rows)
    report["targets"] = _targets(report["ratios"], rows, report["crf_agreement"])
    report["seconds"] = round(time.time() - started, 1)
    text = json.dumps(report, indent=2)
    if out is not None:
        out = Path(out)
        path = out / "bench_model.json" if out.is_dir() or not out.suffix else out
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
        _log(f"wrote {path}")
    if print_json:
        print(text)
    return report


def print_table(report: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    table = Table(title=f"matmap bench model ({report['machine']['cpus_usable']} CPUs, {report['machine']['cpu']})")
    for col in ("size", "row", "median ms", "p90 ms", "n"):
        table.add_column(col)
    for r in report["rows"]:
        table.add_row(r["size"], r["name"], f"{r['median_ms']:.1f}", f"{r['p90_ms']:.1f}", str(r["repeats"]))
    console.print(table)
    for size, ratios in report["ratios"].items():
        console.print(f"[bold]{size}[/bold] " + ", ".join(f"{k}={v}" for k, v in ratios.items()))
    for t in report["targets"]:
        console.print(f"{'MET ' if t['met'] else 'SHORT' if t['met'] is False else 'n/a '} {t['target']}: {t['value']}")


# ----------------------------------------------------------------------------- A/B of two exports
def compare_models(paths: list[Path], *, size: tuple[int, int] = TARGETS_AT, repeats: int = 30,
                   threads: int | None = None) -> dict:
    """Median wall/CPU ms of segmenter files run *alternately* on the bench image (one warm-up
    each), so a before/after pair sees the same machine load; also their output differences.

    `python -m export.bench_model OLD.onnx NEW.onnx [--size 500] [--repeats 30] [--threads 2]`."""
    import cv2

    from matmap.export.quantize import ort_session

    h, w = size
    image_rgb, image_name = _bench_image(_shared_data())
    feed = {"image": cv2.resize(image_rgb, (w, h), interpolation=cv2.INTER_AREA)[None]}
    sessions = [ort_session(p, threads=threads or _threads()) for p in paths]
    outputs = [s.run(None, feed) for s in sessions]
    wall: list[list[float]] = [[] for _ in paths]
    cpu: list[list[float]] = [[] for _ in paths]
    load_before = [round(x, 2) for x in os.getloadavg()]
    for _ in range(max(1, repeats)):
        for i, session in enumerate(sessions):
            start, start_cpu = time.perf_counter(), time.process_time()
            session.run(None, feed)
            wall[i].append((time.perf_counter() - start) * 1000.0)
            cpu[i].append((time.process_time() - start_cpu) * 1000.0)
    rows = []
    for path, t, c, out in zip(paths, wall, cpu, outputs):
        rows.append({"model": str(path), "median_ms": round(float(np.median(t)), 2),
                     "p90_ms": round(float(np.percentile(t, 90)), 2), "cpu_median_ms": round(float(np.median(c)), 2),
                     "repeats": len(t), "max_abs_probs_diff_vs_first": float(np.abs(out[1] - outputs[0][1]).max()),
                     "label_diff_fraction_vs_first": float((out[0] != outputs[0][0]).mean())})
    first = np.array(wall[0])
    return {"size": f"{h}x{w}", "image": image_name, "threads": threads or _threads(),
            "load_average_before": load_before, "load_average_after": [round(x, 2) for x in os.getloadavg()],
            "rows": rows, "median_of_paired_ratios_vs_first": [
                round(float(np.median(np.array(t) / first)), 3) for t in wall[1:]]}


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=compare_models.__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+", type=Path)
    parser.add_argument("--size", default="500", help="N or HxW")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    print(json.dumps(compare_models(args.models, size=parse_sizes(args.size)[0], repeats=args.repeats,
                                    threads=args.threads), indent=2))
