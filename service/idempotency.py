"""Idempotent frames: a retried (session, Frame.sequence) is fused once.

Why: a robot whose IntegrateFrame timed out (or whose stream broke, or whose pod was drained)
cannot know whether the frame reached the map. It resends the frame with the same non-zero
`Frame.sequence`; the server answers the first result again with `duplicate = true` instead
of fusing the frame twice. `sequence = 0` means "no idempotency" (older clients): every call
fuses.

Rules (docs/service.md): sequences are per session and must be unique, and increasing; the
ledger keeps the WINDOW highest processed sequences with their responses and a fingerprint of
the request (frame + pose + segment options), so

- a sequence in the window with the same fingerprint -> the stored response, duplicate=true;
- a sequence in the window with another fingerprint -> ALREADY_EXISTS (a client reused a
  number for a different frame, e.g. a counter that restarted: refused, never silently dropped);
- a sequence at or below one that left the window -> FAILED_PRECONDITION (it may have been
  fused already; it is not fused again);
- anything else is new.

"Processed" includes frames not integrated (non-keyframe, tracking lost): re-tracking a frame
would move the odometry. Refused or cancelled frames are not recorded, so their retry runs.
The ledger is saved with the session's snapshot (`to_json`), so a retry after LoadSession on
another pod is still recognised.
"""
from __future__ import annotations

import base64
import hashlib
import struct
import zlib
from typing import Optional

from matmap.v1 import mapping_pb2
from matmap.service.errors import AlreadyExists, FailedPrecondition

WINDOW = 256  # frames remembered per session (~250 B each)


def fingerprint(request: mapping_pb2.IntegrateFrameRequest) -> str:
    """What makes two requests "the same frame": both images (size, encoding, scale, length and
    CRC-32 of the pixel bytes), timestamp, sequence, pose and segment options (return_labels may
    differ between a call and its retry). CRC-32, not a cryptographic hash, over the megabytes:
    ~1 ms for a 540x960 RGB-D frame instead of ~7 (it catches a reused sequence; a client forging
    a collision could only hurt its own session)."""
    digest = hashlib.blake2b(digest_size=16)
    frame = request.frame
    for image in (frame.color, frame.depth):
        data = image.data
        digest.update(struct.pack("<IIid QI", image.width, image.height, image.encoding, image.depth_scale,
                                  len(data), zlib.crc32(data)))
    digest.update(struct.pack("<qQ", frame.timestamp_ns, frame.sequence))
    for part in (request.camera_to_world, request.segment_options):
        digest.update(part.SerializeToString(deterministic=True))
        digest.update(b"\x00")
    return digest.hexdigest()


class FrameLedger:
    """The processed sequences of one session (caller holds the session lock)."""

    def __init__(self, window: int = WINDOW) -> None:
        self.window = int(window)
        self._entries: dict[int, tuple[str, bytes]] = {}  # sequence -> (fingerprint, response bytes)
        self.max_evicted = 0                                 # highest sequence that left the window

    def __len__(self) -> int:
        return len(self._entries)

    def lookup(self, sequence: int, digest: str, field: str) -> Optional[mapping_pb2.IntegrateFrameResponse]:
        """The stored answer of an already processed sequence (duplicate=true), None for a new
        one; AlreadyExists / FailedPrecondition as in the module docstring."""
        if sequence == 0:
            return None
        entry = self._entries.get(sequence)
        if entry is not None:
            if entry[0] != digest:
                raise AlreadyExists(f"{field}: sequence {sequence} was already used for a different frame in this "
                                    "session; sequences must be unique per session (0 = no idempotency)")
            response = mapping_pb2.IntegrateFrameResponse.FromString(entry[1])
            response.duplicate = True
            return response
        if sequence <= self.max_evicted:
            raise FailedPrecondition(f"{field}: sequence {sequence} is at or below {self.max_evicted}, which left "
                                     f"this session's window of the {self.window} newest frames; it may have been "
                                     "fused already, so it is not fused again (sequences must increase; "
                                     "0 = no idempotency)")
        return None

    def record(self, sequence: int, digest: str, response: mapping_pb2.IntegrateFrameResponse) -> None:
        """Remember a processed frame's answer (without its label map)."""
        if sequence == 0:
            return
        stored = mapping_pb2.IntegrateFrameResponse()
        stored.CopyFrom(response)
        stored.ClearField("labels")
        self._entries[sequence] = (digest, stored.SerializeToString())
        while len(self._entries) > self.window:
            oldest = min(self._entries)
            del self._entries[oldest]
            self.max_evicted = max(self.max_evicted, oldest)

    # ------------------------------------------------------------------ snapshots
    def to_json(self) -> dict:
        return {"window": self.window, "max_evicted": self.max_evicted,
                "frames": [[seq, digest, base64.b64encode(data).decode()]
                           for seq, (digest, data) in sorted(self._entries.items())]}

    @classmethod
    def from_json(cls, data) -> "FrameLedger":
        """The ledger of a snapshot's metadata (untrusted: ValueError when malformed)."""
        ledger = cls()
        if data is None:
            return ledger
        if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
            raise ValueError("frame ledger must be an object with a 'frames' list")
        max_evicted = data.get("max_evicted", 0)
        if not isinstance(max_evicted, int) or max_evicted < 0:
            raise ValueError(f"frame ledger max_evicted must be an integer >= 0, got {max_evicted!r}")
        if len(data["frames"]) > ledger.window:
            raise ValueError(f"frame ledger holds {len(data['frames'])} frames, more than the window {ledger.window}")
        ledger.max_evicted = max_evicted
        for item in data["frames"]:
            if not (isinstance(item, list) and len(item) == 3 and isinstance(item[0], int) and item[0] > 0
                    and isinstance(item[1], str) and isinstance(item[2], str)):
                raise ValueError(f"frame ledger entry must be [sequence > 0, fingerprint, response], got {item!r:.80}")
            try:
                raw = base64.b64decode(item[2], validate=True)
                mapping_pb2.IntegrateFrameResponse.FromString(raw)
            except Exception as exc:  # binascii.Error, protobuf DecodeError
                raise ValueError(f"frame ledger entry {item[0]}: undecodable response ({type(exc).__name__})") from None
            ledger._entries[item[0]] = (item[1], raw)
        return ledger
