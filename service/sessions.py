"""Mapping sessions: one `mapper.voxel_map.SemanticVoxelMap` per robot session.

* ids are 128-bit random (secrets.token_hex(16)) or client-chosen in the same format;
* every session has an owner (the client identity of its auth token) and ids live in the
  owner's namespace: another owner's id answers exactly as a free one (NOT_FOUND, and
  CreateSession with it succeeds in the caller's own namespace), so ids cannot be probed;
* per-client quota (`max_sessions_per_client`, keyed on the caller's quota key) and a memory
  reservation per session (its maximum size, `price(config)`, held in the server's
  MemoryLedger until it closes), both checked before the map is built;
* a per-session lock makes frames of one session integrate one at a time, in order;
* idle sessions older than `session_ttl_s` are snapshotted (if configured) and evicted;
* snapshots are `<snapshot_dir>/<snapshot_id>.map` (mapper.persistence.map_to_bytes) plus a
  `.json` side file (owner, config, counters, sha256), written atomically (tmp + rename);
* fleet mode (`fleet=FleetSettings`, service.handoff): sessions hold leases with fencing
  epochs on the shared folder, are written behind, and `get_or_load` takes over a session
  this replica does not hold (docs/fleet.md).
"""
from __future__ import annotations

import hashlib
import json
import logging
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
from google.protobuf import json_format

from matmap.v1 import mapping_pb2
from matmap.service import snapshots
from matmap.service.errors import (AlreadyExists, FailedPrecondition, InvalidArgument, NotFound, ResourceExhausted,
                                   Unavailable)
from matmap.service.idempotency import FrameLedger
from matmap.service.snapshots import SnapshotLimits
from matmap.service.validation import SESSION_ID_RE, frame_config, map_config

log = logging.getLogger(__name__)



def new_id() -> str:
    """128 random bits from the OS CSPRNG, as 32 lowercase hex digits."""
    return secrets.token_hex(16)


def _now_ns() -> int:
    return time.time_ns()


@dataclass
class Session:
    session_id: str
    owner: str
    config: mapping_pb2.SessionConfig
    pipeline: Any                       # mapper.frame_pipeline.FramePipeline: map, tracker, TSDF, counters
    created_ns: int = field(default_factory=_now_ns)
    last_used_ns: int = field(default_factory=_now_ns)
    lock: threading.Lock = field(default_factory=threading.Lock)
    closed: bool = False
    quota_key: str = ""                 # whose per-client session quota it counts against
    reserved_bytes: int = 0             # its memory reservation in the server's MemoryLedger
    ledger: FrameLedger = field(default_factory=FrameLedger)  # processed frame sequences (idempotency)
    last_snapshot: tuple = ()           # (snapshot id, bytes, sha256) of its latest save
    # fleet mode (service.handoff): the lease, its local validity, write-behind state
    lease: Any = None                   # service.lease.LeaseRecord this replica holds
    lease_folder: Optional[Path] = None
    lease_valid_until: float = float("inf")   # time.monotonic() after which frames are refused
    lease_renewed: float = 0.0
    record_lock: threading.Lock = field(default_factory=threading.Lock)
    guard: Optional[Callable[["Session"], None]] = None
    moved: bool = False                 # handed over / lease lost: calls get UNAVAILABLE (retry elsewhere)
    saved_frames: int = 0               # frames_received at the latest save
    saved_mono: float = field(default_factory=time.monotonic)
    auto_snapshot: str = ""             # latest write-behind snapshot, deleted when superseded

    # the pipeline owns the map and the frame counters; these read through to it
    voxel_map = property(lambda self: self.pipeline.voxel_map)      # mapper.voxel_map.SemanticVoxelMap
    intrinsics = property(lambda self: self.pipeline.intrinsics)    # of the depth image
    tracker = property(lambda self: self.pipeline.tracker)          # OdometryTracker when pose_source ODOMETRY
    tsdf = property(lambda self: self.pipeline.tsdf)                # DenseGeometry when enable_tsdf (not saved)
    frames_received = property(lambda self: self.pipeline.frames_received)
    frames_integrated = property(lambda self: self.pipeline.frames_integrated)
    last_keyframe_pose = property(lambda self: self.pipeline.last_keyframe_pose)

    def touch(self) -> None:
        self.last_used_ns = _now_ns()

    def check_open(self) -> None:
        """Right before a frame is fused (caller holds self.lock): closed is NOT_FOUND; moved to
        another replica, or a lapsed lease, is UNAVAILABLE so that the client retries there."""
        if self.moved:
            raise Unavailable(f"session_id {self.session_id}: moved to another replica; the frame was not fused; "
                              "retry (the balancer routes the retry to its new owner)")
        if self.closed:
            raise NotFound(f"session_id {self.session_id}: closed while this frame was processed")
        if self.guard is not None:
            self.guard(self)

    def stats(self) -> mapping_pb2.MapStatistics:
        """Map statistics (the mapper's stats() is O(1), so every response carries them whole)."""
        full = self.voxel_map.stats()
        return mapping_pb2.MapStatistics(voxels=int(full.voxels), blocks=int(full.blocks), bytes=int(full.bytes),
                                         frames_integrated=self.frames_integrated,
                                         frames_received=self.frames_received)

    def info(self) -> mapping_pb2.SessionInfo:
        return mapping_pb2.SessionInfo(session_id=self.session_id, config=self.config, stats=self.stats(),
                                       created_unix_ns=self.created_ns, last_used_unix_ns=self.last_used_ns)


class SessionManager:
    """All sessions of one server; thread-safe."""

    def __init__(self, class_names: list[str], *, max_sessions: int, session_ttl_s: float,
                 snapshot_dir: Path, snapshot_on_evict: bool = True,
                 on_change: Callable[[], None] | None = None, max_sessions_per_client: int | None = None,
                 memory: Any = None, price: Callable[[mapping_pb2.SessionConfig], int] | None = None,
                 snapshot_limits: SnapshotLimits | None = None, max_tsdf_blocks: int | None = None,
                 fleet: Any = None) -> None:
        self.class_names = list(class_names)
        self.max_tsdf_blocks = max_tsdf_blocks  # FrameConfig.max_tsdf_blocks of every session
        self.max_sessions = max_sessions
        self.max_sessions_per_client = max_sessions_per_client or max_sessions
        self.memory = memory                # service.budgets.MemoryLedger | None
        self.price = price or (lambda config: 0)
        self.session_ttl_s = session_ttl_s
        self.snapshot_dir = Path(snapshot_dir)
        self.snapshot_on_evict = snapshot_on_evict
        self._sessions: dict[tuple[str, str], Session] = {}   # (owner, session id) -> session
        self._lock = threading.Lock()
        self._on_change = on_change or (lambda: None)
        self.snapshot_limits = snapshot_limits or SnapshotLimits()
        self.shutdown_failures: dict[str, str] = {}   # snapshot_all: session id (or "manifest") -> why
        self.fleet = None                   # service.handoff.Fleet when replicas share snapshot_dir
        if fleet is not None:
            from matmap.service.handoff import Fleet
            self.fleet = Fleet(self, fleet)
            self.fleet.agent.start()

    def stop(self) -> None:
        """Stop the fleet agent (leases then expire unless snapshot_all released them)."""
        if self.fleet is not None:
            self.fleet.agent.stop()

    # ------------------------------------------------------------------ lifecycle
    def _build(self, config: mapping_pb2.SessionConfig, voxel_map: Any = None, **counters) -> Any:
        """The session's mapper.frame_pipeline.FramePipeline (map, tracker, TSDF) from its config;
        counters (frames_received, frames_integrated, last_keyframe_pose) when resumed."""
        from matmap.mapper.frame_pipeline import FramePipeline
        from matmap.mapper.geometry import Intrinsics
        k = config.intrinsics
        return FramePipeline.from_map_config(
            self.class_names, Intrinsics(k.width, k.height, k.fx, k.fy, k.cx, k.cy, k.skew), map_config(config),
            frame_config(config, self.max_tsdf_blocks), odometry=config.pose_source == mapping_pb2.POSE_SOURCE_ODOMETRY,
            tsdf=bool(config.enable_tsdf), voxel_map=voxel_map,
            initial_pose=counters.get("last_keyframe_pose"), **counters)

    def _insert(self, session: Session) -> Session:
        with self._lock:
            self._check_capacity_locked(session.owner, session.session_id, session.quota_key)
            self._sessions[(session.owner, session.session_id)] = session
        self._on_change()
        log.info("session created", extra={"fields": {"session": session.session_id, "owner": session.owner}})
        return session

    def _check_capacity_locked(self, owner: str, requested_id: str, quota_key: str) -> None:
        if requested_id and (owner, requested_id) in self._sessions:
            raise AlreadyExists(f"session_id {requested_id} is already in use")
        if len(self._sessions) >= self.max_sessions:
            raise ResourceExhausted(f"session limit reached ({self.max_sessions}, max_sessions, "
                                    "MATMAP_MAX_SESSIONS); close a session first")
        mine = sum(1 for s in self._sessions.values() if s.quota_key == quota_key)
        if mine >= self.max_sessions_per_client:
            raise ResourceExhausted(f"this client ({quota_key or owner}) already has {mine} open sessions "
                                    f"(max_sessions_per_client="
                                    f"{self.max_sessions_per_client}, MATMAP_MAX_SESSIONS_PER_CLIENT); "
                                    "close one first")

    def _check_capacity(self, owner: str, requested_id: str, quota_key: str = "") -> None:
        """Cheap early refusal before building a map (the insert re-checks under the lock)."""
        with self._lock:
            self._check_capacity_locked(owner, requested_id, quota_key)

    def _reserve(self, config: mapping_pb2.SessionConfig) -> int:
        """The session's memory reservation (RESOURCE_EXHAUSTED when the budget cannot hold it)."""
        cost = int(self.price(config))
        if self.memory is not None and cost:
            self.memory.reserve_session(cost)
        return cost

    def _unreserve(self, cost: int) -> None:
        if self.memory is not None and cost:
            self.memory.release_session(cost)

    def _admit(self, session_factory: Callable[[], Session], config: mapping_pb2.SessionConfig) -> Session:
        """Reserve memory, build the session, insert it; the reservation is returned on failure."""
        cost = self._reserve(config)
        try:
            session = session_factory()
            session.reserved_bytes = cost
            return self._insert(session)
        except BaseException:
            self._unreserve(cost)
            raise

    def create(self, config: mapping_pb2.SessionConfig, owner: str, requested_id: str = "", *,
               quota_key: str = "") -> Session:
        """`config` must already be validated (service.validation.session_config)."""
        self._check_capacity(owner, requested_id, quota_key)
        session_id = requested_id or new_id()
        claimed = self.fleet.claim_new(session_id, owner) if self.fleet is not None else None

        def build() -> Session:
            session = Session(session_id, owner, config, self._build(config), quota_key=quota_key)
            self._attach_lease(session, claimed)
            return session
        try:
            session = self._admit(build, config)
        except BaseException:
            if claimed is not None:
                self.fleet.release(self.fleet.store.folder(session_id, owner), claimed[0])
            raise
        if self.fleet is not None:  # its config on the shared folder at once: any replica can resume it
            try:
                with session.lock:
                    self._save_locked(session, auto=True)
            except BaseException:
                self.close(session.session_id, owner)
                raise
        return session

    def _attach_lease(self, session: Session, claimed: Optional[tuple]) -> None:
        if claimed is None:
            return
        session.lease, session.lease_valid_until = claimed
        session.lease_renewed = time.monotonic()
        session.lease_folder = self.fleet.store.folder(session.session_id, session.owner)
        session.guard = self.fleet.guard
        session.saved_frames = session.frames_received

    def get_or_load(self, session_id: str, owner: str, *, quota_key: str = "") -> Session:
        """The session; in fleet mode one this replica does not hold is taken over from the
        shared folder first (its latest snapshot, same id and counters; service.handoff)."""
        try:
            session = self.get(session_id, owner)
        except NotFound:
            if self.fleet is None:
                raise
        else:
            if self.fleet is None or time.monotonic() <= session.lease_valid_until:
                return session
            with session.lock:
                if not session.closed and self.fleet.keep_or_drop(session):
                    return session
        with self.fleet.takeover_lock(owner, session_id):
            try:  # a concurrent call of the same session may have loaded it meanwhile
                return self.get(session_id, owner)
            except NotFound:
                pass
            return self._take_over(session_id, owner, quota_key, explicit=False)

    def _take_over(self, session_id: str, owner: str, quota_key: str, *, explicit: bool) -> Session:
        record, valid_until, snapshot_id = self.fleet.take_over(session_id, owner, explicit=explicit)
        folder = self.fleet.store.folder(session_id, owner)
        try:
            session = self._load_snapshot(snapshot_id, owner, session_id, quota_key,
                                          claimed=(record, valid_until), via_pointer=True)
        except BaseException:
            self.fleet.release(folder, record)  # claimable again at once; the snapshot stays
            raise
        log.info("session taken over", extra={"fields": {"session": session_id, "epoch": record.epoch,
                                                         "snapshot": snapshot_id,
                                                         "frames_received": session.frames_received}})
        return session

    def held(self) -> list[Session]:
        with self._lock:
            return list(self._sessions.values())

    def drop(self, session: Session, why: str) -> None:
        """Forget a session another replica now owns (caller holds session.lock); nothing is written."""
        if session.closed:
            return
        session.moved = session.closed = True
        with self._lock:
            if self._sessions.get((session.owner, session.session_id)) is session:
                self._sessions.pop((session.owner, session.session_id))
        self._unreserve(session.reserved_bytes)
        self._on_change()
        log.info("session dropped", extra={"fields": {"session": session.session_id, "why": why,
                                                      "epoch": session.lease.epoch if session.lease else 0}})

    def hand_off(self, session: Session) -> None:
        """Another replica asked for this session: save what is unsaved, release, drop."""
        with session.lock:
            if session.closed:
                return
            if session.frames_received != session.saved_frames or not session.lease.snapshot_id:
                self._save_locked(session, auto=True)
            self.fleet.release_session(session)
            self.drop(session, "handed over")

    def get(self, session_id: str, owner: str) -> Session:
        with self._lock:
            session = self._sessions.get((owner, session_id))
        if session is None:
            raise NotFound(f"session_id {session_id}: no such session")
        session.touch()
        return session

    def list(self, owner: str) -> list[Session]:
        with self._lock:
            return sorted((s for s in self._sessions.values() if s.owner == owner), key=lambda s: s.created_ns)

    def close(self, session_id: str, owner: str, *, save: bool = False) -> str:
        """Removes the session (after its in-flight work); returns the snapshot id if saved."""
        session = self.get(session_id, owner)
        with session.lock:
            snapshot = self._save_locked(session) if save else ""
            session.closed = True
            if self.fleet is not None:
                self.fleet.release_session(session, closed=True)
        with self._lock:
            self._sessions.pop((owner, session_id), None)
        self._unreserve(session.reserved_bytes)
        self._on_change()
        log.info("session closed", extra={"fields": {"session": session_id, "snapshot": snapshot}})
        return snapshot

    def count(self) -> int:
        with self._lock:
            return len(self._sessions)

    def total_voxels(self) -> int:
        with self._lock:
            sessions = list(self._sessions.values())
        return sum(len(s.voxel_map) for s in sessions)

    # ------------------------------------------------------------------ snapshots
    def save(self, session: Session) -> tuple[str, int, str]:
        with session.lock:
            snapshot_id = self._save_locked(session)
            _, size, sha = session.last_snapshot
        return snapshot_id, size, sha

    def _save_locked(self, session: Session, *, auto: bool = False) -> str:
        """Caller holds session.lock. In fleet mode the snapshot carries the lease epoch and is
        recorded only while that epoch is the highest (service.handoff.Fleet.commit); auto
        (write-behind) snapshots replace the previous auto one."""
        return self._write_snapshot(session, self._capture(session, auto), locked=True)

    def save_behind(self, session: Session) -> str:
        """Write-behind (fleet agent): the map is serialized under the session lock, then written
        outside it, so the session's frames wait only for the copy, not for the disk."""
        with session.lock:
            if session.closed:
                return ""
            captured = self._capture(session, auto=True)
        return self._write_snapshot(session, captured, locked=False)

    def _capture(self, session: Session, auto: bool) -> dict:
        """Everything a snapshot holds, taken at one instant (caller holds session.lock)."""
        if session.moved:
            raise Unavailable(f"session_id {session.session_id}: moved to another replica; retry")
        from matmap.mapper.persistence import map_to_bytes
        snapshot_id = new_id()
        data = map_to_bytes(session.voxel_map)
        sha = hashlib.sha256(data).hexdigest()
        meta = {
            "snapshot_id": snapshot_id, "session_id": session.session_id, "owner": session.owner,
            "config": json_format.MessageToDict(session.config), "frames_integrated": session.frames_integrated,
            "frames_received": session.frames_received, "saved_unix_ns": _now_ns(), "bytes": len(data),
            "sha256": sha, "classes": self.class_names,
            "last_pose": None if session.last_keyframe_pose is None else session.last_keyframe_pose.reshape(-1).tolist(),
            "ledger": session.ledger.to_json(),   # retries after a resume are still recognised
        }
        if session.lease is not None:
            meta.update(epoch=session.lease.epoch, writer=session.lease.holder, auto=auto)
        return {"id": snapshot_id, "data": data, "sha": sha, "meta": meta, "auto": auto,
                "frames": session.frames_received}

    def _write_snapshot(self, session: Session, cap: dict, *, locked: bool) -> str:
        snapshot_id, data = cap["id"], cap["data"]
        snapshots.make_dirs(self.snapshot_dir)
        _atomic_write(self.snapshot_dir / f"{snapshot_id}.map", data)
        _atomic_write(self.snapshot_dir / f"{snapshot_id}.json", json.dumps(cap["meta"], indent=1).encode())
        pointer: dict = {"snapshot_id": snapshot_id}

        def recorded() -> None:  # under the record lock (fleet) so concurrent saves keep order
            session.last_snapshot = (snapshot_id, len(data), cap["sha"])
            session.saved_frames, session.saved_mono = cap["frames"], time.monotonic()
            if cap["auto"] and session.lease is not None:
                previous, session.auto_snapshot = session.auto_snapshot, snapshot_id
                if previous:
                    self._delete_snapshot(previous)
        if session.lease is not None:
            from matmap.service.handoff import LeaseLost, StaleSave
            pointer["epoch"] = session.lease.epoch
            try:  # the fence: refused unless our epoch is the highest
                self.fleet.commit(session, snapshot_id, cap["frames"], recorded)
            except StaleSave:  # a newer save of this session was recorded meanwhile
                self._delete_snapshot(snapshot_id)
                return session.last_snapshot[0]
            except LeaseLost:
                self._delete_snapshot(snapshot_id)
                if locked:
                    self.drop(session, "lease lost (write refused)")
                else:
                    with session.lock:
                        self.drop(session, "lease lost (write refused)")
                raise
        else:
            recorded()
        # Written last: the pointer only ever names a complete snapshot.
        latest = self._latest_path(session.session_id, session.owner)
        snapshots.make_dirs(latest.parent)
        _atomic_write(latest, json.dumps(pointer).encode())
        log.info("session saved", extra={"fields": {"session": session.session_id, "snapshot": snapshot_id,
                                                    "bytes": len(data), "epoch": cap["meta"].get("epoch", 0)}})
        return snapshot_id

    def _delete_snapshot(self, snapshot_id: str) -> None:
        for suffix in (".json", ".map"):
            try:
                (self.snapshot_dir / f"{snapshot_id}{suffix}").unlink(missing_ok=True)
            except OSError as exc:
                log.warning("superseded snapshot not deleted", extra={"fields": {"snapshot": snapshot_id,
                                                                                 "error": str(exc)}})

    def _latest_path(self, session_id: str, owner: str) -> Path:
        """Per owner (session ids are per owner): <snapshot_dir>/latest/<sha256(owner)[:32]>/<id>.json."""
        owner_dir = hashlib.sha256(owner.encode()).hexdigest()[:32]
        return self.snapshot_dir / "latest" / owner_dir / f"{session_id}.json"

    def latest_snapshot(self, session_id: str, owner: str) -> str:
        """Id of the newest snapshot of the owner's session id (NOT_FOUND when it was never saved)."""
        return snapshots.read_pointer(self._latest_path(session_id, owner), session_id)  # an id, never a path

    def load(self, snapshot_id: str, owner: str, requested_id: str = "", *, quota_key: str = "") -> Session:
        """A new session from a snapshot of the same owner (others get NOT_FOUND). With no
        snapshot_id, the latest snapshot of requested_id (resume after a pod moved)."""
        # Snapshots are untrusted input (service.snapshots): ids only, sizes before reading,
        # every field checked against the data and this server's limits.
        via_pointer = not snapshot_id
        if via_pointer and not requested_id:
            raise InvalidArgument("snapshot_id", "is required unless session_id names a saved session")
        if self.fleet is None:
            if via_pointer:
                snapshot_id = self.latest_snapshot(requested_id, owner)
            return self._load_snapshot(snapshot_id, owner, requested_id, quota_key, via_pointer=via_pointer)
        self._check_capacity(owner, requested_id, quota_key)
        if via_pointer:  # resume by id: take the session over (from its lease records, or its pointer)
            with self.fleet.takeover_lock(owner, requested_id):
                self._check_capacity(owner, requested_id, quota_key)
                return self._take_over(requested_id, owner, quota_key, explicit=True)
        session_id = requested_id or new_id()
        claimed = self.fleet.claim_new(session_id, owner)
        try:
            session = self._load_snapshot(snapshot_id, owner, session_id, quota_key, claimed=claimed, via_pointer=False)
        except BaseException:
            self.fleet.release(self.fleet.store.folder(session_id, owner), claimed[0])
            raise
        with session.lock:  # recorded under its new id, so any replica can resume it
            self._save_locked(session, auto=True)
        return session

    def _load_snapshot(self, snapshot_id: str, owner: str, requested_id: str, quota_key: str, *,
                       via_pointer: bool, claimed: Optional[tuple] = None) -> Session:
        meta_path = self.snapshot_dir / f"{snapshot_id}.json"
        map_path = self.snapshot_dir / f"{snapshot_id}.map"
        meta = snapshots.read_meta(meta_path, snapshot_id)
        if meta["owner"] != owner:
            raise NotFound(f"snapshot_id {snapshot_id}: no such snapshot")
        if via_pointer and meta["session_id"] != requested_id:
            raise FailedPrecondition(f"session_id {requested_id}: its snapshot pointer names snapshot {snapshot_id} "
                                     f"of another session; refused")
        if meta["classes"] != self.class_names:
            raise FailedPrecondition(f"snapshot_id {snapshot_id}: saved with other classes than this model's")
        limits = self.snapshot_limits
        config = snapshots.session_config(meta, snapshot_id, self.class_names, limits)
        try:
            ledger = FrameLedger.from_json(meta.get("ledger"))
        except ValueError as exc:
            raise FailedPrecondition(f"snapshot_id {snapshot_id}: metadata {exc}") from None
        self._check_capacity(owner, requested_id, quota_key)
        cost = self._reserve(config)  # the session's maximum size, before its map is read
        try:
            data = snapshots.read_map_bytes(map_path, meta, snapshot_id, limits)
            from matmap.mapper.persistence import SnapshotError, map_from_bytes
            try:
                voxel_map = map_from_bytes(data, max_voxels=int(config.max_voxels) or None)
            except SnapshotError as exc:
                raise FailedPrecondition(f"snapshot_id {snapshot_id}: {exc}") from exc
            del data
            snapshots.check_map_matches(voxel_map, config, snapshot_id, self.class_names)
            last_pose = None if meta.get("last_pose") is None else np.asarray(meta["last_pose"], np.float64).reshape(4, 4)
            # Odometry resumes from the last integrated pose, so new frames land in the same frame.
            pipeline = self._build(config, voxel_map, frames_integrated=int(meta.get("frames_integrated", 0)),
                                   frames_received=int(meta.get("frames_received", 0)), last_keyframe_pose=last_pose)
            session = Session(requested_id or new_id(), owner, config, pipeline, quota_key=quota_key, ledger=ledger,
                              reserved_bytes=cost)
            self._attach_lease(session, claimed)
            if claimed is not None and meta.get("auto") is True and meta.get("epoch", 0) < claimed[0].epoch:
                session.auto_snapshot = snapshot_id  # the previous holder's write-behind: ours replaces it
            return self._insert(session)
        except BaseException:
            self._unreserve(cost)
            raise

    # ------------------------------------------------------------------ housekeeping
    def evict_idle(self, now_ns: int | None = None) -> list[str]:
        """Snapshot (if configured) and drop sessions idle longer than the TTL; busy ones stay."""
        now_ns = now_ns if now_ns is not None else _now_ns()
        limit_ns = int(self.session_ttl_s * 1e9)
        with self._lock:
            idle = [s for s in self._sessions.values() if now_ns - s.last_used_ns > limit_ns]
        evicted = []
        for session in idle:
            if not session.lock.acquire(blocking=False):
                continue  # in use right now: not idle
            try:
                if now_ns - session.last_used_ns <= limit_ns:
                    continue
                snapshot = ""
                if self.snapshot_on_evict:
                    try:
                        snapshot = self._save_locked(session, auto=self.fleet is not None)
                    except Exception as exc:  # noqa: BLE001 - never drop a map that is not saved
                        log.error("snapshot on eviction failed: the idle session stays in memory (retried at the "
                                  "next sweep)", extra={"fields": {"session": session.session_id, "error": str(exc)}})
                        continue
                session.closed = True
                if self.fleet is not None:  # any replica may resume it at its next call
                    self.fleet.release_session(session)
                with self._lock:
                    self._sessions.pop((session.owner, session.session_id), None)
                self._unreserve(session.reserved_bytes)
                evicted.append(session.session_id)
                log.info("session evicted (idle)", extra={"fields": {"session": session.session_id,
                                                                     "snapshot": snapshot}})
            finally:
                session.lock.release()
        if evicted:
            self._on_change()
        return evicted

    def snapshot_all(self) -> dict[str, str]:
        """Shutdown: snapshot every session; returns session_id -> snapshot_id (also written to
        `<snapshot_dir>/shutdown-<unix_ns>.json` so an operator can find them). Never raises:
        what could not be saved is in `shutdown_failures` (session id or "manifest" -> why).
        Fleet mode: the agent stops first, then each lease is released after its save."""
        self.stop()
        with self._lock:
            sessions = list(self._sessions.values())
        saved: dict[str, str] = {}
        self.shutdown_failures = {}  # never raises: the drain must go on and the process exit
        for session in sessions:
            try:
                with session.lock:
                    if session.moved:
                        continue  # handed over during the drain notice: its new owner has it
                    saved[session.session_id] = self._save_locked(session)
                    if self.fleet is not None:
                        self.fleet.release_session(session)
            except Exception as exc:  # noqa: BLE001 - recorded; the server exits non-zero
                self.shutdown_failures[session.session_id] = str(exc)
                log.error("snapshot at shutdown failed: this session's map is lost",
                          extra={"fields": {"session": session.session_id, "error": str(exc)}})
        if saved:
            manifest = {"saved_unix_ns": _now_ns(),
                        "sessions": [{"session_id": sid, "owner": s.owner, "snapshot_id": saved[sid]}
                                     for s in sessions if (sid := s.session_id) in saved]}
            try:
                _atomic_write(self.snapshot_dir / f"shutdown-{_now_ns()}.json", json.dumps(manifest, indent=1).encode())
            except Exception as exc:  # noqa: BLE001 - the snapshots exist; only the index of them is missing
                self.shutdown_failures["manifest"] = str(exc)
                log.error("shutdown manifest not written (the snapshots were; resume_session still finds them)",
                          extra={"fields": {"error": str(exc)}})
        return saved

    def clean_temp_files(self, older_than_s: float = snapshots.STALE_TMP_S) -> list[Path]:
        """Remove temp files of saves a crash interrupted (start-up, sweeper)."""
        return snapshots.clean_temp_files(self.snapshot_dir, older_than_s)


def _atomic_write(path: Path, data: bytes) -> None:
    """service.snapshots.write_atomic: storage failures become FAILED_PRECONDITION / UNAVAILABLE."""
    snapshots.write_atomic(path, data)


def valid_requested_id(value: str, field: str = "session_id") -> str:
    """'' (server draws one) or a 128-bit hex id."""
    if value and not SESSION_ID_RE.match(value):
        raise InvalidArgument(field, "must be empty or 32 lowercase hex digits (a 128-bit id)")
    return value
