"""Bench: IntegrateFrame through HAProxy (the one-machine fleet, devkit.fleet) vs direct to one
replica, in the same run, on the same replicas (fleet mode on for both: leases and
write-behind are in both numbers, so the ratio is the balancer hop).

    python -m matmap.devkit.bench_fleet --json --out out/bench

For each concurrency (robots, one session each, frames sent back to back): frames/s and
p50/p99 latency, direct (every session on replica r1) and through HAProxy (sessions spread
over the replicas by the ring), and the ratios haproxy/direct. On a machine with fewer cores
than replicas the replicas share them: read the throughput ratio at concurrency > 1 as an
upper bound of the proxy cost, not as fleet scaling (docs/fleet.md).
"""
from __future__ import annotations

import argparse
import json
import os
import secrets
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from matmap.devkit.fleet import REPO, Fleet

WIDTH, HEIGHT = 80, 60
INTRINSICS = {"width": WIDTH, "height": HEIGHT, "fx": 70.0, "fy": 70.0, "cx": 39.5, "cy": 29.5}


def frames(count: int, seed: int) -> list[tuple]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        rgb = np.full((HEIGHT, WIDTH, 3), rng.integers(0, 255, 3), np.uint8)
        depth = np.full((HEIGHT, WIDTH), 1000 + 10 * (i % 7), np.uint16)
        pose = np.eye(4)
        pose[0, 3] = 0.02 * (i % 5)
        out.append((rgb, depth, pose))
    return out


def merge(a: dict, b: dict) -> dict:
    """Two runs of one path as one: frames/s over both, percentiles of all latencies."""
    ms = np.asarray(a["latencies_ms"] + b["latencies_ms"])
    frames_count, wall = a["frames"] + b["frames"], a["wall_s"] + b["wall_s"]
    return {"robots": a["robots"], "frames": frames_count, "errors": a["errors"] + b["errors"],
            "wall_s": round(wall, 3), "frames_per_s": round(frames_count / wall, 2),
            "p50_ms": round(float(np.percentile(ms, 50)), 2) if len(ms) else None,
            "p99_ms": round(float(np.percentile(ms, 99)), 2) if len(ms) else None,
            "runs_frames_per_s": [a["frames_per_s"], b["frames_per_s"]]}


def run(target: str, robots: int, frames_each: int) -> dict:
    from matmap.client import MatmapClient
    latencies: list[float] = []
    lock = threading.Lock()
    errors: list[str] = []

    def robot(index: int) -> None:
        with MatmapClient(target, timeout_s=60) as client:
            sid = client.create_session(INTRINSICS, voxel_size_m=0.05, session_id=secrets.token_hex(16))
            mine = []
            for rgb, depth, pose in frames(frames_each, index):
                t0 = time.perf_counter()
                try:
                    client.integrate_frame(sid, rgb, depth, camera_to_world=pose, retries=10)
                except Exception as exc:  # noqa: BLE001 - counted, reported
                    errors.append(str(exc)[:200])
                    return
                mine.append(time.perf_counter() - t0)
            client.close_session(sid)
            with lock:
                latencies.extend(mine)

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(robots)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    ms = np.asarray(latencies) * 1e3
    return {"robots": robots, "frames": len(latencies), "errors": len(errors), "wall_s": round(wall, 3),
            "frames_per_s": round(len(latencies) / wall, 2),
            "p50_ms": round(float(np.percentile(ms, 50)), 2) if len(ms) else None,
            "p99_ms": round(float(np.percentile(ms, 99)), 2) if len(ms) else None,
            "latencies_ms": [round(float(v), 3) for v in ms]}


def bench(model_dir: Path, *, replicas: int = 3, concurrency=(1, 6), frames_each: int = 60,
          working: tuple[int, int] = (64, 48)) -> dict:
    results: dict = {"bench": "fleet", "replicas": replicas, "frame": f"{WIDTH}x{HEIGHT}",
                     "working_size": f"{working[0]}x{working[1]}", "model_dir": str(model_dir),
                     "cpus": os.cpu_count(), "load_avg_before": os.getloadavg()[0], "levels": []}
    with tempfile.TemporaryDirectory() as folder, \
            Fleet(Path(folder), model_dir, replicas=replicas, slots=replicas,
                  env={"MATMAP_INTRA_OP_THREADS": "1", "MATMAP_STREAM_WINDOW": "1"},
                  serve_args=["--working-width", str(working[0]), "--working-height", str(working[1])]) as fleet:
        direct = f"127.0.0.1:{fleet.replicas[0].port}"
        run(direct, 1, 10)  # warm both paths
        run(fleet.target, 1, 10)
        for robots in concurrency:  # A B B A: drifts of a shared machine's load hit both paths alike
            half = max(1, frames_each // 2)
            d1, h1, h2, d2 = (run(direct, robots, half), run(fleet.target, robots, half),
                              run(fleet.target, robots, half), run(direct, robots, half))
            d, h = merge(d1, d2), merge(h1, h2)
            results["levels"].append({
                "robots": robots, "direct": d, "haproxy": h,
                "throughput_ratio": round(h["frames_per_s"] / d["frames_per_s"], 3) if d["frames_per_s"] else None,
                "p99_ratio": round(h["p99_ms"] / d["p99_ms"], 3) if d["p99_ms"] and h["p99_ms"] else None})
    results["load_avg_after"] = os.getloadavg()[0]
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model-dir", type=Path, default=REPO / "deploy" / "models" / "default")
    parser.add_argument("--replicas", type=int, default=3)
    parser.add_argument("--frames", type=int, default=150, help="frames per robot")
    parser.add_argument("--concurrency", default="1,6")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path, default=None, help="folder for fleet.json")
    args = parser.parse_args(argv)
    from matmap.devkit.fleet import haproxy_binary
    if haproxy_binary() is None:  # bench all goes on; the reason is in the JSON
        print(json.dumps({"bench": "fleet", "skipped": "haproxy is not installed (make sysdeps-test)"}))
        return 0
    result = bench(args.model_dir, replicas=args.replicas, frames_each=args.frames,
                   concurrency=tuple(int(c) for c in args.concurrency.split(",")))
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "fleet.json").write_text(text)
    print(text if args.json else "\n".join(
        f"robots {lv['robots']}: direct {lv['direct']['frames_per_s']} fps p99 {lv['direct']['p99_ms']} ms, "
        f"haproxy {lv['haproxy']['frames_per_s']} fps p99 {lv['haproxy']['p99_ms']} ms"
        for lv in result["levels"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
