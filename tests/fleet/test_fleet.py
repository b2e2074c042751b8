"""The one-machine fleet (issue 17): 3 `matmap serve` replicas in fleet mode behind HAProxy
(consistent hash on x-matmap-session, HTTP/2 to the replicas, /readyz health checks), one
shared snapshot folder, 6 robots streaming frames through HAProxy whose only fault handling
is retrying UNAVAILABLE (MatmapClient.integrate_frame(retries=...)).

* rolling restart (SIGTERM each replica in turn): 0 sessions lost, 0 acknowledged frames
  lost, every robot's map equals a single server's map of the same frames;
* SIGKILL of one replica: its sessions continue elsewhere; frames lost <= the write-behind
  bound (2 x write_behind_frames);
* scale 3 -> 4: moved sessions continue, no NOT_FOUND reaches a robot, 0 frames lost, and
  no (session, epoch) was ever written by two replicas.
"""
from __future__ import annotations

import secrets
import signal
import sys
import threading
import time
from pathlib import Path

import grpc
import pytest

SERVICE_TESTS = Path(__file__).resolve().parents[1] / "service"
if str(SERVICE_TESTS) not in sys.path:
    sys.path.insert(0, str(SERVICE_TESTS))

from svc_fixtures import tiny_model_dir  # noqa: E402,F401 (fixture)
from svc_helpers import INTRINSICS, make_settings, start_server, translation, wall_frame  # noqa: E402

from matmap.devkit.fleet import Fleet, haproxy_binary  # noqa: E402

from matmap.client import MatmapClient  # noqa: E402

pytestmark = pytest.mark.skipif(haproxy_binary() is None,
                                reason="haproxy is not installed (Debian package haproxy; `make sysdeps` installs it)")

ROBOTS = 6
WRITE_BEHIND_FRAMES = 4
LOSS_BOUND = 2 * WRITE_BEHIND_FRAMES       # docs/fleet.md: what a crash may lose per session
FLEET_ENV = {"MATMAP_INTRA_OP_THREADS": "1", "MATMAP_LEASE_TTL_S": "3", "MATMAP_FLEET_POLL_S": "0.1",
             "MATMAP_HANDOFF_WAIT_S": "4", "MATMAP_WRITE_BEHIND_FRAMES": str(WRITE_BEHIND_FRAMES),
             "MATMAP_WRITE_BEHIND_S": "1", "MATMAP_STREAM_WINDOW": "1"}
SERVE_ARGS = ["--working-width", "64", "--working-height", "48", "--drain-notice-s", "1", "--drain-grace-s", "10"]


def robot_frame(robot: int, i: int):
    rgb, depth = wall_frame((robot + i // 3) % 4 + 1)
    return rgb, depth, translation(0.02 * (i % 5), 0.01 * robot, 0.0)


class Robot(threading.Thread):
    """Streams frames of one session until told to stop; retries UNAVAILABLE, nothing else."""

    def __init__(self, index: int, target: str, session_id: str, stop: threading.Event, pause_s: float = 0.03):
        super().__init__(name=f"robot-{index}", daemon=True)
        self.index, self.target, self.sid, self.stop_event, self.pause_s = index, target, session_id, stop, pause_s
        self.acked: list[int] = []
        self.latency_s: list[float] = []   # per acknowledged frame, retries included
        self.errors: list[tuple] = []
        self.last = None
        self.created = threading.Event()

    def run(self) -> None:
        with MatmapClient(self.target, timeout_s=30) as client:
            for attempt in range(40):
                try:
                    client.create_session(INTRINSICS, voxel_size_m=0.05, session_id=self.sid)
                    break
                except grpc.RpcError as exc:
                    if exc.code() == grpc.StatusCode.ALREADY_EXISTS and attempt:
                        break  # an earlier attempt got through
                    if exc.code() != grpc.StatusCode.UNAVAILABLE:
                        self.errors.append((exc.code(), exc.details()))
                        return
                    time.sleep(0.2)
            self.created.set()
            i = 0
            while not self.stop_event.is_set():
                rgb, depth, pose = robot_frame(self.index, i)
                t0 = time.perf_counter()
                try:
                    self.last = client.integrate_frame(self.sid, rgb, depth, camera_to_world=pose, retries=40)
                except grpc.RpcError as exc:
                    self.errors.append((exc.code(), exc.details()))
                    return
                self.latency_s.append(time.perf_counter() - t0)
                self.acked.append(i)
                i += 1
                time.sleep(self.pause_s)


def voxels(client, sid: str) -> list[tuple]:
    answer = client.query_box(sid, [-3, -3, -1], [3, 3, 4], return_voxels=True)
    return sorted((round(v.center.x, 4), round(v.center.y, 4), round(v.center.z, 4), v.label, v.observations)
                  for v in answer.voxels)


def run_robots(fleet: Fleet, session_ids: list[str], action, min_frames: int = 12) -> list[Robot]:
    stop = threading.Event()
    robots = [Robot(i, fleet.target, sid, stop) for i, sid in enumerate(session_ids)]
    for robot in robots:
        robot.start()
    for robot in robots:
        assert robot.created.wait(60), robot.errors
    try:
        action(robots)
        deadline = time.monotonic() + 60
        while any(len(r.acked) < min_frames for r in robots if r.is_alive()) and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        stop.set()
        for robot in robots:
            robot.join(120)
    return robots


def holder(fleet: Fleet, sid: str) -> str:
    """Replica name (r1..) holding the session now, from its newest lease record."""
    (folder,) = (fleet.snapshot_dir / "leases").glob(f"*/{sid}")
    top = max(folder.glob("[0-9]*.json"))
    import json
    return json.loads(top.read_text())["holder"].split(".")[0]


def report(name: str, fleet: Fleet, robots: list[Robot], **extra) -> None:
    """Measured numbers of a phase (docs/fleet.md quotes them; run with -s to see)."""
    import json
    import numpy as np
    ms = np.asarray([t for r in robots for t in r.latency_s]) * 1e3
    takeovers = sum(1 for r in fleet.replicas for e in r.log if e.get("msg") == "session taken over")
    print(json.dumps({"phase": name, "frames_acked": sum(len(r.acked) for r in robots),
                      "p50_ms": round(float(np.percentile(ms, 50)), 1), "p99_ms": round(float(np.percentile(ms, 99)), 1),
                      "max_ms": round(float(ms.max()), 1), "takeovers_so_far": takeovers, **extra}))


def close_all(fleet: Fleet, robots: list[Robot]) -> None:
    with MatmapClient(fleet.target, timeout_s=30) as client:
        for robot in robots:
            client.close_session(robot.sid)


@pytest.fixture(scope="module")
def fleet(tiny_model_dir, tmp_path_factory):
    with Fleet(tmp_path_factory.mktemp("fleet"), tiny_model_dir, replicas=3, slots=4, env=FLEET_ENV,
               serve_args=SERVE_ARGS) as running:
        yield running
        logs = [e for r in running.replicas for e in r.log]
    internal = [e for e in logs if e.get("code") == "INTERNAL" or e.get("msg") == "unhandled error"]
    assert not internal, [e for e in logs if e.get("level") in ("ERROR", "CRITICAL")][:3]


@pytest.fixture(scope="module")
def reference(tiny_model_dir, tmp_path_factory):
    """One plain server (no fleet): the map each robot's frames give on a single replica."""
    server, port = start_server(make_settings(tiny_model_dir, tmp_path_factory.mktemp("single")))
    assert server.wait_ready(240)
    with MatmapClient(f"127.0.0.1:{port}", timeout_s=30) as client:
        def single_map(robot: Robot) -> list[tuple]:
            sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
            for i in robot.acked:
                client.integrate_frame(sid, *robot_frame(robot.index, i)[:2],
                                       camera_to_world=robot_frame(robot.index, i)[2])
            try:
                return voxels(client, sid)
            finally:
                client.close_session(sid)
        yield single_map
    server.stop()


def check_exact(fleet: Fleet, robots: list[Robot], reference) -> None:
    with MatmapClient(fleet.target, timeout_s=60) as client:
        for robot in robots:
            assert not robot.errors, (robot.index, robot.errors)
            assert robot.last.stats.frames_received == len(robot.acked)     # 0 acknowledged frames lost
            fleet_map = voxels(client, robot.sid)
            single = reference(robot)
            assert len(fleet_map) == len(single) and fleet_map == single, robot.index


def test_rolling_restart_loses_no_session_and_no_frame(fleet, reference):
    def restart_each(robots):
        time.sleep(1.0)
        for replica in fleet.replicas[:3]:
            assert fleet.stop_replica(replica, signal.SIGTERM) == 0   # drained and snapshotted
            fleet.start_replica(replica)
            fleet.wait_in_pool(replica)
            time.sleep(0.5)

    robots = run_robots(fleet, [secrets.token_hex(16) for _ in range(ROBOTS)], restart_each)
    report("rolling_restart", fleet, robots)
    check_exact(fleet, robots, reference)
    assert sum(len(r.acked) for r in robots) >= ROBOTS * 12
    close_all(fleet, robots)


def test_sigkill_loses_at_most_the_write_behind_window(fleet):
    sids = [secrets.token_hex(16) for _ in range(ROBOTS)]
    killed = {}

    def kill_busiest(robots):
        time.sleep(1.5)
        held = [holder(fleet, r.sid) for r in robots]
        victim = max(("r1", "r2", "r3"), key=held.count)
        killed["name"], killed["robots"] = victim, [r.index for r, h in zip(robots, held) if h == victim]
        replica = next(r for r in fleet.replicas if r.name == victim)
        fleet.stop_replica(replica, signal.SIGKILL)
        time.sleep(5.0)                      # its sessions continue elsewhere meanwhile
        fleet.start_replica(replica)
        fleet.wait_in_pool(replica)

    robots = run_robots(fleet, sids, kill_busiest, min_frames=20)
    assert killed["robots"], "no session was on the killed replica"
    report("sigkill", fleet, robots, killed_sessions=len(killed["robots"]),
           lost=[len(r.acked) - r.last.stats.frames_received for r in robots])
    for robot in robots:
        assert not robot.errors, (robot.index, robot.errors)
        lost = len(robot.acked) - robot.last.stats.frames_received
        assert 0 <= lost <= LOSS_BOUND, (robot.index, lost)
        if robot.index not in killed["robots"]:
            assert lost == 0, robot.index
    close_all(fleet, robots)


def test_scale_up_moves_sessions_without_not_found_or_two_writers(fleet, reference):
    r4 = fleet.replicas[3]
    # which ids will hash to r4 once it is up: probe with throwaway sessions, then take it down
    fleet.start_replica(r4)
    fleet.wait_in_pool(r4)
    to_r4, others = [], []
    with MatmapClient(fleet.target, timeout_s=30) as client:
        while len(to_r4) < 3 or len(others) < ROBOTS - 3:
            sid = secrets.token_hex(16)
            client.create_session(INTRINSICS, voxel_size_m=0.05, session_id=sid)
            (to_r4 if holder(fleet, sid) == "r4" else others).append(sid)
            client.close_session(sid)
    assert fleet.stop_replica(r4, signal.SIGTERM) == 0
    sids = to_r4[:3] + others[:ROBOTS - 3]

    def scale_up(robots):
        time.sleep(1.0)
        assert all(holder(fleet, r.sid) != "r4" for r in robots)
        fleet.start_replica(r4)
        fleet.wait_in_pool(r4)
        time.sleep(1.0)

    robots = run_robots(fleet, sids, scale_up)
    report("scale_up", fleet, robots, epochs_on_disk=len(fleet.writers_per_epoch()),
           saves_logged=sum(1 for r in fleet.replicas for e in r.log if e.get("msg") == "session saved"),
           epochs_logged=len(fleet.logged_writers()))
    assert [holder(fleet, sid) for sid in sids[:3]] == ["r4"] * 3       # they did move
    check_exact(fleet, robots, reference)                               # no NOT_FOUND, 0 frames lost
    two_writers = {key: w for key, w in fleet.writers_per_epoch().items() if len(w) > 1}
    assert not two_writers                               # from the epochs in the surviving snapshots/records
    logged = fleet.logged_writers()                      # and from every save any replica ever recorded
    assert logged and not {key: w for key, w in logged.items() if len(w) > 1}
    assert {sid for sid, _ in logged} >= set(sids)
    close_all(fleet, robots)
