"""Session leases on the shared snapshot folder: one writer per session, fenced by an epoch.

Why a file per epoch: the snapshot folder is the only thing replicas share (a ReadWriteMany
volume), and the one compare-and-swap every POSIX file system (NFS included) gives is
"create this name if it does not exist" (`link()` of a finished temp file). So ownership of a
session is the file `leases/<owner hash>/<session id>/<epoch:016d>.json`:

* **claim** epoch e+1 = link a complete record to that name; exactly one replica can win it,
  and only when epoch e is released (handed over, drained, evicted) or expired;
* the record holds the holder (replica id), its expiry (wall clock, renewed by the holder),
  whether it was released / the session closed, and the newest snapshot written under it;
* the **holder** is the only writer of its own record (renewals, snapshot ids); a record of a
  lower epoch is history: a stale holder may still rewrite it, but every reader takes the
  highest epoch, so a stale owner can never replace a newer snapshot;
* a holder stops accepting work a safety margin *before* its record expires
  (`valid_for_s`), so a claimant who waits for expiry never overlaps with it, given clock
  skew below that margin (docs/fleet.md states the assumption and the failure cases).

A handoff request is `handoff.json` in the same folder: a replica that got a call for a
session another live replica holds asks it to save and release (service.handoff does both
sides). The rules are pure functions of records and times so they are tested by value
(tests/fleet/test_lease.py).
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import socket
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Optional

from matmap.service import snapshots
from matmap.service.errors import FailedPrecondition

RECORD_RE = re.compile(r"^(\d{16})\.json$")
HANDOFF_NAME = "handoff.json"
MAX_RECORD_BYTES = 4096
SAFETY_FRACTION = 0.25          # a holder stops this fraction of the TTL before its record expires


def replica_id() -> str:
    """hostname-pid-random: unique per process, readable in the records."""
    return f"{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(3)}"


@dataclass(frozen=True)
class LeaseRecord:
    epoch: int
    holder: str
    expires_unix_ns: int
    released: bool = False      # the holder let go (handoff, drain, idle eviction): claimable now
    closed: bool = False        # CloseSession: the session is gone, a miss is NOT_FOUND
    snapshot_id: str = ""       # newest snapshot written under this epoch (or inherited at claim)

    def to_bytes(self) -> bytes:
        return json.dumps(asdict(self)).encode()

    @classmethod
    def from_bytes(cls, data: bytes, epoch: int) -> "LeaseRecord":
        try:
            raw = json.loads(data)
            record = cls(epoch=int(raw["epoch"]), holder=str(raw["holder"]),
                         expires_unix_ns=int(raw["expires_unix_ns"]), released=bool(raw.get("released", False)),
                         closed=bool(raw.get("closed", False)), snapshot_id=str(raw.get("snapshot_id", "")))
        except (ValueError, KeyError, TypeError, RecursionError) as exc:
            raise FailedPrecondition(f"lease record of epoch {epoch} is malformed ({exc})") from None
        if record.epoch != epoch:
            raise FailedPrecondition(f"lease record {epoch:016d}.json says epoch {record.epoch}; refused")
        if record.snapshot_id and not snapshots.SNAPSHOT_ID_RE.match(record.snapshot_id):
            raise FailedPrecondition(f"lease record of epoch {epoch} names {record.snapshot_id[:80]!r}, "
                                     "not a snapshot id")
        return record


# ------------------------------------------------------------------------------ the rules
def claimable(top: Optional[LeaseRecord], now_unix_ns: int, me: str) -> bool:
    """May `me` claim the next epoch? Free, released, expired, or a record of its own (a
    replica that dropped a lapsed lease and holds nothing)."""
    if top is None:
        return True
    return top.released or top.expires_unix_ns < now_unix_ns or top.holder == me


def may_write(my_epoch: int, highest_epoch: int) -> bool:
    """A snapshot may be recorded only by the holder of the highest epoch."""
    return my_epoch == highest_epoch


def valid_for_s(ttl_s: float) -> float:
    """How long after starting a renewal the holder trusts its lease (before others may claim)."""
    return ttl_s * (1.0 - SAFETY_FRACTION)


def latest_snapshot(records: list[LeaseRecord]) -> str:
    """The newest snapshot of the session: that of the highest epoch that names one."""
    for record in sorted(records, key=lambda r: -r.epoch):
        if record.snapshot_id:
            return record.snapshot_id
    return ""


class LeaseStore:
    """The lease folder of one snapshot directory."""

    def __init__(self, snapshot_dir: Path) -> None:
        self.root = Path(snapshot_dir) / "leases"

    def folder(self, session_id: str, owner: str) -> Path:
        owner_dir = hashlib.sha256(owner.encode()).hexdigest()[:32]
        return self.root / owner_dir / session_id

    def epochs(self, folder: Path) -> tuple[list[int], bool]:
        """(claimed epochs ascending, handoff requested?) from one listdir."""
        try:
            names = os.listdir(folder)
        except FileNotFoundError:
            return [], False
        except OSError as exc:
            raise snapshots.storage_error(exc, "lease") from exc
        epochs = sorted(int(m.group(1)) for name in names if (m := RECORD_RE.match(name)))
        return epochs, HANDOFF_NAME in names

    def read(self, folder: Path, epoch: int) -> LeaseRecord:
        data = snapshots._read(folder / f"{epoch:016d}.json", MAX_RECORD_BYTES, f"lease epoch {epoch}")
        return LeaseRecord.from_bytes(data, epoch)

    def top(self, folder: Path) -> Optional[LeaseRecord]:
        epochs, _ = self.epochs(folder)
        return self.read(folder, epochs[-1]) if epochs else None

    def records(self, folder: Path, last: int = 4) -> list[LeaseRecord]:
        """The newest `last` records (older ones only matter when newer ones name no snapshot)."""
        epochs, _ = self.epochs(folder)
        return [self.read(folder, e) for e in epochs[-last:]]

    def claim(self, folder: Path, record: LeaseRecord) -> bool:
        """Create the record's epoch file; False when another replica created it first."""
        snapshots.make_dirs(folder, "lease")
        path = folder / f"{record.epoch:016d}.json"
        tmp = folder / f".{path.name}.{secrets.token_hex(4)}.tmp"
        try:
            snapshots._write_file(tmp, record.to_bytes())
            try:
                os.link(tmp, path)  # atomic create-if-absent, also on NFS
            except FileExistsError:
                return False
            snapshots._fsync_dir(folder)
            return True
        except OSError as exc:
            raise snapshots.storage_error(exc, "lease claim") from exc
        finally:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass

    def write(self, folder: Path, record: LeaseRecord) -> None:
        """The holder rewrites its own record (renewal, snapshot id, release)."""
        snapshots.write_atomic(folder / f"{record.epoch:016d}.json", record.to_bytes(), "lease")

    def request_handoff(self, folder: Path, requester: str, epoch: int) -> None:
        snapshots.make_dirs(folder, "handoff request")
        snapshots.write_atomic(folder / HANDOFF_NAME,
                               json.dumps({"requester": requester, "epoch": epoch}).encode(), "handoff request")

    def clear_handoff(self, folder: Path) -> None:
        try:
            (folder / HANDOFF_NAME).unlink(missing_ok=True)
        except OSError:
            pass


def renewed(record: LeaseRecord, now_unix_ns: int, ttl_s: float, **changes) -> LeaseRecord:
    return replace(record, expires_unix_ns=now_unix_ns + int(ttl_s * 1e9), **changes)
