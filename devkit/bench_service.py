"""`matmap bench service`: perf_analyzer-style load test of the gRPC service + the issue's targets.

Phases (all ratios come from this one run, on this machine):
1. rtt: Segment round trip of a 500x500 JPEG over loopback (labels only, the default request)
   vs the direct in-process onnxruntime call that fetches labels only
   (`SegmenterEngine.run_working(probs=False)` on the decoded image, same model, same thread
   count), interleaved, in this run. Target: median ratio <= 1.15. The same for RGB8 is
   reported beside it (`rtt.rgb8`).
2. sweep: for each --concurrency level, that many closed-loop clients (one channel each) send
   Segment calls; throughput and p50/p90/p99 per level, errors by status code.
3. stream: 540x960 RGB-D frames (devkit/synthetic.py views) streamed with IntegrateFrames,
   segmented at 500x500 and integrated. Target: >= 8 frames/s. Own server only: the same
   stream against a `--stream-window 1` server (the one-frame-ahead pipeline), as the
   baseline of this run (`frames_per_s_over_window_1`).
4. overload (own server only): a server with max_concurrent_requests = L = CPUs - 1 (min 1),
   max_queue = 0 and (CPUs - 1) / L onnxruntime threads per call; 3 interleaved rounds of
   unloaded (1 client), at the limit (L clients) and 4L clients, latencies pooled per phase.
   Targets: rejected calls get RESOURCE_EXHAUSTED fast; accepted p99 <= 2x unloaded p99;
   server RSS bounded (before/after/peak). A refused client retries after a 50 ms backoff.
Without --server the bench starts its own `matmap serve` subprocesses on loopback ports.
"""
from __future__ import annotations

import json
import os
import sys
import threading
import time
from concurrent import futures
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import grpc
import numpy as np

from matmap.mapper.geometry import metres_to_depth_units
from matmap.devkit.model_dir import model_dir_or_default
from matmap.service.config import usable_cpus

QHD_W, QHD_H = 960, 540


def percentiles(values_s: list[float]) -> dict:
    if not values_s:
        return {"n": 0}
    ms = np.asarray(values_s) * 1e3
    return {"n": int(ms.size), "p50_ms": round(float(np.percentile(ms, 50)), 2),
            "p90_ms": round(float(np.percentile(ms, 90)), 2), "p99_ms": round(float(np.percentile(ms, 99)), 2),
            "mean_ms": round(float(ms.mean()), 2)}


def rss_mb(pid: int) -> dict:
    fields = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                fields[key] = round(int(value.split()[0]) / 1024, 1)
    except OSError:
        pass
    return {"rss_mb": fields.get("VmRSS"), "peak_rss_mb": fields.get("VmHWM")}


def server_process(model_dir: Path, **flags):
    """`matmap serve` on a free loopback port as a subprocess; yields (address, pid)
    (service.launch.serve_subprocess, the one copy)."""
    from matmap.service.launch import serve_subprocess
    return serve_subprocess(model_dir, **flags)


def test_image(width: int = 500, height: int = 500, seed: int = 0) -> np.ndarray:
    """A smooth colourful RGB uint8 image (content does not change the model's run time)."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (max(2, height // 25), max(2, width // 25), 3), dtype=np.uint8)
    import cv2
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)


def phase_rtt(client, engine, reps: int) -> dict:
    """Round trip vs the direct labels-only onnxruntime call, interleaved (see the module docstring)."""
    from matmap.service import frames
    from matmap.v1 import types_pb2
    image = test_image()
    jpeg = frames.color_image(image, types_pb2.ENCODING_JPEG)       # encoded once: the client's cost is not the server's
    decoded = frames.decode_color(jpeg, "image", 1 << 30)  # what the server segments (JPEG-lossy)
    rgb8 = frames.color_image(image, types_pb2.ENCODING_RGB8)
    out = {}
    for name, message, pixels in (("jpeg", jpeg, decoded), ("rgb8", rgb8, image)):
        engine.run_working(pixels, probs=False)
        client.segment(message)
        direct, rpc = [], []
        for _ in range(reps):
            t0 = time.perf_counter()
            engine.run_working(pixels, probs=False)
            direct.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            client.segment(message)
            rpc.append(time.perf_counter() - t0)
        d, r = percentiles(direct), percentiles(rpc)
        out[name] = {"image": f"500x500 {name.upper()} ({len(message.data)} B)", "direct_onnxruntime_labels_only": d,
                     "grpc_round_trip": r, "ratio_p50": round(r["p50_ms"] / d["p50_ms"], 3),
                     "ratio_mean": round(r["mean_ms"] / d["mean_ms"], 3),
                     "overhead_p50_ms": round(r["p50_ms"] - d["p50_ms"], 2), "reps": reps}
    result = dict(out["jpeg"])
    result["rgb8"] = out["rgb8"]
    result["load_average"] = list(os.getloadavg())
    return result


def closed_loop(address: str, token: Optional[str], concurrency: int, *, total: Optional[int] = None,
                accepted_target: Optional[int] = None, backoff_s: float = 0.005) -> dict:
    """`concurrency` clients, each its own channel, each sending Segment calls back to back.
    Stops after `total` calls, or once `accepted_target` calls succeeded."""
    from matmap.client import MatmapClient
    image = test_image()
    lock = threading.Lock()
    state = {"sent": 0, "ok": 0}
    ok_lat: list[float] = []
    rejected_lat: list[float] = []
    errors: dict[str, int] = {}
    clients = [MatmapClient(address, token=token, timeout_s=120) for _ in range(concurrency)]
    for c in clients:
        c.wait_ready(60)

    def worker(client) -> None:
        while True:
            with lock:
                if total is not None and state["sent"] >= total:
                    return
                if accepted_target is not None and state["ok"] >= accepted_target:
                    return
                state["sent"] += 1
            t0 = time.perf_counter()
            try:
                client.segment(image)
                elapsed = time.perf_counter() - t0
                with lock:
                    state["ok"] += 1
                    ok_lat.append(elapsed)
            except grpc.RpcError as exc:
                elapsed = time.perf_counter() - t0
                with lock:
                    errors[exc.code().name] = errors.get(exc.code().name, 0) + 1
                    if exc.code() == grpc.StatusCode.RESOURCE_EXHAUSTED:
                        rejected_lat.append(elapsed)
                time.sleep(backoff_s)

    t0 = time.perf_counter()
    with futures.ThreadPoolExecutor(concurrency) as pool:
        list(pool.map(worker, clients))
    wall = time.perf_counter() - t0
    for c in clients:
        c.close()
    return {"concurrency": concurrency, "ok": state["ok"], "errors": errors, "seconds": round(wall, 3),
            "throughput_per_s": round(state["ok"] / wall, 3), "latency": percentiles(ok_lat),
            "rejected_latency": percentiles(rejected_lat), "_ok_s": ok_lat, "_rejected_s": rejected_lat}


def qhd_frames(count: int) -> tuple[list, object]:
    """(list of (rgb, depth_mm, pose)) 540x960 views of the synthetic scene, and intrinsics."""
    from matmap.mapper.geometry import Intrinsics
    intrinsics = Intrinsics(QHD_W, QHD_H, 700.0, 700.0, (QHD_W - 1) / 2, (QHD_H - 1) / 2)
    try:
        from matmap.devkit import synthetic
        scene = synthetic.make_scene(seed=0)
        poses = synthetic.orbit_poses(count)
        out = []
        for pose in poses:
            frame = scene.render(pose, intrinsics)
            out.append((frame.rgb, metres_to_depth_units(frame.depth_m), pose))
        return out, intrinsics
    except ImportError:  # devkit synthetic scene unavailable: a textured wall 1.5 m away
        rgb = test_image(QHD_W, QHD_H)
        depth = np.full((QHD_H, QHD_W), 1500, np.uint16)
        return [(rgb, depth, np.eye(4))] * count, intrinsics


def phase_stream(client, frames_count: int, pixel_stride: int = 1) -> dict:
    unique = min(frames_count, 12)
    frames, intrinsics = qhd_frames(unique)
    sid = client.create_session(intrinsics, voxel_size_m=0.02, max_depth_m=6.0, pixel_stride=pixel_stride)
    client.integrate_frame(sid, *frames[0][:2], camera_to_world=frames[0][2])  # warm the session path
    stream = [frames[i % unique] for i in range(frames_count)]
    t0 = time.perf_counter()
    summary = client.integrate_frames(sid, iter(stream), timeout_s=600)
    wall = time.perf_counter() - t0
    voxels = summary.responses[-1].stats.voxels if summary.responses else 0
    client.close_session(sid)
    timings = {k: round(float(np.mean([getattr(r.timings, k) for r in summary.responses])), 2)
               for k in ("decode_ms", "inference_ms", "integration_ms", "total_ms")}
    return {"frames": int(summary.frames_received), "integrated": int(summary.frames_integrated),
            "frame": "540x960 RGB8 + DEPTH_16UC1", "working_size": "500x500", "pixel_stride": pixel_stride,
            "seconds": round(wall, 3),
            "frames_per_s": round(summary.frames_received / wall, 3), "mean_stage_ms": timings,
            "voxels": int(voxels)}


def phase_stream_window_1(model_dir: Path, frames_count: int) -> dict:
    """The same stream against a server with `--stream-window 1` (one frame segmented ahead
    on the all-thread sessions: the pipeline before stream windows), the baseline in this run."""
    from matmap.client import MatmapClient
    with server_process(model_dir, stream_window=1) as (address, _pid):
        with MatmapClient(address, timeout_s=300) as client:
            client.wait_ready(120)
            return {"stream_window": 1, **phase_stream(client, frames_count)}


def phase_overload(model_dir: Path, requests: int, rounds: int = 3, backoff_s: float = 0.05) -> dict:
    # Sizing for latency isolation: slots x onnxruntime threads <= CPUs - 1, leaving one CPU for
    # the network path (gRPC, decoding, refusing excess calls).
    cpus = usable_cpus()
    limit = max(1, cpus - 1)
    threads = max(1, (cpus - 1) // limit)
    per_round = max(3, requests // rounds)
    runs: dict[str, list[dict]] = {"unloaded": [], "at_limit": [], "overload_4x": []}
    with server_process(model_dir, max_concurrent_requests=limit, max_queue=0, intra_op_threads=threads) as (address, pid):
        closed_loop(address, None, 1, total=2)  # warm
        before = rss_mb(pid)
        # Interleaved rounds, so load from other processes on a shared machine hits every phase.
        for _ in range(rounds):
            runs["unloaded"].append(closed_loop(address, None, 1, total=per_round))
            runs["at_limit"].append(closed_loop(address, None, limit, total=per_round))
            runs["overload_4x"].append(closed_loop(address, None, 4 * limit, accepted_target=2 * per_round,
                                                   backoff_s=backoff_s))
        after = rss_mb(pid)
    merged = {name: merge_runs(parts) for name, parts in runs.items()}
    unloaded_p99 = merged["unloaded"]["latency"].get("p99_ms")
    at_limit_p99 = merged["at_limit"]["latency"].get("p99_ms")
    accepted_p99 = merged["overload_4x"]["latency"].get("p99_ms")
    return {"limit": limit, "max_queue": 0, "intra_op_threads": threads, "rounds": rounds,
            "rejected_client_backoff_s": backoff_s, **merged,
            "accepted_p99_over_unloaded_p99": round(accepted_p99 / unloaded_p99, 3) if unloaded_p99 and accepted_p99 else None,
            "accepted_p99_over_at_limit_p99": round(accepted_p99 / at_limit_p99, 3) if at_limit_p99 and accepted_p99 else None,
            "server_memory_before": before, "server_memory_after": after}


def merge_runs(parts: list[dict]) -> dict:
    """Pool the raw latencies of several closed_loop runs of one phase."""
    ok = [v for p in parts for v in p["_ok_s"]]
    rejected = [v for p in parts for v in p["_rejected_s"]]
    errors: dict[str, int] = {}
    for p in parts:
        for code, n in p["errors"].items():
            errors[code] = errors.get(code, 0) + n
    seconds = sum(p["seconds"] for p in parts)
    return {"concurrency": parts[0]["concurrency"], "ok": len(ok), "errors": errors, "seconds": round(seconds, 3),
            "throughput_per_s": round(len(ok) / seconds, 3), "latency": percentiles(ok),
            "rejected_latency": percentiles(rejected)}


def run(*, levels: list[int], server: Optional[str], token: Optional[str], model_dir: Optional[Path],
        requests_per_level: int = 20, stream_frames: int = 20) -> dict:
    from matmap.client import MatmapClient
    from matmap.service.inference import SegmenterEngine

    model_dir = model_dir_or_default(model_dir)
    report: dict = {"machine": {"usable_cpus": usable_cpus(), "os_cpus": os.cpu_count()},
                    "model_dir": str(model_dir)}
    engine = SegmenterEngine(model_dir)  # the direct baseline (same threads as the server default)
    report["model"] = {"arch": engine.arch, "crf_iterations": engine.crf_iterations, "threads": engine.threads}

    @contextmanager
    def target():
        if server:
            yield server
        else:
            with server_process(model_dir) as (address, _pid):
                yield address

    with target() as address:
        report["server"] = address if server else f"own subprocess ({address})"
        with MatmapClient(address, token=token, timeout_s=300) as client:
            client.wait_ready(120)
            report["rtt"] = phase_rtt(client, engine, requests_per_level)
            report["sweep"] = [_public(closed_loop(address, token, c, total=max(requests_per_level, 3 * c)))
                               for c in levels]
            report["stream"] = phase_stream(client, stream_frames)
            report["stream_stride2"] = phase_stream(client, stream_frames, pixel_stride=2)
    del engine
    if not server:
        report["stream_window_1"] = phase_stream_window_1(model_dir, stream_frames)
        report["stream"]["frames_per_s_over_window_1"] = round(
            report["stream"]["frames_per_s"] / report["stream_window_1"]["frames_per_s"], 3)
        report["overload"] = phase_overload(model_dir, requests_per_level)
    report["targets"] = targets(report)
    return report


def _public(result: dict) -> dict:
    return {k: v for k, v in result.items() if not k.startswith("_")}


def targets(report: dict) -> dict:
    out = {"segment_rtt_ratio_le_1.15": {"value": report["rtt"]["ratio_p50"],
                                         "met": report["rtt"]["ratio_p50"] <= 1.15},
           "stream_qhd_fps_ge_8": {"value": report["stream"]["frames_per_s"],
                                   "met": report["stream"]["frames_per_s"] >= 8.0}}
    overload = report.get("overload")
    if overload:
        rejected = overload["overload_4x"]["rejected_latency"]
        ok = overload["overload_4x"]["latency"]
        out["overload_rejections_fast"] = {
            "rejected": rejected.get("n", 0), "rejected_p99_ms": rejected.get("p99_ms"),
            "accepted_p50_ms": ok.get("p50_ms"),
            "met": bool(rejected.get("n")) and rejected["p99_ms"] < 0.1 * (ok.get("p50_ms") or 0)}
        ratio = overload["accepted_p99_over_unloaded_p99"]
        out["overload_accepted_p99_le_2x_unloaded"] = {"value": ratio, "met": ratio is not None and ratio <= 2.0}
        before, after = overload["server_memory_before"], overload["server_memory_after"]
        growth = (after["rss_mb"] or 0) - (before["rss_mb"] or 0)
        out["overload_memory_bounded"] = {"rss_before_mb": before["rss_mb"], "rss_after_mb": after["rss_mb"],
                                          "peak_rss_mb": after["peak_rss_mb"], "growth_mb": round(growth, 1),
                                          "met": growth < 200}
    return out


def print_table(report: dict) -> None:
    from rich.console import Console
    from rich.table import Table
    console = Console(width=None if sys.stdout.isatty() else 110)
    rtt = report["rtt"]
    console.print(f"Segment 500x500 JPEG: direct labels-only {rtt['direct_onnxruntime_labels_only']['p50_ms']} ms, "
                  f"gRPC {rtt['grpc_round_trip']['p50_ms']} ms -> ratio {rtt['ratio_p50']} "
                  f"(RGB8: {rtt['rgb8']['ratio_p50']})")
    table = Table(title="concurrency sweep (Segment 500x500)")
    for column in ("concurrency", "ok", "errors", "throughput/s", "p50 ms", "p90 ms", "p99 ms"):
        table.add_column(column, justify="right")
    for row in report["sweep"]:
        lat = row["latency"]
        table.add_row(str(row["concurrency"]), str(row["ok"]), json.dumps(row["errors"]), str(row["throughput_per_s"]),
                      str(lat.get("p50_ms")), str(lat.get("p90_ms")), str(lat.get("p99_ms")))
    console.print(table)
    stream = report["stream"]
    console.print(f"stream 540x960 RGB-D: {stream['frames_per_s']} frames/s, stages {stream['mean_stage_ms']}")
    stream = report["stream_stride2"]
    console.print(f"stream 540x960 RGB-D, pixel_stride 2: {stream['frames_per_s']} frames/s, stages {stream['mean_stage_ms']}")
    if "stream_window_1" in report:
        stream = report["stream_window_1"]
        console.print(f"stream 540x960 RGB-D, --stream-window 1 (baseline): {stream['frames_per_s']} frames/s "
                      f"(default window: {report['stream']['frames_per_s_over_window_1']}x), stages {stream['mean_stage_ms']}")
    for name, result in report["targets"].items():
        console.print(f"{'MET ' if result['met'] else 'MISS'} {name}: {result}")
