"""`matmap demo`: the whole path end to end, on the embedded default model and generated data.

1. starts `matmap serve` (a real server process on a loopback port) with the default model,
2. renders a synthetic RGB-D sequence with known per-pixel materials and camera poses
   (devkit/synthetic.py: an Open3D ray-cast scene textured with real photos),
3. streams every frame into a mapping session (IntegrateFrame with the client's pose),
4. asks region questions about each object of the scene (QueryRegion with a box),
5. prints a table with the honest accuracy against the scene's ground truth, and
6. writes out/demo/overlay.png (labels over the photo, with a legend), out/demo/map.ply
   (the semantic map), out/demo/map_view.png and out/demo/summary.json.
Exits 0 only if every step worked; accuracy is reported, not asserted (it is a demo).
"""
from __future__ import annotations

import contextlib
import io
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from matmap.devkit import render, synthetic
from matmap.mapper.classes import IGNORE_INDEX
from matmap.mapper.geometry import Intrinsics, metres_to_depth_units
from matmap.client import MatmapClient
from matmap.service.frames import decode_labels
from matmap.devkit.overlay import blend, colorize, save_panels
from matmap.service.launch import serve_subprocess

@dataclass
class DemoResult:
    """What the demo measured; written to summary.json."""
    frames: int = 0
    pixel_accuracy_per_frame: list[float] = field(default_factory=list)
    voxel_accuracy: float = float("nan")
    voxels_compared: int = 0
    regions: list[dict] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)
    model: dict = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def pixel_accuracy(self) -> float:
        return float(np.mean(self.pixel_accuracy_per_frame)) if self.pixel_accuracy_per_frame else float("nan")


def _depth_mm(depth_m: np.ndarray) -> np.ndarray:
    """Depth as 16UC1 millimetres (the ROS convention, depth_scale 1000), invalid -> 0."""
    return metres_to_depth_units(depth_m)


def _object_query_box(region, voxel_size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The box a robot would ask about for one object: its bounds grown by half a voxel (a
    surface voxel's centre lies up to that far outside the surface), with the bottom raised
    by one voxel so the floor it stands on is not counted."""
    half = voxel_size_m / 2
    lo = np.asarray(region.aabb_min, np.float64) - half
    hi = np.asarray(region.aabb_max, np.float64) + half
    lo[2] = region.aabb_min[2] + voxel_size_m
    return lo, hi


def _voxel_accuracy(voxels, scene) -> tuple[float, int]:
    """Fraction of mapped voxels whose argmax label equals the scene's true surface material."""
    truth = scene.surface_labels(voxels["centers"])
    known = truth != IGNORE_INDEX
    if not known.any():
        return float("nan"), 0
    return float(np.mean(voxels["labels"][known] == truth[known])), int(known.sum())


def run_demo(out_dir: Path, *, frames: int = 24, width: int = 640, height: int = 480,
             voxel_size_m: float = 0.02, seed: int = 0, server: str | None = None,
             model_dir: Path | None = None, console: Console | None = None, rerun: str | None = None,
             rerun_color: str = "material") -> DemoResult:
    """Run the demo; raises on any failure (the CLI turns that into a non-zero exit)."""
    console = console or Console(width=None if sys.stdout.isatty() else 110)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    result = DemoResult()
    with contextlib.ExitStack() as stack:
        if server is None:
            console.print("[bold]matmap demo[/]: starting the server with the embedded default model ...")
            server, _pid = stack.enter_context(serve_subprocess(
                model_dir, out_dir / "snapshots", keep_matmap_env=True, log_path=out_dir / "server.log"))
        with MatmapClient(server, timeout_s=120) as client:
            client.wait_ready(timeout_s=180)
            _map_scene(client, server, out_dir, result, console, frames=frames, width=width, height=height,
                       voxel_size_m=voxel_size_m, seed=seed, rerun=rerun, rerun_color=rerun_color)
    result.seconds = time.monotonic() - started
    _print_report(console, result)
    (out_dir / "summary.json").write_text(json.dumps(
        {**result.__dict__, "pixel_accuracy": result.pixel_accuracy}, indent=2, default=float) + "\n")
    return result


def _map_scene(client: MatmapClient, server: str, out_dir: Path, result: DemoResult, console: Console, *,
               frames: int, width: int, height: int, voxel_size_m: float, seed: int,
               rerun: str | None = None, rerun_color: str = "material") -> None:
    """Steps 2-6 of the module docstring, through the typed client; with `rerun` every frame
    (image, pose, labels), then the map and its region boxes go to a live view (devkit/live_view.py)."""
    info = client.model_info()
    classes = list(info.classes)
    palette = [(c.r, c.g, c.b) for c in info.palette]
    trained = {c.name for c in info.class_info if c.trained} or set(classes)
    result.model = {"arch": info.arch, "crf_iterations": info.crf_iterations, "training": info.training,
                    "working_size": [info.working_width, info.working_height],
                    "known_classes": sorted(trained, key=classes.index), "temperature": info.temperature,
                    "default_measurement_confidence": info.default_measurement_confidence}
    console.print(f"server {server} is SERVING: {info.arch}, CRF-RNN T={info.crf_iterations}, "
                  f"{len(classes)} classes, working size {info.working_width}x{info.working_height}")
    own = sorted(c.temperature for c in info.class_info if c.temperature > 0)
    temperature = f"per class {own[0]:g}-{own[-1]:g}" if own else f"{info.temperature:g}"
    console.print(f"the model was trained on {len(trained)} of {len(classes)} classes; never trained (probability 0): "
                  f"{', '.join(c for c in classes if c not in trained) or 'none'}; calibration temperature "
                  f"{temperature}, session measurement confidence {info.default_measurement_confidence:g}")

    scene = synthetic.make_scene(seed=seed)
    intrinsics = Intrinsics(width=width, height=height, fx=525.0 * width / 640, fy=525.0 * height / 480,
                            cx=(width - 1) / 2, cy=(height - 1) / 2)
    poses = synthetic.orbit_poses(frames, scene=scene)
    session_id = client.create_session(intrinsics, voxel_size_m=voxel_size_m, min_depth_m=0.1, max_depth_m=8.0,
                                       pose_source="client", name="matmap demo")
    view = None
    if rerun:
        from matmap.devkit.live_view import MapView
        view = MapView(rerun, classes=classes, palette=palette, recording_name="matmap demo")
        result.files["rerun"] = rerun
    shown = None
    with Progress(console=console, transient=False) as progress:
        task = progress.add_task("integrating frames", total=len(poses))
        for index, pose in enumerate(poses):
            frame = scene.render(pose, intrinsics)
            reply = client.integrate_frame(session_id, frame.rgb, _depth_mm(frame.depth_m), camera_to_world=pose,
                                           depth_scale=1000.0, return_labels=True, sequence=index,
                                           timestamp_ns=time.time_ns())
            predicted = decode_labels(reply.labels)
            if view is not None:
                view.frame(index, frame.rgb, pose, intrinsics, labels=predicted)
            known = frame.labels != IGNORE_INDEX
            result.pixel_accuracy_per_frame.append(float(np.mean(predicted[known] == frame.labels[known])))
            if index == len(poses) // 2:
                shown = (frame, predicted)
            progress.update(task, advance=1, description=f"frame {index + 1}/{len(poses)}: "
                            f"{reply.points_integrated} points, {reply.stats.voxels} voxels")
    result.frames = len(poses)

    for region in scene.objects:
        answer = client.query_box(session_id, *_object_query_box(region, voxel_size_m), min_observations=1)
        result.regions.append({
            "region": region.name, "truth": classes[region.label],
            "answer": answer.dominant_class_name or "(empty)",
            "confidence": round(answer.dominant_confidence, 3), "voxels": int(answer.voxel_count),
            "mean_entropy_nats": round(answer.mean_entropy, 3),
            "correct": answer.dominant_class_name == classes[region.label],
            "truth_known_to_model": classes[region.label] in trained,
        })

    voxels = np.load(io.BytesIO(client.export_map(session_id, "voxels_npz")))
    result.voxel_accuracy, result.voxels_compared = _voxel_accuracy(voxels, scene)
    if view is not None:
        view.semantic_map(voxels["centers"], voxels["labels"], voxels["confidence"], voxel_size_m,
                          color_by=rerun_color)
        view.close()
    client.export_map(session_id, "points_ply", path=out_dir / "map.ply")
    result.files["map_ply"] = str(out_dir / "map.ply")

    frame, predicted = shown
    middle = len(poses) // 2
    save_panels(out_dir / "overlay.png",
                [("camera image", frame.rgb), ("ground truth", colorize(frame.labels, palette)),
                 ("matmap labels over the image", blend(frame.rgb, predicted, palette))],
                class_names=classes, palette=palette, legend_labels=[frame.labels, predicted],
                title=f"frame {middle}: pixel accuracy {result.pixel_accuracy_per_frame[middle]:.1%}")
    result.files["overlay_png"] = str(out_dir / "overlay.png")
    render.render_points_png(out_dir / "map_view.png", voxels["centers"], voxels["labels"], class_names=classes,
                             palette=palette, voxel_size_m=voxel_size_m, title="matmap semantic voxel map")
    result.files["map_view_png"] = str(out_dir / "map_view.png")
    client.close_session(session_id)


def _print_report(console: Console, result: DemoResult) -> None:
    table = Table(title="What is in each region? (QueryRegion, axis-aligned box)")
    for column in ("region", "true material", "matmap answer", "confidence", "voxels", "entropy", ""):
        table.add_column(column)
    for row in result.regions:
        verdict = "[green]right[/]" if row["correct"] else "[red]wrong[/]"
        if not row.get("truth_known_to_model", True):
            verdict += " (material never trained)"
        table.add_row(row["region"], row["truth"], row["answer"], f"{row['confidence']:.2f}", str(row["voxels"]),
                      f"{row['mean_entropy_nats']:.2f}", verdict)
    console.print(table)
    right = sum(r["correct"] for r in result.regions)
    learnable = [r for r in result.regions if r.get("truth_known_to_model", True)]
    wrong_conf = [r["confidence"] for r in result.regions if not r["correct"]]
    console.print(f"regions whose material the model was trained on: {sum(r['correct'] for r in learnable)}/"
                  f"{len(learnable)} right; highest confidence on a wrong answer: "
                  f"{max(wrong_conf) if wrong_conf else float('nan'):.2f}")
    console.print(f"single-frame pixel accuracy (mean over {result.frames} frames): {result.pixel_accuracy:.1%}")
    console.print(f"fused voxel accuracy ({result.voxels_compared} voxels with ground truth): "
                  f"{result.voxel_accuracy:.1%}")
    console.print(f"regions answered right: {right}/{len(result.regions)}")
    for name, path in result.files.items():
        console.print(f"wrote {path}")
    console.print(f"demo took {result.seconds:.1f} s")
