"""`matmap demo`: the whole path end to end, on the embedded default model and generated data.

1. starts `matmap serve` (a real server process on a loopback port) with the default model,
2. renders a synthetic RGB-D sequence with known per-pixel materials and camera poses
   (mapper.synthetic: an Open3D ray-cast scene textured with real photos),
3. streams every frame into a mapping session (IntegrateFrame with the client's pose),
4. asks region questions about each object of the scene (QueryRegion with a box),
5. prints a table with the honest accuracy against the scene's ground truth, and
6. writes out/demo/overlay.png (labels over the photo, with a legend), out/demo/map.ply
   (the semantic map), out/demo/map_view.png and out/demo/summary.json.
Exits 0 only if every step worked; accuracy is reported, not asserted (it is a demo).
"""
from __future__ import annotations

import io
import json
import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from mapper import synthetic
from mapper.classes import IGNORE_INDEX
from mapper.geometry import Intrinsics
from matmap.v1 import mapping_pb2, mapping_pb2_grpc, segmentation_pb2, segmentation_pb2_grpc, types_pb2
from service.overlay import blend, colorize, save_panels

MAX_MESSAGE_BYTES = 64 * 1024 * 1024
CHANNEL_OPTIONS = [("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
                   ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES)]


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


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def start_server(model_dir: Path | None, snapshot_dir: Path, log_path: Path) -> tuple[subprocess.Popen, str]:
    """Start `matmap serve` on a free loopback port; returns (process, address)."""
    port = _free_port()
    cmd = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
           "--metrics-port", "0", "--snapshot-dir", str(snapshot_dir)]
    if model_dir is not None:
        cmd += ["--model-dir", str(model_dir)]
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log = open(log_path, "wb")
    process = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    return process, f"127.0.0.1:{port}"


def wait_until_serving(channel: grpc.Channel, process: subprocess.Popen | None, timeout_s: float) -> None:
    """Poll grpc.health.v1 until SERVING (the server warms the model before it says so)."""
    stub = health_pb2_grpc.HealthStub(channel)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise RuntimeError(f"server exited with code {process.returncode} before serving")
        try:
            reply = stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=2)
            if reply.status == health_pb2.HealthCheckResponse.SERVING:
                return
        except grpc.RpcError:
            pass
        time.sleep(0.3)
    raise TimeoutError(f"server not SERVING after {timeout_s:.0f} s")


def _color_message(rgb: np.ndarray) -> types_pb2.Image:
    h, w = rgb.shape[:2]
    return types_pb2.Image(width=w, height=h, encoding=types_pb2.RGB8, data=np.ascontiguousarray(rgb).tobytes())


def _depth_message(depth_m: np.ndarray) -> types_pb2.Image:
    """Depth as 16UC1 millimetres (the ROS convention), invalid -> 0."""
    h, w = depth_m.shape
    depth_mm = np.where(np.isfinite(depth_m), depth_m * 1000.0, 0).round().clip(0, 65535).astype("<u2")
    return types_pb2.Image(width=w, height=h, encoding=types_pb2.DEPTH_16UC1, data=depth_mm.tobytes(),
                           depth_scale=1000.0)


def _labels_from(image: types_pb2.Image) -> np.ndarray:
    if image.encoding == types_pb2.PNG:
        import cv2
        return cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_UNCHANGED)
    return np.frombuffer(image.data, np.uint8).reshape(image.height, image.width)


def _box(lo: Sequence[float], hi: Sequence[float]) -> mapping_pb2.AxisAlignedBox:
    return mapping_pb2.AxisAlignedBox(min=types_pb2.Vector3(x=lo[0], y=lo[1], z=lo[2]),
                                      max=types_pb2.Vector3(x=hi[0], y=hi[1], z=hi[2]))


def _object_query_box(region, voxel_size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The box a robot would ask about for one object: its bounds grown by half a voxel (a
    surface voxel's centre lies up to that far outside the surface), with the bottom raised
    by one voxel so the floor it stands on is not counted."""
    half = voxel_size_m / 2
    lo = np.asarray(region.aabb_min, np.float64) - half
    hi = np.asarray(region.aabb_max, np.float64) + half
    lo[2] = region.aabb_min[2] + voxel_size_m
    return lo, hi


def _export(stub: mapping_pb2_grpc.MappingStub, session_id: str, fmt: int) -> bytes:
    buffer = io.BytesIO()
    for chunk in stub.ExportMap(mapping_pb2.ExportMapRequest(session_id=session_id, format=fmt), timeout=120):
        buffer.write(chunk.data)
    return buffer.getvalue()


def _voxel_accuracy(npz_bytes: bytes, scene, voxel_size_m: float) -> tuple[float, int]:
    """Fraction of mapped voxels whose argmax label equals the scene's true surface material."""
    data = np.load(io.BytesIO(npz_bytes))
    centres, labels = data["centers"], data["labels"]
    truth = scene.surface_labels(centres)
    known = truth != IGNORE_INDEX
    if not known.any():
        return float("nan"), 0
    return float(np.mean(labels[known] == truth[known])), int(known.sum())


def run_demo(out_dir: Path, *, frames: int = 24, width: int = 640, height: int = 480,
             voxel_size_m: float = 0.02, seed: int = 0, server: str | None = None,
             model_dir: Path | None = None, console: Console | None = None) -> DemoResult:
    """Run the demo; raises on any failure (the CLI turns that into a non-zero exit)."""
    console = console or Console(width=None if sys.stdout.isatty() else 110)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    result = DemoResult()
    process = None
    if server is None:
        console.print("[bold]matmap demo[/]: starting the server with the embedded default model ...")
        process, server = start_server(model_dir, out_dir / "snapshots", out_dir / "server.log")
    try:
        channel = grpc.insecure_channel(server, options=CHANNEL_OPTIONS)
        wait_until_serving(channel, process, timeout_s=180)
        segmentation = segmentation_pb2_grpc.SegmentationStub(channel)
        mapping = mapping_pb2_grpc.MappingStub(channel)
        info = segmentation.GetModelInfo(segmentation_pb2.GetModelInfoRequest(), timeout=10)
        classes = list(info.classes)
        palette = [(c.r, c.g, c.b) for c in info.palette]
        result.model = {"arch": info.arch, "crf_iterations": info.crf_iterations, "training": info.training,
                        "working_size": [info.working_width, info.working_height]}
        console.print(f"server {server} is SERVING: {info.arch}, CRF-RNN T={info.crf_iterations}, "
                      f"{len(classes)} classes, working size {info.working_width}x{info.working_height}")

        scene = synthetic.make_scene(seed=seed)
        intrinsics = Intrinsics(width=width, height=height, fx=525.0 * width / 640, fy=525.0 * height / 480,
                                cx=(width - 1) / 2, cy=(height - 1) / 2)
        poses = synthetic.orbit_poses(frames, scene=scene)
        config = mapping_pb2.SessionConfig(
            intrinsics=types_pb2.CameraIntrinsics(width=width, height=height, fx=intrinsics.fx, fy=intrinsics.fy,
                                                  cx=intrinsics.cx, cy=intrinsics.cy, skew=0.0),
            voxel_size_m=voxel_size_m, min_depth_m=0.1, max_depth_m=8.0, pose_source=mapping_pb2.CLIENT,
            enable_tsdf=False, name="matmap demo")
        session = mapping.CreateSession(mapping_pb2.CreateSessionRequest(config=config), timeout=10)
        session_id = session.session_id
        metadata = (("x-matmap-session", session_id),)

        shown = None
        with Progress(console=console, transient=False) as progress:
            task = progress.add_task("integrating frames", total=len(poses))
            for index, pose in enumerate(poses):
                frame = scene.render(pose, intrinsics)
                request = mapping_pb2.IntegrateFrameRequest(
                    session_id=session_id,
                    frame=types_pb2.Frame(color=_color_message(frame.rgb), depth=_depth_message(frame.depth_m),
                                          timestamp_ns=time.time_ns(), sequence=index),
                    camera_to_world=types_pb2.Pose(matrix=np.asarray(pose, np.float64).ravel().tolist()),
                    return_labels=True)
                reply = mapping.IntegrateFrame(request, timeout=120, metadata=metadata)
                predicted = _labels_from(reply.labels)
                known = frame.labels != IGNORE_INDEX
                result.pixel_accuracy_per_frame.append(float(np.mean(predicted[known] == frame.labels[known])))
                if index == len(poses) // 2:
                    shown = (frame, predicted)
                progress.update(task, advance=1, description=f"frame {index + 1}/{len(poses)}: "
                                f"{reply.points_integrated} points, {reply.stats.voxels} voxels")
        result.frames = len(poses)

        for region in scene.objects:
            lo, hi = _object_query_box(region, voxel_size_m)
            answer = mapping.QueryRegion(mapping_pb2.QueryRegionRequest(
                session_id=session_id, box=_box(lo, hi), min_observations=1),
                timeout=10, metadata=metadata)
            result.regions.append({
                "region": region.name, "truth": classes[region.label],
                "answer": answer.dominant_class_name or "(empty)",
                "confidence": round(answer.dominant_confidence, 3), "voxels": int(answer.voxel_count),
                "mean_entropy_nats": round(answer.mean_entropy, 3),
                "correct": answer.dominant_class_name == classes[region.label],
            })

        npz = _export(mapping, session_id, mapping_pb2.VOXELS_NPZ)
        result.voxel_accuracy, result.voxels_compared = _voxel_accuracy(npz, scene, voxel_size_m)
        ply = _export(mapping, session_id, mapping_pb2.POINTS_PLY)
        (out_dir / "map.ply").write_bytes(ply)
        result.files["map_ply"] = str(out_dir / "map.ply")

        frame, predicted = shown
        save_panels(out_dir / "overlay.png",
                    [("camera image", frame.rgb), ("ground truth", colorize(frame.labels, palette)),
                     ("matmap labels over the image", blend(frame.rgb, predicted, palette))],
                    class_names=classes, palette=palette, legend_labels=[frame.labels, predicted],
                    title=f"frame {len(poses) // 2}: pixel accuracy {result.pixel_accuracy_per_frame[len(poses) // 2]:.1%}")
        result.files["overlay_png"] = str(out_dir / "overlay.png")
        _render_map_view(npz, classes, palette, voxel_size_m, out_dir / "map_view.png", result)
        mapping.CloseSession(mapping_pb2.CloseSessionRequest(session_id=session_id), timeout=10, metadata=metadata)
        channel.close()
    finally:
        if process is not None:
            _stop(process)
    result.seconds = time.monotonic() - started
    _print_report(console, result)
    (out_dir / "summary.json").write_text(json.dumps(
        {**result.__dict__, "pixel_accuracy": result.pixel_accuracy}, indent=2, default=float) + "\n")
    return result


def _render_map_view(npz_bytes: bytes, classes, palette, voxel_size_m: float, path: Path, result: DemoResult) -> None:
    from mapper import render
    data = np.load(io.BytesIO(npz_bytes))
    render.render_points_png(path, data["centers"], data["labels"], class_names=classes, palette=palette,
                             voxel_size_m=voxel_size_m, title="matmap semantic voxel map")
    result.files["map_view_png"] = str(path)


def _stop(process: subprocess.Popen) -> None:
    """SIGTERM (graceful drain), then kill if it does not exit in time."""
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def _print_report(console: Console, result: DemoResult) -> None:
    table = Table(title="What is in each region? (QueryRegion, axis-aligned box)")
    for column in ("region", "true material", "matmap answer", "confidence", "voxels", "entropy", ""):
        table.add_column(column)
    for row in result.regions:
        table.add_row(row["region"], row["truth"], row["answer"], f"{row['confidence']:.2f}", str(row["voxels"]),
                      f"{row['mean_entropy_nats']:.2f}", "[green]right[/]" if row["correct"] else "[red]wrong[/]")
    console.print(table)
    right = sum(r["correct"] for r in result.regions)
    console.print(f"single-frame pixel accuracy (mean over {result.frames} frames): {result.pixel_accuracy:.1%}")
    console.print(f"fused voxel accuracy ({result.voxels_compared} voxels with ground truth): "
                  f"{result.voxel_accuracy:.1%}")
    console.print(f"regions answered right: {right}/{len(result.regions)}")
    for name, path in result.files.items():
        console.print(f"wrote {path}")
    console.print(f"demo took {result.seconds:.1f} s")
