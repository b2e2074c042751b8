"""A bounded soak (issue 13): mixed traffic against a real `matmap serve` subprocess for
SOAK_SECONDS (2 minutes), then every session closed; 0 INTERNAL, and the server's RSS after
closing all sessions within RSS_BAND (10%) of its RSS before them (at most 10% above).

Traffic: SOAK_THREADS client threads (each its own channel), each keeping up to
SESSIONS_PER_THREAD sessions (one in four with enable_tsdf) and choosing at random among
CreateSession, IntegrateFrame, IntegrateFrames, QueryRegion (with and without voxels),
ExportMap (every format), Segment, StreamSegment, SaveSession, LoadSession, CloseSession
(with and without save), ListSessions and GetModelInfo. Frames are 160x120 RGB-D of a noisy
wall seen from a moving camera, so maps keep growing until their sessions close.

RSS "before" is measured after a warm-up: one call of every kind, then WARM_UP_S of the same
traffic from the same threads, every session closed again. The first calls, and the first
calls at this concurrency, allocate what the process keeps for its life (onnxruntime's arena
grows to the peak of concurrent inferences, grpc's threads and buffers, numba's and Open3D's
first-use state), which is not what the band is about; the RSS at start-up, before the
warm-up, is printed too. After the sessions close, the RSS is read once the allocator has
settled (SETTLE_S, then stable for 2 s). The band is one-sided: at most RSS_BAND above.

What makes it hold is service.heap (the server trims its heap after sessions close, and runs
with 2 malloc arenas): without it the RSS stayed 43-62% above the baseline. Run with -s to see
the numbers; MATMAP_SOAK_S changes the duration.
"""
from __future__ import annotations

import os
import random
import threading
import time
from collections import Counter

import grpc
import numpy as np
import pytest

from hostile_helpers import (INTRINSICS, ServerProcess, build_model_dir, palette_image, server_factory,  # noqa: F401
                             tiny_model_dir, wait_for)

from matmap.service import heap
from matmap.client import MatmapClient

SOAK_SECONDS = float(os.environ.get("MATMAP_SOAK_S", "120"))
WARM_UP_S = 30.0            # the same traffic, before the baseline (see the module docstring)
SETTLE_S = 3.0
SOAK_THREADS = 4
SESSIONS_PER_THREAD = 3
RSS_BAND = 0.10
W, H = 160, 120
K = {"width": W, "height": H, "fx": 140.0, "fy": 140.0, "cx": 79.5, "cy": 59.5}
MIB = 1 << 20
SC = grpc.StatusCode
# busy answers a loaded server may give (retry with backoff); anything else but OK fails the soak
BUSY = {SC.RESOURCE_EXHAUSTED}


def _frame(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    rgb = palette_image(int(rng.integers(0, 23)), H, W)
    rgb = np.clip(rgb.astype(np.int16) + rng.integers(-12, 12, rgb.shape), 0, 255).astype(np.uint8)
    distance = rng.uniform(1.0, 3.0)
    depth = (distance * 1000 + rng.normal(0, 30, (H, W))).clip(0, 65535).astype(np.uint16)
    return rgb, depth


def _pose(step: int, rng: np.random.Generator) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = (0.05 * step + rng.normal(0, 0.01), rng.normal(0, 0.05), 0.0)
    return pose


class Traffic:
    """One client thread's mixed calls; counts every status per RPC."""

    def __init__(self, target: str, seed: int, counts: Counter, lock: threading.Lock) -> None:
        self.client = MatmapClient(target, timeout_s=120)
        self.rng = np.random.default_rng(seed)
        self.pick = random.Random(seed)
        self.sessions: dict[str, dict] = {}      # id -> {"step": n, "tsdf": bool}
        self.snapshots: list[str] = []
        self.counts, self.lock = counts, lock
        self.errors: list[str] = []

    def call(self, rpc: str, fn):
        try:
            result, code = fn(), SC.OK
        except grpc.RpcError as exc:
            result, code = None, exc.code()
            if code not in BUSY:
                self.errors.append(f"{rpc}: {code.name}: {exc.details()}")
        with self.lock:
            self.counts[(rpc, code.name)] += 1
        return result

    # ------------------------------------------------------------------ operations
    def create(self) -> None:
        if len(self.sessions) >= SESSIONS_PER_THREAD:
            return self.close()
        tsdf = self.pick.random() < 0.25
        sid = self.call("CreateSession", lambda: self.client.create_session(
            K, voxel_size_m=0.02, max_voxels=200_000, enable_tsdf=tsdf, name=f"soak {tsdf}"))
        if sid:
            self.sessions[sid] = {"step": 0, "tsdf": tsdf}

    def _session(self) -> str | None:
        if not self.sessions:
            self.create()
        return self.pick.choice(list(self.sessions)) if self.sessions else None

    def integrate(self) -> None:
        sid = self._session()
        if sid:
            state = self.sessions[sid]
            state["step"] += 1
            rgb, depth = _frame(self.rng)
            pose, labels = _pose(state["step"], self.rng), self.pick.random() < 0.3
            self.call("IntegrateFrame", lambda: self.client.integrate_frame(sid, rgb, depth, camera_to_world=pose,
                                                                            return_labels=labels))

    def integrate_stream(self) -> None:
        sid = self._session()
        if sid:
            state = self.sessions[sid]
            frames = []
            for _ in range(self.pick.randint(2, 5)):
                state["step"] += 1
                frames.append((*_frame(self.rng), _pose(state["step"], self.rng)))
            self.call("IntegrateFrames", lambda: self.client.integrate_frames(sid, iter(frames), timeout_s=120))

    def query(self) -> None:
        sid = self._session()
        if sid:
            kind = self.pick.choice(["box", "sphere", "point", "oriented"])
            voxels = self.pick.random() < 0.3
            if kind == "box":
                fn = lambda: self.client.query_box(sid, [-1, -2, 0], [3, 2, 4], return_voxels=voxels)  # noqa: E731
            elif kind == "sphere":
                fn = lambda: self.client.query_sphere(sid, [0.5, 0, 2], 1.0, return_voxels=voxels)  # noqa: E731
            elif kind == "point":
                fn = lambda: self.client.query_point(sid, [0.2, 0.1, 2.0])  # noqa: E731
            else:
                fn = lambda: self.client.query_oriented_box(sid, [0, 0, 2], [2, 2, 3], np.eye(3),  # noqa: E731
                                                             min_observations=2)
            self.call("QueryRegion", fn)

    def export(self) -> None:
        sid = self._session()
        if sid:
            formats = ["points_ply", "voxels_npz"] + (["mesh_ply"] if self.sessions[sid]["tsdf"] else [])
            fmt = self.pick.choice(formats)
            self.call("ExportMap", lambda: self.client.export_map(sid, fmt, timeout_s=120))

    def segment(self) -> None:
        rgb, _ = _frame(self.rng)
        self.call("Segment", lambda: self.client.segment(rgb, return_probabilities=self.pick.random() < 0.3,
                                                         return_confidence=True))

    def stream_segment(self) -> None:
        images = [_frame(self.rng)[0] for _ in range(self.pick.randint(1, 4))]
        self.call("StreamSegment", lambda: list(self.client.stream_segment(images, timeout_s=120)))

    def save(self) -> None:
        sid = self._session()
        if sid:
            answer = self.call("SaveSession", lambda: self.client.save_session(sid))
            if answer:
                self.snapshots = (self.snapshots + [answer.snapshot_id])[-4:]

    def load(self) -> None:
        if not self.snapshots:
            return self.save()
        if len(self.sessions) >= SESSIONS_PER_THREAD:
            self.close()
        snapshot = self.pick.choice(self.snapshots)
        sid = self.call("LoadSession", lambda: self.client.load_session(snapshot))
        if sid:
            self.sessions[sid] = {"step": 40, "tsdf": False}  # a loaded session has no TSDF

    def close(self) -> None:
        if self.sessions:
            sid = self.pick.choice(list(self.sessions))
            save = self.pick.random() < 0.3
            snapshot = self.call("CloseSession", lambda: self.client.close_session(sid, save=save))
            if snapshot:
                self.snapshots = (self.snapshots + [snapshot])[-4:]
            self.sessions.pop(sid, None)

    def listing(self) -> None:
        self.call("ListSessions", self.client.list_sessions)

    def model_info(self) -> None:
        self.call("GetModelInfo", self.client.model_info)

    OPERATIONS = {"integrate": 22, "integrate_stream": 8, "query": 16, "export": 5, "segment": 12,
                  "stream_segment": 5, "create": 6, "close": 5, "save": 3, "load": 3, "listing": 3, "model_info": 2}

    def run(self, stop: threading.Event) -> None:
        names, weights = zip(*self.OPERATIONS.items())
        try:
            while not stop.is_set():
                getattr(self, self.pick.choices(names, weights)[0])()
        except Exception as exc:  # noqa: BLE001 - reported by the test
            self.errors.append(f"client thread crashed: {type(exc).__name__}: {exc}")

    def warm_up(self) -> None:
        """One call of every kind, on a session that is closed again."""
        self.create()
        while not self.sessions or not any(s["tsdf"] for s in self.sessions.values()):
            sid = self.call("CreateSession", lambda: self.client.create_session(K, voxel_size_m=0.02, enable_tsdf=True))
            self.sessions[sid] = {"step": 0, "tsdf": True}
        for sid in list(self.sessions):
            rgb, depth = _frame(self.rng)
            self.call("IntegrateFrame", lambda: self.client.integrate_frame(sid, rgb, depth, camera_to_world=np.eye(4)))
            self.call("IntegrateFrames", lambda: self.client.integrate_frames(
                sid, iter([(rgb, depth, _pose(1, self.rng)), (rgb, depth, _pose(2, self.rng))]), timeout_s=120))
            for fmt in ["points_ply", "voxels_npz"] + (["mesh_ply"] if self.sessions[sid]["tsdf"] else []):
                self.call("ExportMap", lambda: self.client.export_map(sid, fmt, timeout_s=120))
            self.call("QueryRegion", lambda: self.client.query_box(sid, [-1, -2, 0], [3, 2, 4], return_voxels=True))
        self.segment()
        self.stream_segment()
        self.save()
        self.load()
        self.listing()
        self.model_info()
        self.close_all()

    def close_all(self) -> None:
        for sid in list(self.sessions):
            self.call("CloseSession", lambda: self.client.close_session(sid))
            self.sessions.pop(sid, None)


def _settled_rss(server: ServerProcess, timeout_s: float = 30.0) -> int:
    """The server's RSS once the allocator has settled: after SETTLE_S, read every 0.5 s until
    five readings (2 s) agree within 1 MiB."""
    time.sleep(SETTLE_S)
    readings = [server.status()["VmRSS"]]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        time.sleep(0.5)
        readings.append(server.status()["VmRSS"])
        if len(readings) >= 5 and max(readings[-5:]) - min(readings[-5:]) < MIB:
            break
    return readings[-1]


def _burst(target: str, seconds: float, seed: int, counts: Counter, lock: threading.Lock) -> tuple[list, list]:
    """SOAK_THREADS threads of mixed traffic for `seconds`; (their Traffic, RSS samples every 5 s)."""
    threads = [Traffic(target, seed + i, counts, lock) for i in range(SOAK_THREADS)]
    stop = threading.Event()
    workers = [threading.Thread(target=t.run, args=(stop,), daemon=True) for t in threads]
    for worker in workers:
        worker.start()
    samples, t0 = [], time.monotonic()
    while time.monotonic() - t0 < seconds:
        time.sleep(min(5.0, max(0.0, seconds - (time.monotonic() - t0))))
        samples.append(_rss_of(target))
    stop.set()
    for worker in workers:
        worker.join(180)
    return threads, samples


_SERVERS: dict[str, ServerProcess] = {}


def _rss_of(target: str) -> int:
    return _SERVERS[target].status()["VmRSS"]


@pytest.mark.slow
def test_mixed_traffic_for_two_minutes_leaves_no_internal_and_returns_memory(tmp_path):
    model_dir = build_model_dir(tmp_path / "tiny_model")
    server = ServerProcess(model_dir, tmp_path / "snapshots",
                           args=["--working-width", "160", "--working-height", "120"])
    counts: Counter = Counter()
    lock = threading.Lock()
    target = f"127.0.0.1:{server.port}"
    _SERVERS[target] = server
    try:
        at_start = _settled_rss(server)
        # warm-up: one call of every kind, then the soak's own traffic for WARM_UP_S; all closed
        warm = Traffic(target, 0, counts, lock)
        warm.warm_up()
        warm_threads, _ = _burst(target, WARM_UP_S, 100, counts, lock)
        for traffic in warm_threads:
            traffic.close_all()
        warm_calls = sum(counts.values())
        before = _settled_rss(server)
        server.reset_peak()

        t0 = time.monotonic()
        threads, samples = _burst(target, SOAK_SECONDS, 1, counts, lock)
        soak_s = time.monotonic() - t0
        peak = server.status()["VmHWM"]
        open_sessions = sum(len(t.sessions) for t in threads)
        for traffic in threads:
            traffic.close_all()
        with MatmapClient(target) as client:
            assert client.list_sessions() == []
            assert client.health() == "SERVING"
        after = _settled_rss(server)
    finally:
        server.stop()
        _SERVERS.pop(target, None)

    internal_logged = [e for e in server.lines if e.get("code") in ("INTERNAL", "UNKNOWN") or
                       e.get("msg") == "unhandled error"]
    calls = sum(counts.values())
    trims = [e for e in server.lines if e.get("msg") == "heap trimmed"]
    table = "\n".join(f"  {rpc:16} {code:20} {n:6d}" for (rpc, code), n in sorted(counts.items()))
    print(f"\n[soak] {calls - warm_calls} calls in {soak_s:.0f} s from {SOAK_THREADS} threads ({open_sessions} sessions "
          f"open at the end, then closed), {warm_calls} in the warm-up; statuses (both):\n{table}\n"
          f"[soak] RSS at start-up {at_start / MIB:.0f} MiB, before the sessions (after the warm-up) "
          f"{before / MIB:.0f} MiB, during the soak {min(samples) / MIB:.0f}..{max(samples) / MIB:.0f} MiB "
          f"(peak {peak / MIB:.0f}), after closing all sessions {after / MIB:.0f} MiB "
          f"({(after - before) / before:+.1%}; at most +{RSS_BAND:.0%}); {len(trims)} heap trims gave back "
          f"{sum(e.get('released_bytes', 0) for e in trims) / MIB:.0f} MiB")
    errors = [e for t in threads + warm_threads + [warm] for e in t.errors]
    assert not errors, "\n".join(errors[:30])
    assert not internal_logged, internal_logged[:5]
    assert not any(code in ("INTERNAL", "UNKNOWN") for _, code in counts)
    assert sum(n for (_, code), n in counts.items() if code == "OK") > 0.9 * calls
    assert {rpc for rpc, _ in counts} >= {"CreateSession", "IntegrateFrame", "IntegrateFrames", "QueryRegion",
                                          "ExportMap", "Segment", "StreamSegment", "SaveSession", "LoadSession",
                                          "CloseSession", "ListSessions", "GetModelInfo"}
    assert after <= (1 + RSS_BAND) * before, (
        f"RSS after closing all sessions {after / MIB:.0f} MiB vs {before / MIB:.0f} MiB before them")


# ---------------------------------------------------------------------------- the mechanism (fast)
needs_trim = pytest.mark.skipif(not heap.Trimmer().available, reason="no malloc_trim in this C library")


@needs_trim
def test_a_burst_of_trim_requests_trims_once_after_the_last():
    trimmer = heap.Trimmer(delay_s=0.3)
    for _ in range(5):
        trimmer.request()
        time.sleep(0.05)
    assert trimmer.trims == 0  # not while requests keep coming
    wait_for(lambda: trimmer.trims == 1, "one trim", timeout_s=10)
    time.sleep(0.6)
    assert trimmer.trims == 1


@needs_trim
def test_closing_a_session_trims_the_heap_and_creating_one_does_not(server_factory):
    server, port = server_factory()
    with MatmapClient(f"127.0.0.1:{port}") as client:
        sid = client.create_session(INTRINSICS)
        time.sleep(server.heap.delay_s + 0.5)
        assert server.heap.trims == 0
        client.close_session(sid)
        wait_for(lambda: server.heap.trims == 1, "a trim after the close", timeout_s=10)


def test_limit_arenas_leaves_an_explicit_environment_variable_and_zero_alone(monkeypatch):
    monkeypatch.setenv("MALLOC_ARENA_MAX", "4")
    assert heap.limit_arenas(1) is False
    monkeypatch.delenv("MALLOC_ARENA_MAX")
    assert heap.limit_arenas(0) is False
