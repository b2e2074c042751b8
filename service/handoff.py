"""Fleet mode: sessions move between replicas that share one snapshot folder, without the client.

Why: behind a consistent-hash balancer a session's calls go to whichever replica the ring
names *now*; after a restart, crash or scale-up that is often a replica that does not hold
it. With `fleet` on, that replica takes the session over itself (service.lease has the
ownership rules):

* **miss** (`Fleet.take_over`): read the session's lease; if its holder released it or its
  lease expired, claim the next epoch and load the newest snapshot (same id, counters, frame
  ledger); if a live replica holds it, ask it to hand over (`handoff.json`) and wait up to
  `handoff_wait_s`, else UNAVAILABLE (the client retries);
* **holder** (`Agent`, one thread every `fleet_poll_s`): renews its leases, hands a session
  over when asked (save, release, drop its copy), drops a session whose lease it lost (a
  higher epoch exists) without writing, and writes each session behind: after
  `write_behind_frames` frames or `write_behind_s` seconds with unsaved frames;
* **fence**: every snapshot is recorded in the writer's lease record only while its epoch is
  the highest; a refused write deletes its files and drops the session (UNAVAILABLE);
* **frame path** (`guard`, under the session lock, before fusing): a lease past its local
  validity refuses the frame (UNAVAILABLE) and drops the session; a session `2 x
  write_behind_frames` behind is saved inline, which bounds what a crash can lose.
"""
from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

from matmap.service import lease as leases
from matmap.service.errors import FailedPrecondition, NotFound, Unavailable

if TYPE_CHECKING:
    from matmap.service.sessions import Session, SessionManager

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FleetSettings:
    replica: str
    lease_ttl_s: float = 10.0
    handoff_wait_s: float = 5.0
    poll_s: float = 0.25
    write_behind_frames: int = 8
    write_behind_s: float = 2.0

    @classmethod
    def from_settings(cls, settings: Any) -> Optional["FleetSettings"]:
        if not getattr(settings, "fleet", False):
            return None
        return cls(replica=settings.replica_id or leases.replica_id(), lease_ttl_s=settings.lease_ttl_s,
                   handoff_wait_s=settings.handoff_wait_s, poll_s=settings.fleet_poll_s,
                   write_behind_frames=settings.write_behind_frames, write_behind_s=settings.write_behind_s)

    @property
    def hard_cap_frames(self) -> int:
        """Unsaved frames at which the frame path saves inline (the crash-loss bound)."""
        return 2 * self.write_behind_frames


class Fleet:
    """The lease side of one SessionManager."""

    def __init__(self, manager: "SessionManager", settings: FleetSettings) -> None:
        self.manager = manager
        self.settings = settings
        self.store = leases.LeaseStore(manager.snapshot_dir)
        self.me = settings.replica
        self._takeover_locks: dict[tuple[str, str], threading.Lock] = {}
        self._locks_lock = threading.Lock()
        self.agent = Agent(self)

    # ----------------------------------------------------------------------- claiming
    def takeover_lock(self, owner: str, session_id: str) -> threading.Lock:
        with self._locks_lock:
            return self._takeover_locks.setdefault((owner, session_id), threading.Lock())

    def claim_new(self, session_id: str, owner: str) -> tuple[leases.LeaseRecord, float]:
        """CreateSession / LoadSession into an id: claim its next epoch. ALREADY_EXISTS while the
        id names a session of the fleet that was not closed (held, or released with its snapshot:
        any call of it resumes it; a new empty session must not replace it silently)."""
        from matmap.service.errors import AlreadyExists
        folder = self.store.folder(session_id, owner)
        for _ in range(8):
            top = self.store.top(folder)
            if top is not None and not top.closed:
                raise AlreadyExists(f"session_id {session_id} is already in use (epoch {top.epoch}, replica "
                                    f"{top.holder}{', released' if top.released else ''}); its calls resume it, "
                                    "CloseSession frees the id")
            claimed = self._claim(folder, (top.epoch if top else 0) + 1, "")
            if claimed is not None:
                return claimed
        raise Unavailable(f"session_id {session_id}: lease contended; retry")

    def _claim(self, folder: Path, epoch: int, snapshot_id: str) -> Optional[tuple[leases.LeaseRecord, float]]:
        start = time.monotonic()
        record = leases.LeaseRecord(epoch, self.me, time.time_ns() + int(self.settings.lease_ttl_s * 1e9),
                                    snapshot_id=snapshot_id)
        if not self.store.claim(folder, record):
            return None
        log.info("lease claimed", extra={"fields": {"lease": folder.name, "epoch": epoch, "replica": self.me}})
        return record, start + leases.valid_for_s(self.settings.lease_ttl_s)

    def take_over(self, session_id: str, owner: str, *, explicit: bool = False
                  ) -> tuple[leases.LeaseRecord, float, str]:
        """Claim a session this replica does not hold: (lease, valid until, snapshot id to load).
        explicit: LoadSession asked for it (a closed session may be resumed)."""
        folder = self.store.folder(session_id, owner)
        deadline = time.monotonic() + self.settings.handoff_wait_s
        asked = -1
        while True:
            records = self.store.records(folder)
            top = records[-1] if records else None
            if top is None:
                if not explicit:
                    raise NotFound(f"session_id {session_id}: no such session")
                try:  # saved before leases existed (or by a server without fleet mode): its pointer
                    snapshot_id = self.manager.latest_snapshot(session_id, owner)
                except NotFound:
                    raise NotFound(f"session_id {session_id}: no snapshot of this session") from None
            else:
                if top.closed and not explicit:
                    raise NotFound(f"session_id {session_id}: no such session (closed)")
                snapshot_id = leases.latest_snapshot(records)
            if leases.claimable(top, time.time_ns(), self.me):
                claimed = self._claim(folder, (top.epoch if top else 0) + 1, snapshot_id)
                if claimed is None:
                    continue  # another replica won this epoch: look again
                self.store.clear_handoff(folder)
                if not snapshot_id:
                    self.release(folder, claimed[0], closed=bool(top and top.closed))
                    raise NotFound(f"session_id {session_id}: no snapshot of this session")
                return claimed[0], claimed[1], snapshot_id
            if asked != top.epoch:
                self.store.request_handoff(folder, self.me, top.epoch)
                asked = top.epoch
            if time.monotonic() > deadline:
                raise Unavailable(f"session_id {session_id} is held by replica {top.holder} (epoch {top.epoch}), "
                                  f"which did not hand it over within {self.settings.handoff_wait_s} s "
                                  "(handoff_wait_s); retry")
            time.sleep(min(0.05, self.settings.poll_s))

    # ----------------------------------------------------------------------- holding
    def commit(self, session: "Session", snapshot_id: str, frames: int, recorded=lambda: None) -> None:
        """Record a written snapshot (taken at `frames` frames) in the session's lease, only while
        its epoch is the highest (else LeaseLost: the caller deletes the files and drops the
        session) and only if no newer save was recorded meanwhile (else StaleSave)."""
        with session.record_lock:
            epochs, _ = self.store.epochs(session.lease_folder)
            highest = epochs[-1] if epochs else 0
            if not leases.may_write(session.lease.epoch, highest):
                raise LeaseLost(session, highest)
            if frames < session.saved_frames or session.closed:  # newer save, or released meanwhile
                raise StaleSave(snapshot_id)
            self._write_record(session, snapshot_id=snapshot_id)
            recorded()

    def renew(self, session: "Session") -> None:
        with session.record_lock:
            self._write_record(session)

    def _write_record(self, session: "Session", **changes) -> None:
        start = time.monotonic()
        record = leases.renewed(session.lease, time.time_ns(), self.settings.lease_ttl_s, **changes)
        self.store.write(session.lease_folder, record)
        session.lease = record
        session.lease_renewed = start
        session.lease_valid_until = start + leases.valid_for_s(self.settings.lease_ttl_s)

    def release(self, folder: Path, record: leases.LeaseRecord, *, closed: bool = False) -> None:
        """Let go of a lease (others may claim at once); never raises (expiry is the fallback)."""
        try:
            epochs, _ = self.store.epochs(folder)
            if epochs and epochs[-1] != record.epoch:
                return  # already superseded: our record is history
            self.store.write(folder, leases.LeaseRecord(record.epoch, record.holder, record.expires_unix_ns,
                                                        released=True, closed=closed,
                                                        snapshot_id=record.snapshot_id))
        except Exception as exc:  # noqa: BLE001 - the lease expires on its own
            log.warning("lease not released (it expires)", extra={"fields": {"lease": folder.name,
                                                                          "error": str(exc)}})

    def release_session(self, session: "Session", *, closed: bool = False) -> None:
        if session.lease is None:
            return
        with session.record_lock:
            self.release(session.lease_folder, session.lease, closed=closed)
            session.lease = leases.LeaseRecord(session.lease.epoch, session.lease.holder,
                                               session.lease.expires_unix_ns, released=True, closed=closed,
                                               snapshot_id=session.lease.snapshot_id)

    def reclaim(self, session: "Session") -> bool:
        """A lease that lapsed here (renewals late: a stall, slow storage) and that nobody took
        over: claim the next epoch for the copy in memory, which is then the newest state (no
        other replica can have held the session since: its epoch would be the highest). False
        when another replica claimed first: the copy must be dropped."""
        with session.record_lock:
            epochs, _ = self.store.epochs(session.lease_folder)
            if not epochs or epochs[-1] != session.lease.epoch:
                return False
            claimed = self._claim(session.lease_folder, session.lease.epoch + 1, session.lease.snapshot_id)
            if claimed is None:
                return False
            session.lease, session.lease_valid_until = claimed
            session.lease_renewed = time.monotonic()
        log.warning("lease lapsed and re-claimed", extra={"fields": {"session": session.session_id,
                                                                     "epoch": session.lease.epoch}})
        return True

    def keep_or_drop(self, session: "Session") -> bool:
        """Caller holds session.lock and saw the lease lapsed: re-claim it, or drop the copy."""
        try:
            if self.reclaim(session):
                return True
        except Exception as exc:  # noqa: BLE001 - storage trouble: the copy cannot be kept safely
            log.warning("lease re-claim failed", extra={"fields": {"session": session.session_id,
                                                                   "error": str(exc)}})
        self.manager.drop(session, "lease lapsed")
        return False

    def guard(self, session: "Session") -> None:
        """Before a frame is fused (caller holds session.lock)."""
        if time.monotonic() > session.lease_valid_until and not self.keep_or_drop(session):
            raise Unavailable(f"session_id {session.session_id}: this replica's lease lapsed (storage slow or "
                              "unreachable); the frame was not fused; retry")
        if session.frames_received - session.saved_frames >= self.settings.hard_cap_frames:
            self.manager._save_locked(session, auto=True)

    def due(self, session: "Session", now_mono: float) -> bool:
        unsaved = session.frames_received - session.saved_frames
        if unsaved <= 0:
            return False
        return unsaved >= self.settings.write_behind_frames or \
            now_mono - session.saved_mono >= self.settings.write_behind_s

    def handoff_epoch(self, folder: Path) -> int:
        from matmap.service import snapshots
        try:  # bounded, no symlinks (service.snapshots): the volume is not trusted
            data = snapshots._read(folder / leases.HANDOFF_NAME, leases.MAX_RECORD_BYTES, "handoff request")
            return int(json.loads(data).get("epoch", -1))
        except Exception:  # noqa: BLE001 - a bad request is no request
            return -1


class LeaseLost(Unavailable):
    def __init__(self, session: "Session", highest: int) -> None:
        super().__init__(f"session_id {session.session_id}: replica lost its lease (epoch {session.lease.epoch}, "
                         f"epoch {highest} is newer); not written; retry (another replica holds it)")


class StaleSave(Exception):
    """A write-behind snapshot finished after a newer save of the same session was recorded."""


class Agent:
    """The holder's background loop: renew, hand over, fence, write behind."""

    def __init__(self, fleet: Fleet) -> None:
        self.fleet = fleet
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self.saves = 0            # write-behind saves done (tests, docs)
        self.save_seconds = 0.0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="matmap-fleet", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(10)

    def _run(self) -> None:
        while not self._stop.wait(self.fleet.settings.poll_s):
            for session in self.fleet.manager.held():
                if self._stop.is_set():
                    return
                try:
                    self.tend(session)
                except Exception as exc:  # noqa: BLE001 - one session's storage trouble must not stop the loop
                    log.warning("fleet upkeep failed", extra={"fields": {"session": session.session_id,
                                                                         "error": str(exc)}})

    def tend(self, session: "Session") -> None:
        fleet, manager = self.fleet, self.fleet.manager
        if session.closed or session.lease is None:
            return
        epochs, handoff = fleet.store.epochs(session.lease_folder)
        if not epochs or epochs[-1] != session.lease.epoch:
            with session.lock:
                manager.drop(session, f"lease lost to epoch {epochs[-1] if epochs else 0}")
            return
        if handoff:
            if fleet.handoff_epoch(session.lease_folder) == session.lease.epoch:
                manager.hand_off(session)
                return
            fleet.store.clear_handoff(session.lease_folder)  # a request for an older epoch
        now = time.monotonic()
        if now > session.lease_valid_until:
            with session.lock:
                if session.closed or not fleet.keep_or_drop(session):
                    return
            now = time.monotonic()
        if fleet.due(session, now):
            t0 = time.perf_counter()
            if manager.save_behind(session):
                self.saves += 1
            self.save_seconds += time.perf_counter() - t0
        elif now - session.lease_renewed >= fleet.settings.lease_ttl_s / 3:
            fleet.renew(session)


__all__ = ["FleetSettings", "Fleet", "Agent", "LeaseLost", "FailedPrecondition"]
