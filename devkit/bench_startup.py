"""`matmap bench startup`: time from `matmap serve` to grpc.health SERVING, as a container starts.

Each run is a fresh process with a fresh, empty NUMBA_CACHE_DIR (a container's /tmp):
- cold: nothing shipped, the mapper kernels compile (what the image did before it shipped a cache);
- shipped: MATMAP_NUMBA_CACHE_SEED points at a kernel cache built beforehand in this same run
  (`python -m matmap.mapper.build_kernel_cache DIR`, what the Dockerfile's build step does), so
  the server copies it and only loads the compiled kernels.
The server runs as in the runtime image (no devkit extra: IMAGE_LIKE_SERVE).
Target: shipped <= 10 s on 2 cores. The JSON has every run, the medians and shipped/cold.
"""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from matmap.service.launch import stop_process

TARGET_S = 10.0
# `matmap serve` as the runtime image has it: without the devkit extra (matplotlib), whose
# guarded import in service/cli.py costs a dev checkout ~1.2 s that the image never pays.
IMAGE_LIKE_SERVE = ("import sys; sys.modules['matplotlib'] = None; "
                    "from matmap.service.cli import main; sys.argv[0] = 'matmap'; main()")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _serving(port: int) -> bool:
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        try:
            reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=0.5)
        except grpc.RpcError:
            return False
    return reply.status == health_pb2.HealthCheckResponse.SERVING


def time_to_serving(env: dict[str, str], model_dir: Path, work: Path, timeout_s: float = 300.0) -> float:
    """Seconds from spawning `matmap serve` to its first SERVING answer."""
    port = _free_port()
    cmd = [sys.executable, "-c", IMAGE_LIKE_SERVE, "serve", "--port", str(port), "--metrics-port", "0",
           "--model-dir", str(model_dir), "--snapshot-dir", str(work / "snapshots")]
    log = open(work / f"serve-{port}.log", "w")
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        while time.perf_counter() - t0 < timeout_s:
            if proc.poll() is not None:
                raise RuntimeError(f"matmap serve exited {proc.returncode}: see {log.name}")
            if _serving(port):
                return time.perf_counter() - t0
            time.sleep(0.05)
        raise TimeoutError(f"not SERVING after {timeout_s} s")
    finally:
        stop_process(proc)
        log.close()


def build_seed(env: dict[str, str], seed: Path) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "matmap.mapper.build_kernel_cache", str(seed)], env=env, check=True,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def run(model_dir: Path, repeats: int = 2, cold_repeats: int = 1) -> dict:
    base_env = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_CACHE_DIR", "MATMAP_NUMBA"))}
    base_env["MATMAP_LOG_JSON"] = "1"
    base_env.setdefault("NUMBA_CPU_NAME", "generic")  # as the image builds and runs its cache
    with tempfile.TemporaryDirectory(prefix="matmap-startup-") as tmp:
        work = Path(tmp)
        seed = work / "seed"
        seed_build_s = build_seed(base_env, seed)
        runs: dict[str, list[float]] = {"cold": [], "shipped": []}
        for mode, count in (("shipped", repeats), ("cold", cold_repeats), ("shipped", 0)):
            for i in range(count):
                cache = work / f"cache-{mode}-{i}"  # fresh and empty: a new container's /tmp
                cache.mkdir()
                env = dict(base_env, NUMBA_CACHE_DIR=str(cache))
                if mode == "shipped":
                    env["MATMAP_NUMBA_CACHE_SEED"] = str(seed)
                runs[mode].append(round(time_to_serving(env, model_dir, work), 3))
                shutil.rmtree(cache, ignore_errors=True)
    med = {m: sorted(v)[len(v) // 2] for m, v in runs.items() if v}
    return {
        "what": "matmap serve -> grpc.health SERVING, fresh NUMBA_CACHE_DIR each run",
        "cpus": len(os.sched_getaffinity(0)), "load_avg_1m": round(os.getloadavg()[0], 2),
        "seed_build_s": round(seed_build_s, 2), "runs_s": runs, "median_s": med,
        "shipped_over_cold": round(med["shipped"] / med["cold"], 3),
        "target_s": TARGET_S, "target_met": med["shipped"] <= TARGET_S,
    }
