"""Resource budgets: what a call or a session will cost, estimated BEFORE the work is done.

Why: a field within its valid range can still ask for gigabytes (a 4096x4096 working size
took 27 s and 6.4 GB; a return_voxels query over 1.8 M voxels built ~1 GB before it was
refused). So every call is priced from its request alone (pixel counts from the image
headers, region volumes, map sizes) and refused with RESOURCE_EXHAUSTED, naming the limit
and the setting that raises it, when the price is over its budget. Admitted calls and open
sessions then hold their price in one `MemoryLedger`, so the process as a whole stays within
`memory_budget_bytes` (docs/security.md lists every limit and how to size it).

The per-unit costs below are measured peaks (VmHWM after /proc/self/clear_refs) of the code
paths they price, rounded up; tests/hostile/test_budgets_rss.py checks them against a real
server process.
"""
from __future__ import annotations

import math
import os
import threading
import time
from pathlib import Path
from typing import Optional

from matmap.v1 import types_pb2
from matmap.service.errors import DeadlineExceeded, InvalidArgument, ResourceExhausted, Unavailable

MIB = 1 << 20
# mapper.SemanticVoxelMap.integrate_frame: 22-26 B per depth pixel (ray table, pixel keys) and
# 340-400 B per voxel it creates (insertion into the sorted store, 640x480 .. 4096x4096 frames)
MAPPER_BYTES_PER_PIXEL = 32
MAPPER_BYTES_PER_NEW_VOXEL = 420
# A session's map: 31 B per voxel (quantised log-probabilities, keys, colour, count, block table)
MAP_BYTES_PER_VOXEL = 40
# QueryRegion over n voxels: decoded posteriors and entropies, 275-321 B each (1 M voxels in
# process: 299 MB; 651 k in a server: 180-209 MB); with return_voxels ~560 B each plus the
# protobuf answer
QUERY_BYTES_PER_VOXEL = 400
QUERY_VOXEL_ANSWER_BYTES = 600
# ExportMap POINTS_PLY / VOXELS_NPZ: ~280 B per voxel while encoding (1 M voxels: 277 MB), plus
# the file and the copy of the map the encoder works on (outside the session lock)
EXPORT_BYTES_PER_VOXEL = 300
PLY_BYTES_PER_VOXEL = 28
NPZ_BYTES_PER_VOXEL_PER_CLASS = 4
# Open3D TSDF (mapper.tsdf): a 16^3 block of float32 tsdf + weight + rgb = 80 KiB, measured 83-85
# KiB per slot of the block hash map, whose capacity (not its size) is what is allocated: it
# doubles whenever size + the blocks a frame touches exceed it (touching existing blocks
# counts), and a doubling briefly holds old + new buffers. A session's grid may grow to
# tsdf_capacity_limit(max_tsdf_blocks) slots and reserves 1.5x that.
TSDF_BYTES_PER_BLOCK = 16 ** 3 * 22
TSDF_BYTES_PER_PIXEL = 48          # uint16 depth copy, Open3D images, frustum block coordinates
ODOMETRY_BYTES_PER_PIXEL = 120     # Open3D RGB-D odometry: image pyramids, gradients, vertex maps
MESH_BYTES_PER_BLOCK = 16 ** 3 * 24  # marching cubes over a block: vertices, colours, triangles


def _limit(what: str, cost: int, limit: int, setting: str, hint: str = "") -> None:
    if cost > limit:
        raise ResourceExhausted(f"{what} needs ~{_mib(cost)} MiB, over the {setting} budget of {_mib(limit)} MiB "
                                f"(MATMAP_{setting.upper()})" + (f"; {hint}" if hint else ""))


def _mib(nbytes: int) -> str:
    return f"{nbytes / MIB:.0f}" if nbytes >= 10 * MIB else f"{nbytes / MIB:.1f}"


def check_request(what: str, cost: int, settings, hint: str = "") -> int:
    """Refuse a call whose estimate is over max_request_bytes; returns the estimate."""
    _limit(what, cost, settings.max_request_bytes, "max_request_bytes", hint)
    return cost


def check_working_size(width: int, height: int, settings, field: str) -> None:
    """The working size is the segmenter's input: its memory and CPU grow with the pixel count."""
    pixels = width * height
    if pixels > settings.max_working_pixels:
        raise ResourceExhausted(
            f"{field}.working_width x working_height = {width}x{height} = {pixels} pixels exceeds the "
            f"max_working_pixels budget of {settings.max_working_pixels} (MATMAP_MAX_WORKING_PIXELS); "
            f"ask for a smaller working size")


# ---------------------------------------------------------------------------------- pricing
def image_pixels(image: types_pb2.Image, max_pixels: int) -> int:
    """Pixels an Image will decode to, from its declared size or its PNG/JPEG header (no decode).
    0 when unknown or over max_pixels: the decoder then refuses the image itself, with
    INVALID_ARGUMENT naming the field (a malformed image is not a budget question)."""
    from matmap.service import frames
    if image.encoding in (types_pb2.ENCODING_PNG, types_pb2.ENCODING_JPEG):
        try:
            width, height = frames.compressed_size(bytes(image.data[:65536]), image.encoding, "image")
        except InvalidArgument:
            return 0
        pixels = width * height
    else:
        pixels = image.width * image.height
    return pixels if pixels <= max_pixels else 0


def segment_bytes(settings, num_classes: int, message_bytes: int, input_pixels: int, working_pixels: int, *,
                  probabilities: bool = False) -> int:
    """One segmentation: the message, the decoded image (and a colour conversion), the working-size
    copy, the segmenter, labels / confidence at the input size and their encodings."""
    cost = message_bytes + 10 * input_pixels + 3 * working_pixels
    cost += settings.inference_bytes_per_pixel * working_pixels
    if probabilities:  # float32 [C, h, w] copied into the response, then serialised
        cost += 3 * 4 * num_classes * working_pixels
    return cost


def frame_bytes(settings, num_classes: int, message_bytes: int, color_pixels: int, depth_pixels: int,
                working_pixels: int, *, stride: int, max_voxels: int, map_bytes: int, tsdf: bool,
                odometry: bool) -> int:
    """One IntegrateFrame: segmentation + depth decode (float32 metres) + colour at the depth size +
    the mapper (per pixel, per voxel it may create, and a copy of the map when voxels are inserted)
    + TSDF / odometry when the session has them."""
    cost = segment_bytes(settings, num_classes, message_bytes, color_pixels, working_pixels)
    points = depth_pixels // max(1, stride) ** 2
    cost += 10 * depth_pixels + MAPPER_BYTES_PER_PIXEL * depth_pixels
    cost += MAPPER_BYTES_PER_NEW_VOXEL * min(points, max_voxels) + map_bytes
    if tsdf:
        cost += TSDF_BYTES_PER_PIXEL * depth_pixels
    if odometry:
        cost += ODOMETRY_BYTES_PER_PIXEL * depth_pixels
    return cost


def tsdf_capacity_limit(max_blocks: int) -> int:
    """Most block slots a TSDF grid may allocate: the power of two >= 2 * max_blocks, so that a
    grid holding max_blocks can still take a frame touching as many again."""
    return 1 << max(0, (2 * max_blocks - 1).bit_length())


def session_bytes(max_voxels: int, *, tsdf_blocks: int = 0, depth_pixels: int = 0, odometry: bool = False) -> int:
    """What a session may grow to: its map at the voxel cap, its TSDF grid at its capacity limit
    (1.5x: a doubling holds both buffers), the odometry tracker's previous frame."""
    cost = MAP_BYTES_PER_VOXEL * max_voxels
    if tsdf_blocks:
        cost += 3 * TSDF_BYTES_PER_BLOCK * tsdf_capacity_limit(tsdf_blocks) // 2
    if odometry:
        cost += 16 * depth_pixels
    return cost


def query_bytes(candidates: int, *, voxels_returned: int = 0) -> int:
    return QUERY_BYTES_PER_VOXEL * candidates + QUERY_VOXEL_ANSWER_BYTES * voxels_returned


def export_bytes(fmt: int, voxels: int, num_classes: int, tsdf_blocks: int = 0) -> tuple[int, int]:
    """(estimated file size, estimated peak memory) of an ExportMap."""
    from matmap.v1 import mapping_pb2
    if fmt == mapping_pb2.EXPORT_FORMAT_MESH_PLY:
        file = MESH_BYTES_PER_BLOCK * tsdf_blocks // 4
        return file, MESH_BYTES_PER_BLOCK * tsdf_blocks + EXPORT_BYTES_PER_VOXEL * voxels + file
    if fmt == mapping_pb2.EXPORT_FORMAT_VOXELS_NPZ:
        file = voxels * (36 + NPZ_BYTES_PER_VOXEL_PER_CLASS * num_classes)
    else:
        file = voxels * PLY_BYTES_PER_VOXEL
    return file, (EXPORT_BYTES_PER_VOXEL + MAP_BYTES_PER_VOXEL) * voxels + 2 * file


# ---------------------------------------------------------------------------------- the ledger
def process_rss_bytes() -> int:
    """Resident memory of this process now (Linux /proc; 0 where unavailable)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def default_memory_budget() -> int:
    """80% of the cgroup memory limit (v2 memory.max, v1 limit_in_bytes), else of the machine."""
    limit = None
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(path).read_text().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < (1 << 60):
            limit = int(text)
            break
    if limit is None:
        try:
            limit = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            limit = 8 << 30
    return int(limit * 0.8)


class MemoryLedger:
    """Bytes reserved by open sessions (their maximum) and admitted calls (their estimate),
    against the capacity left once the model is loaded. Sessions are refused when they do not
    fit; a call waits (bounded by its deadline) while other calls hold the memory it needs, and
    is refused at once when it could not fit even with no other call running."""

    def __init__(self, capacity: int, setting: str = "memory_budget_bytes") -> None:
        self.capacity = int(capacity)
        self.setting = setting
        self._cond = threading.Condition()
        self._sessions = 0
        self._calls = 0
        self._closed = False

    @property
    def reserved(self) -> int:
        return self._sessions + self._calls

    def _refusal(self, what: str, cost: int, held: int, hint: str) -> ResourceExhausted:
        return ResourceExhausted(
            f"{what} needs ~{_mib(cost)} MiB but only {_mib(max(0, self.capacity - held))} MiB of the "
            f"{self.setting} budget ({_mib(self.capacity)} MiB after the model, MATMAP_{self.setting.upper()}) "
            f"{'is' if held == 0 else 'is left by open sessions'} free; {hint}")

    def reserve_session(self, cost: int, what: str = "this session") -> None:
        with self._cond:
            if self._sessions + self._calls + cost > self.capacity:
                raise self._refusal(what, cost, self._sessions + self._calls,
                                    "close sessions or lower config.max_voxels")
            self._sessions += cost

    def release_session(self, cost: int) -> None:
        with self._cond:
            self._sessions = max(0, self._sessions - cost)
            self._cond.notify_all()

    def reserve_call(self, cost: int, what: str, time_remaining_s: Optional[float] = None) -> None:
        deadline = None if time_remaining_s is None else time.monotonic() + time_remaining_s
        with self._cond:
            while True:
                if self._closed:
                    raise Unavailable("server is draining; retry on another replica")
                if self._sessions + cost > self.capacity:
                    raise self._refusal(what, cost, self._sessions, "make the request smaller or retry later")
                if self._sessions + self._calls + cost <= self.capacity:
                    self._calls += cost
                    return
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    raise DeadlineExceeded(f"deadline passed while waiting for {_mib(cost)} MiB of the "
                                           f"{self.setting} budget")
                self._cond.wait(remaining)

    def hold(self, cost: int) -> None:
        """Count memory that is already allocated (an export's file while it streams): never waits."""
        with self._cond:
            self._calls += max(0, int(cost))

    def release_call(self, cost: int) -> None:
        with self._cond:
            self._calls = max(0, self._calls - cost)
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
