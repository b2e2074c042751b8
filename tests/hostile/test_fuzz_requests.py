"""Property-based fuzzing of every request message against a real server (issue 13).

A server with the tiny model (tests/service/svc_tiny_model.py) on a loopback port, bearer
tokens on (two tenants, robot-a and robot-b, each with a pool of live sessions: plain, TSDF
+ keyframes, odometry, TSDF with nothing fused; a pool session a fuzzed call closes is made
again). Hypothesis draws structurally valid requests of EVERY RPC of both
services (Segmentation: Segment, StreamSegment, GetModelInfo; Mapping: CreateSession,
IntegrateFrame, IntegrateFrames, QueryRegion, ExportMap, SaveSession, LoadSession,
CloseSession, ListSessions) with hostile field values mixed with valid ones
(tests/hostile/fuzz_strategies.py), sends each one, and asserts:

- every status is one a client can act on (ALLOWED), never INTERNAL or UNKNOWN;
- another tenant's live session id never works (answers as a free id does), and ListSessions
  never shows another tenant's sessions;
- afterwards: grpc.health SERVING (all services), the server counted 0 INTERNAL, and a
  normal Segment + CreateSession + IntegrateFrame + QueryRegion still work.

FUZZ_REQUESTS (>= 10,000, the acceptance criterion) is split over the RPCs by SHARES; each
hypothesis example sends one call (a stream counts once; its messages are counted apart).
Generation is derandomized (the same requests every run of the same source tree, so CI is
reproducible; hypothesis also draws constants it finds in the code); set
MATMAP_FUZZ_RANDOM=1 for fresh ones and MATMAP_FUZZ_REQUESTS=N to scale the run. The
per-RPC table of requests and status codes is printed at the end (`pytest -s`).
MATMAP_FUZZ_SURVEY=1 records every disallowed status instead of stopping at the first (to
survey a new code path; it also prints the answers grouped by message and the slowest calls);
the final test still fails if any was seen. Snapshots go to tmpfs (/dev/shm) where there is
one. What it found is pinned in test_fuzz_findings.py.
"""
from __future__ import annotations

import hashlib
import logging
import math
import os
import shutil
import tempfile
import time
import traceback
from collections import Counter, defaultdict
from pathlib import Path

import grpc
import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

import fuzz_strategies as fz
from hostile_helpers import INTRINSICS, health, translation, wall_frame  # noqa: F401 (puts tests/service on the path)
from seam_helpers import internal_failures
from svc_helpers import make_settings, start_server
from svc_tiny_model import build_model_dir

from matmap.v1 import mapping_pb2, mapping_pb2_grpc, segmentation_pb2, segmentation_pb2_grpc
from matmap.client import MatmapClient, intrinsics_message

SC = grpc.StatusCode
FUZZ_REQUESTS = int(os.environ.get("MATMAP_FUZZ_REQUESTS", "10000"))
RANDOM = os.environ.get("MATMAP_FUZZ_RANDOM", "") not in ("", "0")
SURVEY = os.environ.get("MATMAP_FUZZ_SURVEY", "") not in ("", "0")
# share of FUZZ_REQUESTS per RPC (percent): the costly, many-field calls get more
SHARES = {"Segment": 13, "StreamSegment": 7, "GetModelInfo": 4, "CreateSession": 10, "IntegrateFrame": 16,
          "IntegrateFrames": 7, "QueryRegion": 14, "ExportMap": 7, "SaveSession": 5, "LoadSession": 6,
          "CloseSession": 7, "ListSessions": 4}
assert sum(SHARES.values()) == 100
EXAMPLES = {rpc: math.ceil(FUZZ_REQUESTS * share / 100) for rpc, share in SHARES.items()}
# what a client can act on; INTERNAL (a bug), UNKNOWN (an exception outside the seam),
# DEADLINE_EXCEEDED (a call slower than CALL_TIMEOUT_S), UNAVAILABLE, CANCELLED are failures
ALLOWED = frozenset({SC.OK, SC.INVALID_ARGUMENT, SC.NOT_FOUND, SC.ALREADY_EXISTS, SC.FAILED_PRECONDITION,
                     SC.OUT_OF_RANGE, SC.RESOURCE_EXHAUSTED, SC.UNAUTHENTICATED})
CALL_TIMEOUT_S = 60.0
TOKENS = {"fuzz-token-a": "robot-a", "fuzz-token-b": "robot-b"}
TENANT_TOKEN = {"a": "fuzz-token-a", "b": "fuzz-token-b"}
# the live sessions each tenant keeps; all but tsdf_empty get one wall frame when made
POOL = ("plain", "tsdf", "odometry", "tsdf_empty")


def fuzz_settings(rpc: str):
    return settings(max_examples=EXAMPLES[rpc], deadline=None, database=None, derandomize=not RANDOM,
                    suppress_health_check=list(HealthCheck), phases=[Phase.explicit, Phase.generate, Phase.shrink],
                    print_blob=True)


def _short(request) -> str:
    """A request for a failure message: image bytes cut to their length."""
    from google.protobuf import text_format
    clone = type(request)()
    clone.CopyFrom(request)
    for image in _images(clone):
        if len(image.data) > 32:
            image.data = image.data[:16] + f"...<{len(image.data)} bytes>".encode()
    return text_format.MessageToString(clone, as_one_line=True)[:3000]


def _images(request):
    if isinstance(request, segmentation_pb2.SegmentRequest):
        return [request.image]
    if isinstance(request, mapping_pb2.IntegrateFrameRequest):
        return [request.frame.color, request.frame.depth]
    return []


def _reason(details: str) -> str:
    """A status message without its numbers and ids (to group the survey's answers)."""
    import re
    return re.sub(r"[0-9a-f]{32}|-?[0-9][0-9.e+-]*|'[^']*'", "#", details)[:110]


def _printable(value: str) -> bool:
    return all(0x20 <= ord(c) < 0x7F for c in value)


class _Tracebacks(logging.Handler):
    """The server's "unhandled error" log records (in-process server), for failure reports."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.texts: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.exc_info:
            self.texts.append("".join(traceback.format_exception(*record.exc_info))[-3000:])


class Harness:
    """Sends fuzzed requests, resolves id references, keeps each tenant's session pool, counts."""

    def __init__(self, server, port: int) -> None:
        self.server, self.port = server, port
        options = [("grpc.max_receive_message_length", 128 << 20), ("grpc.max_send_message_length", 128 << 20)]
        self.channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=options)
        self.seg = segmentation_pb2_grpc.SegmentationStub(self.channel)
        self.map = mapping_pb2_grpc.MappingStub(self.channel)
        self.live: dict[str, dict[str, str]] = {"a": {}, "b": {}}
        self.closed: list[str] = []
        self.snapshots: dict[str, list[str]] = {"a": [], "b": []}
        self.codes: dict[str, Counter] = defaultdict(Counter)
        self.messages: Counter = Counter()
        self.failures: list[str] = []
        self.ran: set[str] = set()
        self.seconds: Counter = Counter()
        self.reasons: Counter = Counter()   # (rpc, code, message pattern), with MATMAP_FUZZ_SURVEY
        self.slowest: dict[str, list] = defaultdict(list)   # the 3 slowest calls per RPC, with MATMAP_FUZZ_SURVEY
        self._fresh = 0
        self.tracebacks = _Tracebacks()
        logging.getLogger("matmap").addHandler(self.tracebacks)
        for tenant in ("a", "b"):
            for kind in POOL:
                self._replace(tenant, kind)

    # ------------------------------------------------------------------ pool
    def _auth(self, tenant: str) -> list[tuple[str, str]]:
        return [("authorization", f"Bearer {TENANT_TOKEN[tenant]}")]

    def _replace(self, tenant: str, kind: str) -> None:
        """A fresh pool session (not counted as a fuzz request), with one frame fused."""
        sid = hashlib.md5(f"pool-{tenant}-{kind}-{self._fresh}".encode()).hexdigest()
        self._fresh += 1
        source = mapping_pb2.POSE_SOURCE_ODOMETRY if kind == "odometry" else mapping_pb2.POSE_SOURCE_CLIENT
        config = mapping_pb2.SessionConfig(intrinsics=intrinsics_message(INTRINSICS), voxel_size_m=0.05,
                                           max_voxels=20_000, enable_tsdf=kind.startswith("tsdf"),
                                           keyframes_only=kind == "tsdf", pose_source=source)
        md = self._auth(tenant) + [("x-matmap-session", sid)]
        self.map.CreateSession(mapping_pb2.CreateSessionRequest(config=config, session_id=sid), metadata=md,
                               timeout=CALL_TIMEOUT_S)
        if kind != "tsdf_empty":
            rgb, depth = wall_frame(3 + len(self.live[tenant]))
            frame = MatmapClient.frame_request(sid, rgb, depth,
                                               camera_to_world=translation() if kind != "odometry" else None)
            self.map.IntegrateFrame(frame, metadata=md, timeout=CALL_TIMEOUT_S)
        self.live[tenant][kind] = sid

    def _forget(self, tenant: str, sid: str) -> None:
        """`sid` of `tenant` was closed by a fuzzed call: replace it if it was a pool session."""
        self.closed.append(sid)
        for kind, live in list(self.live[tenant].items()):
            if live == sid:
                self._replace(tenant, kind)

    def close_transient(self, tenant: str, sid: str) -> None:
        """A session a fuzzed CreateSession / LoadSession made: closed at once (quota, memory)."""
        md = self._auth(tenant) + [("x-matmap-session", sid)]
        self.map.CloseSession(mapping_pb2.CloseSessionRequest(session_id=sid), metadata=md, timeout=CALL_TIMEOUT_S)
        self.closed.append(sid)

    # ------------------------------------------------------------------ references
    @staticmethod
    def tenant(md: fz.Metadata) -> str:
        """The tenant whose ids 'own' means (tenant a for calls without a valid token)."""
        return md.caller if md.caller in ("a", "b") else "a"

    def session_id(self, ref: tuple, md: fz.Metadata) -> str:
        kind, value = ref
        tenant = self.tenant(md)
        if kind in ("own", "other"):
            pool = list(self.live[tenant if kind == "own" else ("b" if tenant == "a" else "a")].values())
            return pool[value % len(pool)]
        if kind == "closed":
            return self.closed[value % len(self.closed)] if self.closed else "f" * 32
        if kind == "fresh":
            self._fresh += 1
            return hashlib.md5(f"fresh-{self._fresh}".encode()).hexdigest()
        return value

    def snapshot_id(self, ref: tuple, md: fz.Metadata) -> str:
        kind, value = ref
        tenant = self.tenant(md)
        if kind in ("own_snapshot", "other_snapshot"):
            saved = self.snapshots[tenant if kind == "own_snapshot" else ("b" if tenant == "a" else "a")]
            return saved[value % len(saved)] if saved else "e" * 32
        return value

    def names_other_tenant(self, ref: tuple, md: fz.Metadata) -> bool:
        return ref[0] == "other" and md.caller in ("a", "b")

    def metadata(self, md: fz.Metadata, session_id: str | None) -> list[tuple[str, str]]:
        out = []
        if md.caller in ("a", "b"):
            out += self._auth(md.caller)
        elif md.caller == "bad":
            out.append(("authorization", "Bearer not-a-token"))
        elif md.caller == "bad_scheme":
            out.append(("authorization", f"Basic {TENANT_TOKEN['a']}"))
        if md.header == "match" and session_id and _printable(session_id):
            out.append(("x-matmap-session", session_id))
        elif md.header == "other":
            out.append(("x-matmap-session", hashlib.md5((session_id or "").encode()).hexdigest()))
        elif md.header == "garbage":
            out.append(("x-matmap-session", "not a session id; DROP TABLE"))
        return out

    # ------------------------------------------------------------------ sending
    def send(self, rpc: str, call, request_for_report) -> tuple[grpc.StatusCode, str, object]:
        self.ran.add(rpc)
        t0 = time.perf_counter()
        try:
            result, code, details = call(), SC.OK, ""
        except grpc.RpcError as exc:
            result, code, details = None, exc.code(), exc.details() or ""
        elapsed = time.perf_counter() - t0
        self.seconds[rpc] += elapsed
        self.codes[rpc][code] += 1
        if SURVEY:
            self.reasons[(rpc, code.name, _reason(details))] += 1
            slowest = self.slowest[rpc]
            if len(slowest) < 3 or elapsed > slowest[0][0]:
                slowest.append((elapsed, f"{code.name} {details[:100]} | {request_for_report()[:400]}"))
                slowest.sort(key=lambda item: item[0])
                del slowest[:-3]
        if code not in ALLOWED:
            server_log = self.tracebacks.texts[-1] if self.tracebacks.texts else "(no traceback logged)"
            report = f"{rpc} answered {code.name}: {details}\n  request: {request_for_report()}\n  server: {server_log}"
            self.failures.append(report)
            if not SURVEY:
                raise AssertionError(report)
        return code, details, result

    def expect_refused(self, rpc: str, code: grpc.StatusCode, details: str, what: str) -> None:
        """Another tenant's live id must answer as a free one: never OK."""
        if code == SC.OK:
            report = f"{rpc} with another tenant's live session id succeeded ({what})"
            self.failures.append(report)
            if not SURVEY:
                raise AssertionError(report)

    def table(self) -> str:
        codes = sorted({c.name for counter in self.codes.values() for c in counter})
        lines = [f"{'rpc':16} {'requests':>8} {'msgs':>6} {'s':>6}  " + " ".join(f"{c:>19}" for c in codes)]
        for rpc in SHARES:
            counter = self.codes.get(rpc, Counter())
            lines.append(f"{rpc:16} {sum(counter.values()):8d} {self.messages.get(rpc, 0):6d} "
                         f"{self.seconds.get(rpc, 0.0):6.1f}  " +
                         " ".join(f"{counter.get(getattr(SC, c), 0):19d}" for c in codes))
        total = sum(sum(c.values()) for c in self.codes.values())
        lines.append(f"{'total':16} {total:8d}")
        return "\n".join(lines)

    @property
    def total(self) -> int:
        return sum(sum(c.values()) for c in self.codes.values())


@pytest.fixture(scope="module")
def snapshot_dir(tmp_path_factory):
    """On tmpfs where there is one: saves fsync, and ~1,000 fuzzed saves / closes with save on
    a slow disk took ~50 ms each (durability is tests/hostile/test_faults.py's subject)."""
    shm = Path("/dev/shm")
    if shm.is_dir() and os.access(shm, os.W_OK):
        folder = Path(tempfile.mkdtemp(prefix="matmap-fuzz-", dir=shm))
        yield folder
        shutil.rmtree(folder, ignore_errors=True)
    else:
        yield tmp_path_factory.mktemp("fuzz_snapshots")


@pytest.fixture(scope="module")
def harness(tmp_path_factory, snapshot_dir):
    model_dir = build_model_dir(tmp_path_factory.mktemp("tiny_model"))
    settings_ = make_settings(model_dir, snapshot_dir, auth_tokens=TOKENS, max_tsdf_blocks=256)
    server, port = start_server(settings_)
    assert server.wait_ready(120), server.state.load_error
    h = Harness(server, port)
    t0 = time.perf_counter()
    yield h
    print(f"\n[fuzz] {h.total} requests in {time.perf_counter() - t0:.0f} s "
          f"({'random' if RANDOM else 'derandomized'}), statuses per RPC:\n{h.table()}")
    if SURVEY:
        print("\n".join(f"{n:6d} {rpc} {code} {reason}" for (rpc, code, reason), n in sorted(h.reasons.items())))
        print("\n".join(f"[slow] {rpc} {s:.2f} s {what}" for rpc, calls in h.slowest.items() for s, what in calls))
    logging.getLogger("matmap").removeHandler(h.tracebacks)
    h.channel.close()
    server.stop()


# ---------------------------------------------------------------------------- Segmentation
@fuzz_settings("Segment")
@given(md=fz.metadata(), recipe=fz.any_segment_recipe())
def test_fuzz_segment(harness, md, recipe):
    request = fz.build_segment(recipe)
    harness.send("Segment", lambda: harness.seg.Segment(request, metadata=harness.metadata(md, None),
                                                        timeout=CALL_TIMEOUT_S), lambda: _short(request))


@fuzz_settings("StreamSegment")
@given(md=fz.metadata(), recipes=st.lists(fz.any_segment_recipe(), max_size=4))
def test_fuzz_stream_segment(harness, md, recipes):
    requests = [fz.build_segment(r) for r in recipes]
    harness.messages["StreamSegment"] += len(requests)
    harness.send("StreamSegment", lambda: list(harness.seg.StreamSegment(
        iter(requests), metadata=harness.metadata(md, None), timeout=CALL_TIMEOUT_S)),
        lambda: " | ".join(_short(r) for r in requests))


# empty requests (GetModelInfo, ListSessions): fuzzed as wire data with unknown fields, which a
# parser must skip (another message's bytes, or random tags of every wire type)
def _unknown_fields(kind: str, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    if kind == "empty":
        return b""
    if kind == "other_message":
        return fz.build_segment(fz.SegmentRecipe(None, segmentation_pb2.SegmentOptions(
            working_width=int(rng.integers(0, 5000)), return_probabilities=True), int(rng.integers(0, 2**63)), -1)
        ).SerializeToString() + mapping_pb2.SessionConfig(name="x" * int(rng.integers(0, 300))).SerializeToString()
    out = bytearray()
    for _ in range(int(rng.integers(1, 8))):
        field, wire = int(rng.integers(1, 2**29)), int(rng.choice([0, 1, 2, 5]))
        out += _varint(field << 3 | wire)
        if wire == 0:
            out += _varint(int(rng.integers(0, 2**63)))
        elif wire == 1:
            out += rng.bytes(8)
        elif wire == 5:
            out += rng.bytes(4)
        else:
            payload = rng.bytes(int(rng.integers(0, 200)))
            out += _varint(len(payload)) + payload
    return bytes(out)


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


EMPTY_KINDS = st.sampled_from(["empty", "other_message", "unknown_fields"])


def _raw_unary(harness, method: str, response_type):
    return harness.channel.unary_unary(method, request_serializer=lambda payload: payload,
                                       response_deserializer=response_type.FromString)


@fuzz_settings("GetModelInfo")
@given(md=fz.metadata(), kind=EMPTY_KINDS, seed=st.integers(0, 2**32 - 1))
def test_fuzz_get_model_info(harness, md, kind, seed):
    payload = _unknown_fields(kind, seed)
    call = _raw_unary(harness, "/matmap.v1.Segmentation/GetModelInfo", segmentation_pb2.ModelInfo)
    code, _, info = harness.send("GetModelInfo", lambda: call(payload, metadata=harness.metadata(md, None),
                                                              timeout=CALL_TIMEOUT_S), lambda: payload[:64].hex())
    if code == SC.OK:
        assert len(info.classes) == 23 and info.working_width == 64


@fuzz_settings("ListSessions")
@given(md=fz.metadata(), kind=EMPTY_KINDS, seed=st.integers(0, 2**32 - 1))
def test_fuzz_list_sessions(harness, md, kind, seed):
    payload = _unknown_fields(kind, seed)
    call = _raw_unary(harness, "/matmap.v1.Mapping/ListSessions", mapping_pb2.ListSessionsResponse)
    code, _, answer = harness.send("ListSessions", lambda: call(payload, metadata=harness.metadata(md, None),
                                                                timeout=CALL_TIMEOUT_S), lambda: payload[:64].hex())
    if code == SC.OK:
        other = set(harness.live["b" if md.caller == "a" else "a"].values())
        listed = {s.session_id for s in answer.sessions}
        assert not listed & other, "ListSessions showed another tenant's sessions"
        assert set(harness.live[md.caller].values()) <= listed


# ---------------------------------------------------------------------------- Mapping
@fuzz_settings("CreateSession")
@given(md=fz.metadata(), id_ref=fz.new_id_ref(),
       config=fz.weighted((fz.valid_session_config(), 2), (fz.session_config(), 2), (st.none(), 1)))
def test_fuzz_create_session(harness, md, id_ref, config):
    sid = harness.session_id(id_ref, md)
    request = mapping_pb2.CreateSessionRequest(session_id=sid)
    if config is not None:
        request.config.CopyFrom(config)
    code, _, info = harness.send("CreateSession", lambda: harness.map.CreateSession(
        request, metadata=harness.metadata(md, sid), timeout=CALL_TIMEOUT_S), lambda: _short(request))
    if code == SC.OK:
        assert info.session_id and (not sid or info.session_id == sid)
        harness.close_transient(md.caller, info.session_id)


def _frame_request(harness, md, recipe) -> mapping_pb2.IntegrateFrameRequest:
    return fz.build_frame(recipe, harness.session_id(recipe.id_ref, md))


@fuzz_settings("IntegrateFrame")
@given(md=fz.metadata(), recipe=fz.any_frame_recipe())
def test_fuzz_integrate_frame(harness, md, recipe):
    request = _frame_request(harness, md, recipe)
    code, details, _ = harness.send("IntegrateFrame", lambda: harness.map.IntegrateFrame(
        request, metadata=harness.metadata(md, request.session_id), timeout=CALL_TIMEOUT_S), lambda: _short(request))
    if harness.names_other_tenant(recipe.id_ref, md):
        harness.expect_refused("IntegrateFrame", code, details, request.session_id)


@fuzz_settings("IntegrateFrames")
@given(md=fz.metadata(), recipes=st.lists(fz.any_frame_recipe(), max_size=4))
def test_fuzz_integrate_frames(harness, md, recipes):
    requests = [_frame_request(harness, md, r) for r in recipes]
    harness.messages["IntegrateFrames"] += len(requests)
    first = requests[0].session_id if requests else None
    code, details, _ = harness.send("IntegrateFrames", lambda: harness.map.IntegrateFrames(
        iter(requests), metadata=harness.metadata(md, first), timeout=CALL_TIMEOUT_S),
        lambda: " | ".join(_short(r) for r in requests))
    if any(harness.names_other_tenant(r.id_ref, md) for r in recipes):
        harness.expect_refused("IntegrateFrames", code, details, "one of the stream's frames")


@fuzz_settings("QueryRegion")
@given(md=fz.metadata(), drawn=fz.query_request())
def test_fuzz_query_region(harness, md, drawn):
    id_ref, request = drawn
    request.session_id = harness.session_id(id_ref, md)
    code, details, _ = harness.send("QueryRegion", lambda: harness.map.QueryRegion(
        request, metadata=harness.metadata(md, request.session_id), timeout=CALL_TIMEOUT_S), lambda: _short(request))
    if harness.names_other_tenant(id_ref, md):
        harness.expect_refused("QueryRegion", code, details, request.session_id)


EXPORT_CHUNKS = fz.weighted((st.just(0), 2), (st.integers(1024, 1 << 20), 1), (fz.u32(), 1))


@fuzz_settings("ExportMap")
@given(md=fz.metadata(), id_ref=fz.id_ref(), fmt=fz.enum(tuple(mapping_pb2.ExportFormat.values())), chunk=EXPORT_CHUNKS)
def test_fuzz_export_map(harness, md, id_ref, fmt, chunk):
    request = mapping_pb2.ExportMapRequest(session_id=harness.session_id(id_ref, md), format=fmt, chunk_bytes=chunk)
    code, details, chunks = harness.send("ExportMap", lambda: list(harness.map.ExportMap(
        request, metadata=harness.metadata(md, request.session_id), timeout=CALL_TIMEOUT_S)), lambda: _short(request))
    if code == SC.OK:
        assert chunks and chunks[-1].last and sum(len(c.data) for c in chunks) == chunks[-1].total_bytes
    if harness.names_other_tenant(id_ref, md):
        harness.expect_refused("ExportMap", code, details, request.session_id)


@fuzz_settings("SaveSession")
@given(md=fz.metadata(), id_ref=fz.id_ref())
def test_fuzz_save_session(harness, md, id_ref):
    request = mapping_pb2.SaveSessionRequest(session_id=harness.session_id(id_ref, md))
    code, details, answer = harness.send("SaveSession", lambda: harness.map.SaveSession(
        request, metadata=harness.metadata(md, request.session_id), timeout=CALL_TIMEOUT_S), lambda: _short(request))
    if code == SC.OK:
        harness.snapshots[md.caller].append(answer.snapshot_id)
    if harness.names_other_tenant(id_ref, md):
        harness.expect_refused("SaveSession", code, details, request.session_id)


@fuzz_settings("LoadSession")
@given(md=fz.metadata(), snapshot_ref=fz.snapshot_ref(), id_ref=fz.new_id_ref())
def test_fuzz_load_session(harness, md, snapshot_ref, id_ref):
    request = mapping_pb2.LoadSessionRequest(snapshot_id=harness.snapshot_id(snapshot_ref, md),
                                             session_id=harness.session_id(id_ref, md))
    code, details, info = harness.send("LoadSession", lambda: harness.map.LoadSession(
        request, metadata=harness.metadata(md, request.session_id), timeout=CALL_TIMEOUT_S), lambda: _short(request))
    if code == SC.OK:
        harness.close_transient(md.caller, info.session_id)
    if snapshot_ref[0] == "other_snapshot" and md.caller in ("a", "b") and harness.snapshots[
            "b" if md.caller == "a" else "a"]:
        harness.expect_refused("LoadSession", code, details, f"snapshot {request.snapshot_id}")


@fuzz_settings("CloseSession")
@given(md=fz.metadata(), id_ref=fz.id_ref(), save=st.booleans())
def test_fuzz_close_session(harness, md, id_ref, save):
    request = mapping_pb2.CloseSessionRequest(session_id=harness.session_id(id_ref, md), save=save)
    code, details, answer = harness.send("CloseSession", lambda: harness.map.CloseSession(
        request, metadata=harness.metadata(md, request.session_id), timeout=CALL_TIMEOUT_S), lambda: _short(request))
    if code == SC.OK:
        if save:
            harness.snapshots[md.caller].append(answer.snapshot_id)
        harness._forget(md.caller, request.session_id)
    if harness.names_other_tenant(id_ref, md):
        harness.expect_refused("CloseSession", code, details, request.session_id)


# ---------------------------------------------------------------------------- afterwards
def test_after_the_fuzz_the_server_is_healthy_and_works(harness):
    if harness.ran >= set(SHARES):  # the whole module ran (not a -k selection)
        assert harness.total >= FUZZ_REQUESTS, harness.table()
    assert not harness.failures, "\n".join(harness.failures[:50])
    for service in ("", "matmap.v1.Segmentation", "matmap.v1.Mapping"):
        assert health(harness.port, service) == "SERVING"
    assert internal_failures(harness.server) == 0
    with MatmapClient(f"127.0.0.1:{harness.port}", token=TENANT_TOKEN["a"], timeout_s=60) as client:
        rgb, depth = wall_frame(3)
        assert (client.segment(rgb).labels == 3).all()
        sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
        answer = client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
        assert answer.integrated and answer.voxels_updated > 0
        region = client.query_box(sid, [-5, -5, 0], [5, 5, 5])
        assert region.voxel_count == answer.stats.voxels and region.dominant_class == 3
        client.close_session(sid)
