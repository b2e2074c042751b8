"""Hypothesis strategies for the request fuzzer (tests/hostile/test_fuzz_requests.py).

Every strategy draws a structurally valid protobuf message (or a small recipe that becomes
one) with hostile field values mixed with valid ones: NaN / inf / huge / negative / denormal
numbers, unknown enum values, images whose bytes, sizes and encodings disagree (empty,
garbage, truncated, PNG headers that claim huge sizes, huge buffers), rigid and broken poses,
absurd intrinsics, regions and options, unicode names.

Large byte buffers are not drawn byte by byte (hypothesis's buffer is a few KiB): a recipe
draws a kind, a size and a seed, and `build_image` makes the bytes with numpy / OpenCV.

Session and snapshot ids are drawn as *references* (("own", i), ("other", i), ("closed", i),
random hex, garbage text) that the harness resolves when it sends the request, because the
live ids exist only on the server (another tenant's live ids included).
"""
from __future__ import annotations

import functools
import math
import struct
import zlib
from dataclasses import dataclass

import cv2
import numpy as np
from hypothesis import strategies as st

from matmap.mapper.classes import MINC_PALETTE
from matmap.v1 import mapping_pb2, segmentation_pb2, types_pb2

E = types_pb2
NAN, INF = math.nan, math.inf
U32_MAX, U64_MAX = 2**32 - 1, 2**64 - 1
ENCODINGS = tuple(E.Encoding.values())
POSE_SOURCES = tuple(mapping_pb2.PoseSource.values())
I64_MIN, I64_MAX = -2**63, 2**63 - 1

# ------------------------------------------------------------------------ scalars
def weighted(*options: tuple[st.SearchStrategy, int]) -> st.SearchStrategy:
    """One of the strategies, with the given weights. (Repeating a branch in st.one_of does not
    weigh it: hypothesis caches strategies, so the copies are one object and are merged.)"""
    pool = [strategy for strategy, weight in options for _ in range(weight)]
    return st.sampled_from(pool).flatmap(lambda strategy: strategy)


HOSTILE_FLOATS = [0.0, -0.0, NAN, -NAN, INF, -INF, 5e-324, -5e-324, 1e-300, -1e-300, 1e-30, 1e-7, 1e-3, 0.5, 1.0,
                  -1.0, 2.0, 1e3, 1e7, -1e7, 1e18, -1e18, 1e30, 1e300, -1e300, 1.7976931348623157e308,
                  -1.7976931348623157e308, float(2**63), float(2**64), 3.4028235e38, 1.1754943508222875e-38]


@functools.lru_cache(maxsize=None)
def hostile_floats(low: float = -10.0, high: float = 10.0) -> st.SearchStrategy[float]:
    """A double: an edge value, one in a plausible range, or any double (NaN and inf included)."""
    return st.one_of(st.sampled_from(HOSTILE_FLOATS), st.floats(low, high),
                     st.floats(allow_nan=True, allow_infinity=True))


@functools.lru_cache(maxsize=None)
def plausible_or_hostile(valid: st.SearchStrategy[float], low: float = -10.0, high: float = 10.0):
    """Mostly a valid value (so requests get past the first check), sometimes a hostile one."""
    return weighted((valid, 2), (hostile_floats(low, high), 1))


U32_EDGES = [0, 1, 2, 3, 15, 16, 17, 48, 60, 64, 80, 255, 256, 1023, 1024, 1025, 4095, 4096, 4097, 65535, 65536,
             2**24, 2**31 - 1, 2**31, U32_MAX]
U64_EDGES = U32_EDGES + [2**32, 2**53, 2**63 - 1, 2**63, U64_MAX]


@functools.lru_cache(maxsize=None)
def u32(small: int = 128) -> st.SearchStrategy[int]:
    return st.one_of(st.sampled_from(U32_EDGES), st.integers(0, U32_MAX), st.integers(0, small))


@functools.lru_cache(maxsize=None)
def u64(small: int = 128) -> st.SearchStrategy[int]:
    return st.one_of(st.sampled_from(U64_EDGES), st.integers(0, U64_MAX), st.integers(0, small))


@functools.lru_cache(maxsize=None)
def i64() -> st.SearchStrategy[int]:
    return st.one_of(st.sampled_from([0, -1, 1, I64_MIN, I64_MAX, 1_700_000_000_000_000_000]),
                     st.integers(I64_MIN, I64_MAX))


@functools.lru_cache(maxsize=None)
def enum(values) -> st.SearchStrategy[int]:
    """A known value of an enum (mostly) or any int32 (proto3 enums are open)."""
    known = sorted(set(values))  # (values: a hashable tuple, the strategies are cached)
    return weighted((st.sampled_from(known), 2), (st.integers(-2**31, 2**31 - 1), 1))


@functools.lru_cache(maxsize=None)
def text() -> st.SearchStrategy[str]:
    """Unicode names: empty, short, long (> the 256-character limit), any code points but surrogates."""
    return st.one_of(st.just(""), st.text(max_size=24), st.text(alphabet=st.characters(codec="utf-8"), max_size=8)
                     .map(lambda s: s * 60), st.sampled_from(["\u0000", "../../etc/passwd", "robot-1 \U0001F916",
                                                              "\u202e\u0645\u0627\u062a", "x" * 257]))


# ------------------------------------------------------------------------ ids (resolved by the harness)
HEX32 = st.text(alphabet="0123456789abcdef", min_size=32, max_size=32)
GARBAGE_IDS = ["", "0", "latest", "../outside/evil", "..", "/etc/passwd", "0123456789ABCDEF0123456789ABCDEF",
               "0123456789abcdef0123456789abcde", "0123456789abcdef0123456789abcdef0", " " * 32, "g" * 32,
               "0123456789abcdef0123456789abcde\u00e9", "00000000000000000000000000000000"]


@functools.lru_cache(maxsize=None)
def id_ref() -> st.SearchStrategy[tuple]:
    """Which session id to send: own live / other tenant's live / closed / random / garbage."""
    return weighted(
        (st.tuples(st.just("own"), st.integers(0, 7)), 3), (st.tuples(st.just("other"), st.integers(0, 7)), 1),
        (st.tuples(st.just("closed"), st.integers(0, 63)), 1), (st.tuples(st.just("literal"), HEX32), 1),
        (st.tuples(st.just("literal"), st.sampled_from(GARBAGE_IDS)), 1), (st.tuples(st.just("literal"), text()), 1))


@functools.lru_cache(maxsize=None)
def valid_id_ref() -> st.SearchStrategy[tuple]:
    """For the valid requests: mostly one of the caller's live sessions."""
    return weighted((st.tuples(st.just("own"), st.integers(0, 7)), 5),
                    (st.tuples(st.just("other"), st.integers(0, 7)), 1),
                    (st.tuples(st.just("closed"), st.integers(0, 63)), 1))


@functools.lru_cache(maxsize=None)
def snapshot_ref() -> st.SearchStrategy[tuple]:
    """Which snapshot id to send: own saved / other tenant's / random / garbage / empty (= latest)."""
    return weighted(
        (st.tuples(st.just("own_snapshot"), st.integers(0, 63)), 3),
        (st.tuples(st.just("other_snapshot"), st.integers(0, 63)), 1),
        (st.tuples(st.just("literal"), st.just("")), 1), (st.tuples(st.just("literal"), HEX32), 1),
        (st.tuples(st.just("literal"), st.sampled_from(GARBAGE_IDS)), 1), (st.tuples(st.just("literal"), text()), 1))


@functools.lru_cache(maxsize=None)
def new_id_ref() -> st.SearchStrategy[tuple]:
    """A client-chosen id for CreateSession / LoadSession: empty (server draws), fresh, taken, garbage."""
    return weighted((st.tuples(st.just("literal"), st.just("")), 2), (st.tuples(st.just("fresh"), st.just(0)), 1),
                    (id_ref(), 1))


@dataclass(frozen=True)
class Metadata:
    """Who calls (tenant a / b, no token, a bad token) and the balancer's session header."""

    caller: str          # "a", "b", "none", "bad", "bad_scheme"
    header: str          # "match" (the request's id), "none", "other" (a random id), "garbage"


@functools.lru_cache(maxsize=None)
def metadata() -> st.SearchStrategy[Metadata]:
    """Two thirds what a correct client sends (a valid token, the right header or none)."""
    valid = st.builds(Metadata, st.sampled_from(["a"] * 3 + ["b"]), st.sampled_from(["match"] * 3 + ["none"]))
    hostile = st.builds(Metadata, st.sampled_from(["a"] * 4 + ["b"] * 2 + ["none", "bad", "bad_scheme"]),
                        st.sampled_from(["match"] * 2 + ["none", "other", "garbage"]))
    return weighted((valid, 2), (hostile, 1))


# ------------------------------------------------------------------------ images
@dataclass(frozen=True)
class ImageRecipe:
    kind: str            # raw / png / jpeg / png16 / png_bomb / png_truncated / jpeg_garbage / random / empty / huge
    encoding: int        # the encoding field sent
    width: int           # the content's real size (what the bytes hold)
    height: int
    declared: tuple | None   # (width, height) sent in the message; None: the real size (raw) or 0 (files)
    fill: str            # palette / noise / const / extreme
    seed: int
    depth_scale: float
    nbytes: int          # random / huge kinds: the byte count


IMAGE_KINDS = ["raw"] * 6 + ["png", "jpeg", "png16", "png_bomb", "png_truncated", "jpeg_garbage", "random", "empty",
                             "huge"]


@functools.lru_cache(maxsize=None)
def _image_parts(default_size: tuple[int, int], depth: bool) -> dict[str, st.SearchStrategy]:
    """The sub-strategies of an image recipe, built once (building strategies per draw is slow)."""
    if depth:
        encoding = st.one_of(st.sampled_from([E.ENCODING_DEPTH_16UC1] * 4 + [E.ENCODING_DEPTH_32FC1] * 3 + [E.ENCODING_PNG]), enum(ENCODINGS))
        scale = weighted((st.just(1000.0), 2), (st.just(5000.0), 1), (hostile_floats(-5000, 5000), 1))
    else:
        encoding = st.one_of(st.sampled_from([E.ENCODING_RGB8] * 4 + [E.ENCODING_BGR8, E.ENCODING_MONO8, E.ENCODING_PNG, E.ENCODING_JPEG]), enum(ENCODINGS))
        scale = st.one_of(st.just(0.0), hostile_floats())
    return {
        "size": weighted((st.just(default_size), 2), (st.tuples(st.integers(1, 120), st.integers(1, 120)), 1),
                         (st.sampled_from([(1, 1), (1, 4000), (4000, 1), (16, 16), (640, 480), (1000, 1000)]), 1)),
        "encoding": encoding, "scale": scale, "kind": st.sampled_from(IMAGE_KINDS),
        "honest": st.sampled_from([True, True, True, False]),
        "declared": weighted((st.none(), 3), (st.tuples(u32(200), u32(200)), 1)),
        "fill": st.sampled_from(["palette", "noise", "const", "extreme"]), "seed": st.integers(0, 2**31 - 1),
        "nbytes": st.one_of(st.integers(0, 64), st.integers(0, 100_000), st.sampled_from([1, 3, 4, 9600, 14400])),
    }


@st.composite
def image_recipe(draw, default_size: tuple[int, int] = (80, 60), depth: bool = False) -> ImageRecipe:
    """An image for a colour (depth=False) or a depth field: mostly `default_size` (the pool
    sessions' intrinsics, so a frame can get past the size check), sometimes any size."""
    parts = _image_parts(default_size, depth)
    width, height = draw(parts["size"])
    encoding, scale, kind = draw(parts["encoding"]), draw(parts["scale"]), draw(parts["kind"])
    if kind in ("png", "jpeg", "png_truncated", "jpeg_garbage", "png16") and draw(parts["honest"]):
        encoding = E.ENCODING_JPEG if "jpeg" in kind else E.ENCODING_PNG  # a file's encoding field mostly says what it is
    if kind in ("png", "jpeg", "png16", "png_truncated", "jpeg_garbage"):
        width, height = min(width, 160), min(height, 120)  # encoding big files is slow; bombs cover size
    return ImageRecipe(kind, encoding, width, height, draw(parts["declared"]), draw(parts["fill"]), draw(parts["seed"]),
                       scale, draw(parts["nbytes"]))


@functools.lru_cache(maxsize=None)
def valid_image_recipe(default_size: tuple[int, int] = (80, 60), depth: bool = False) -> st.SearchStrategy[ImageRecipe]:
    """A well-formed image of `default_size` (a colour or a depth encoding that says what the
    bytes are), random content: what a correct client sends."""
    if depth:
        kinds = st.sampled_from([("raw", E.ENCODING_DEPTH_16UC1)] * 3 + [("raw", E.ENCODING_DEPTH_32FC1)] * 2 + [("png16", E.ENCODING_PNG)])
        scale = st.sampled_from([1000.0, 1000.0, 5000.0, 1.0, 1e4])
    else:
        kinds = st.sampled_from([("raw", E.ENCODING_RGB8)] * 3 + [("raw", E.ENCODING_BGR8), ("raw", E.ENCODING_MONO8), ("png", E.ENCODING_PNG),
                                                          ("jpeg", E.ENCODING_JPEG)])
        scale = st.just(0.0)
    sizes = weighted((st.just(default_size), 3), (st.tuples(st.integers(8, 160), st.integers(8, 120)), 1))
    return st.builds(lambda kind, size, fill, seed, scale: ImageRecipe(kind[0], kind[1], size[0], size[1], None, fill,
                                                                       seed, scale, 0),
                     kinds, sizes, st.sampled_from(["palette", "palette", "noise", "const", "extreme"]),
                     st.integers(0, 2**31 - 1), scale)


def png_header_only(width: int, height: int, bit_depth: int = 8, colour_type: int = 2) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width & U32_MAX, height & U32_MAX, bit_depth, colour_type, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk


def _pixels(recipe: ImageRecipe, channels: int, dtype) -> np.ndarray:
    rng = np.random.default_rng(recipe.seed)
    shape = (recipe.height, recipe.width, channels) if channels > 1 else (recipe.height, recipe.width)
    dtype = np.dtype(dtype)
    if dtype == np.float32:
        if recipe.fill == "extreme":
            values = np.array([np.nan, np.inf, -np.inf, -1.0, 0.0, 1e30, 1e-30, 3.4e38, 0.3, 2.0], np.float32)
            return rng.choice(values, shape).astype(np.float32)
        if recipe.fill == "noise":
            return (rng.random(shape) * 6.0 - 1.0).astype(np.float32)
        return np.full(shape, 1.0 if recipe.fill == "palette" else 0.05 + (recipe.seed % 50) / 10.0, np.float32)
    top = np.iinfo(dtype).max
    if recipe.fill == "palette" and dtype == np.uint8 and channels == 3:
        return np.broadcast_to(np.asarray(MINC_PALETTE[recipe.seed % len(MINC_PALETTE)], np.uint8), shape).copy()
    if recipe.fill == "noise":
        return rng.integers(0, top, shape, dtype=dtype, endpoint=True)
    if recipe.fill == "extreme":
        return rng.choice(np.array([0, 1, top - 1, top], dtype), shape)
    if dtype == np.uint16:
        return np.full(shape, 1000 + recipe.seed % 3000, dtype)
    return np.full(shape, recipe.seed % 256, dtype)


def build_image(recipe: ImageRecipe, depth: bool = False) -> types_pb2.Image:
    """The Image message of a recipe (bytes made here, not drawn)."""
    kind, w, h = recipe.kind, recipe.width, recipe.height
    rng = np.random.default_rng(recipe.seed)
    msg = types_pb2.Image(encoding=recipe.encoding, depth_scale=recipe.depth_scale)
    if kind == "raw":
        channels, dtype = {E.ENCODING_RGB8: (3, np.uint8), E.ENCODING_BGR8: (3, np.uint8), E.ENCODING_MONO8: (1, np.uint8),
                           E.ENCODING_DEPTH_16UC1: (1, "<u2"), E.ENCODING_DEPTH_32FC1: (1, "<f4")}.get(
            recipe.encoding, (3, np.uint8) if not depth else (1, "<u2"))
        msg.data = np.ascontiguousarray(_pixels(recipe, channels, dtype)).tobytes()
        msg.width, msg.height = w, h
    elif kind in ("png", "jpeg", "png16", "png_truncated", "jpeg_garbage"):
        if kind == "png16":
            array = _pixels(recipe, 1, np.uint16)
            ok, buf = cv2.imencode(".png", array)
        else:
            array = _pixels(recipe, 3, np.uint8)
            ok, buf = cv2.imencode(".jpg" if kind in ("jpeg", "jpeg_garbage") else ".png", array)
        assert ok
        data = buf.tobytes()
        if kind == "png_truncated":
            data = data[:max(0, int(len(data) * rng.random()))]
        if kind == "jpeg_garbage":
            cut = min(len(data), 200 + int(rng.integers(0, 200)))
            data = data[:cut] + rng.bytes(max(0, len(data) - cut))
        msg.data = data
    elif kind == "png_bomb":
        msg.data = png_header_only(*(recipe.declared or (65535, 65535)), bit_depth=16 if depth else 8,
                                   colour_type=0 if depth else 2) + rng.bytes(recipe.nbytes % 64)
    elif kind == "random":
        msg.data = rng.bytes(recipe.nbytes)
        msg.width, msg.height = w, h
    elif kind == "huge":  # 1..6 MB of noise, with sizes that agree with it or not
        nbytes = 1_000_000 + recipe.nbytes * 50
        msg.data = rng.bytes(nbytes)
        msg.width, msg.height = w, h
    # kind "empty": no data
    if recipe.declared is not None:
        msg.width, msg.height = recipe.declared
    return msg


# ------------------------------------------------------------------------ options, poses, configs
@functools.lru_cache(maxsize=None)
def segment_options() -> st.SearchStrategy[segmentation_pb2.SegmentOptions]:
    working = weighted((st.just(0), 3), (st.integers(16, 96), 1), (u32(200), 1))
    return st.builds(segmentation_pb2.SegmentOptions, label_encoding=enum(ENCODINGS),
                     return_probabilities=st.booleans(), return_confidence=st.booleans(),
                     working_width=working, working_height=working, disable_crf=st.booleans())


@functools.lru_cache(maxsize=None)
def valid_segment_options() -> st.SearchStrategy[segmentation_pb2.SegmentOptions]:
    working = weighted((st.just(0), 2), (st.integers(16, 128), 1))
    return st.builds(segmentation_pb2.SegmentOptions,
                     label_encoding=st.sampled_from([E.ENCODING_UNSPECIFIED, E.ENCODING_LABELS_8UC1, E.ENCODING_PNG]),
                     return_probabilities=st.booleans(), return_confidence=st.booleans(),
                     working_width=working, working_height=working, disable_crf=st.booleans())


def _rotation(quaternion) -> np.ndarray:
    q = np.asarray(quaternion, np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-6:
        return np.eye(3)
    w, x, y, z = q / norm
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def rigid(quaternion, translation) -> list[float]:
    pose = np.eye(4)
    pose[:3, :3] = _rotation(quaternion)
    pose[:3, 3] = translation
    return pose.reshape(16).tolist()


@functools.lru_cache(maxsize=None)
def pose_values() -> st.SearchStrategy[list[float]]:
    """16 values of a rigid pose (small or absurd translations), a nearly rigid one, a broken one,
    or a list of the wrong length."""
    quaternion = st.tuples(*[st.floats(-1, 1)] * 4)
    translation = st.tuples(*[plausible_or_hostile(st.floats(-3, 3), -1e4, 1e4)] * 3)
    identity = np.eye(4).reshape(16).tolist()
    noisy = st.tuples(st.integers(0, 15), hostile_floats(-2, 2)).map(
        lambda edit: [edit[1] if i == edit[0] else v for i, v in enumerate(identity)])
    scaled = st.tuples(quaternion, st.floats(0.9, 1.1)).map(
        lambda qs: [v * (qs[1] if i < 11 and i % 4 != 3 else 1.0) for i, v in enumerate(rigid(qs[0], (0, 0, 1)))])
    return st.one_of(st.just(identity), st.builds(rigid, quaternion, translation),
                     st.builds(rigid, quaternion, translation), noisy, scaled,
                     st.lists(hostile_floats(), max_size=20))


@functools.lru_cache(maxsize=None)
def valid_pose_values() -> st.SearchStrategy[list[float]]:
    """A rigid pose with a translation a map can hold (metres to a few hundred)."""
    quaternion = st.tuples(*[st.floats(-1, 1)] * 4)
    translation = st.tuples(*[weighted((st.floats(-2, 2), 2), (st.floats(-300, 300), 1))] * 3)
    return st.builds(rigid, quaternion, translation)


@functools.lru_cache(maxsize=None)
def pose() -> st.SearchStrategy[types_pb2.Pose]:
    return pose_values().map(lambda values: types_pb2.Pose(matrix=values))


@functools.lru_cache(maxsize=None)
def intrinsics() -> st.SearchStrategy[types_pb2.CameraIntrinsics]:
    width = weighted((st.just(80), 2), (u32(200), 1))
    height = weighted((st.just(60), 2), (u32(200), 1))
    focal = plausible_or_hostile(st.floats(20.0, 200.0), 0.0, 1e4)
    centre = plausible_or_hostile(st.floats(0.0, 80.0), -100.0, 200.0)
    skew = weighted((st.just(0.0), 2), (hostile_floats(-100, 100), 1))
    return st.builds(types_pb2.CameraIntrinsics, width=width, height=height, fx=focal, fy=focal, cx=centre,
                     cy=centre, skew=skew)


@functools.lru_cache(maxsize=None)
def session_config() -> st.SearchStrategy[mapping_pb2.SessionConfig]:
    def zero_or(valid, low=-10.0, high=10.0):
        return st.one_of(st.just(0.0), valid, hostile_floats(low, high))
    return st.builds(
        mapping_pb2.SessionConfig, intrinsics=intrinsics(), voxel_size_m=zero_or(st.floats(0.005, 0.2), -1, 2),
        min_depth_m=zero_or(st.floats(0.0, 1.0)), max_depth_m=zero_or(st.floats(0.5, 8.0), -1, 200),
        pose_source=enum(POSE_SOURCES),
        max_voxels=st.one_of(st.just(0), st.integers(1, 50_000), u64(100_000)),
        measurement_confidence=zero_or(st.floats(0.01, 1.0)), probability_floor=zero_or(st.floats(1e-6, 0.04)),
        pixel_stride=st.one_of(st.just(0), st.integers(1, 8), u32()), clearing_radius_m=zero_or(st.floats(0.0, 10.0)),
        enable_tsdf=st.sampled_from([False] * 5 + [True]), name=text(), keyframes_only=st.booleans())


@functools.lru_cache(maxsize=None)
def valid_session_config() -> st.SearchStrategy[mapping_pb2.SessionConfig]:
    """A config CreateSession accepts (mostly): the pool's camera or another plausible one."""
    camera = st.one_of(st.just((80, 60, 70.0, 70.0, 39.5, 29.5)),
                       st.tuples(st.integers(16, 320), st.integers(16, 240), st.floats(30, 400), st.floats(30, 400),
                                 st.floats(0, 1), st.floats(0, 1)).map(
                           lambda c: (c[0], c[1], c[2], c[3], c[4] * c[0], c[5] * c[1])))
    k = camera.map(lambda c: types_pb2.CameraIntrinsics(width=c[0], height=c[1], fx=c[2], fy=c[3], cx=c[4], cy=c[5]))
    return st.builds(
        mapping_pb2.SessionConfig, intrinsics=k, voxel_size_m=st.one_of(st.just(0.0), st.floats(0.01, 0.2)),
        min_depth_m=st.one_of(st.just(0.0), st.floats(0.0, 0.5)),
        max_depth_m=st.one_of(st.just(0.0), st.floats(1.0, 6.0)),
        pose_source=st.sampled_from([0, 1, 1, 2]), max_voxels=st.one_of(st.just(0), st.integers(1, 50_000)),
        measurement_confidence=st.one_of(st.just(0.0), st.floats(0.05, 1.0)),
        probability_floor=st.one_of(st.just(0.0), st.floats(1e-6, 0.04)), pixel_stride=st.integers(0, 8),
        clearing_radius_m=st.one_of(st.just(0.0), st.floats(0.5, 10.0)),
        enable_tsdf=st.sampled_from([False] * 5 + [True]),
        name=text(), keyframes_only=st.booleans())


@functools.lru_cache(maxsize=None)
def vector3(scale: float = 3.0) -> st.SearchStrategy[types_pb2.Vector3]:
    coord = plausible_or_hostile(st.floats(-scale, scale), -1e6, 1e6)
    return st.builds(types_pb2.Vector3, x=coord, y=coord, z=coord)


@functools.lru_cache(maxsize=None)
def rotation_values() -> st.SearchStrategy[list[float]]:
    quaternion = st.tuples(*[st.floats(-1, 1)] * 4)
    return st.one_of(quaternion.map(lambda q: _rotation(q).reshape(9).tolist()),
                     st.just(np.eye(3).reshape(9).tolist()), st.lists(hostile_floats(-2, 2), max_size=12))


@functools.lru_cache(maxsize=None)
def _query_parts() -> dict[str, st.SearchStrategy]:
    return {"min_observations": weighted((st.just(0), 2), (u32(5), 1)),
            "min_confidence": weighted((st.just(0.0), 2), (st.floats(0, 1), 1), (hostile_floats(-1, 2), 1)),
            "kind": st.sampled_from(["box", "box", "oriented_box", "sphere", "point", "none"]),
            "radius": plausible_or_hostile(st.floats(0, 5), -10, 1e6),
            "valid": st.booleans(), "unit": st.one_of(st.just(0.0), st.floats(0, 1)),
            "corner": st.tuples(st.floats(-3, 1), st.floats(-3, 1), st.floats(-1, 2)),
            "size": st.tuples(st.floats(0, 5), st.floats(0, 5), st.floats(0, 5)),
            "rotation": st.tuples(*[st.floats(-1, 1)] * 4).map(lambda q: _rotation(q).reshape(9).tolist())}


@st.composite
def query_request(draw) -> tuple[tuple, mapping_pb2.QueryRegionRequest]:
    parts = _query_parts()
    request = mapping_pb2.QueryRegionRequest(min_observations=draw(parts["min_observations"]),
                                             min_confidence=draw(parts["min_confidence"]),
                                             return_voxels=draw(st.booleans()))
    kind = draw(parts["kind"])
    if draw(parts["valid"]):  # a well-formed region around the pool's walls (0..1 m ahead)
        request.min_confidence = draw(parts["unit"])
        lo, size = draw(parts["corner"]), draw(parts["size"])
        if kind in ("box", "none"):
            request.box.min.CopyFrom(types_pb2.Vector3(x=lo[0], y=lo[1], z=lo[2]))
            request.box.max.CopyFrom(types_pb2.Vector3(x=lo[0] + size[0], y=lo[1] + size[1], z=lo[2] + size[2]))
        elif kind == "oriented_box":
            request.oriented_box.center.CopyFrom(types_pb2.Vector3(x=lo[0], y=lo[1], z=lo[2]))
            request.oriented_box.extent.CopyFrom(types_pb2.Vector3(x=size[0], y=size[1], z=size[2]))
            request.oriented_box.rotation.extend(draw(parts["rotation"]))
        elif kind == "sphere":
            request.sphere.center.CopyFrom(types_pb2.Vector3(x=lo[0], y=lo[1], z=lo[2]))
            request.sphere.radius = size[0]
        else:
            request.point.CopyFrom(types_pb2.Vector3(x=lo[0], y=lo[1], z=lo[2]))
        return draw(valid_id_ref()), request
    if kind == "box":
        request.box.min.CopyFrom(draw(vector3()))
        request.box.max.CopyFrom(draw(vector3()))
    elif kind == "oriented_box":
        request.oriented_box.center.CopyFrom(draw(vector3()))
        request.oriented_box.extent.CopyFrom(draw(vector3()))
        request.oriented_box.rotation.extend(draw(rotation_values()))
    elif kind == "sphere":
        request.sphere.center.CopyFrom(draw(vector3()))
        request.sphere.radius = draw(parts["radius"])
    elif kind == "point":
        request.point.CopyFrom(draw(vector3()))
    return draw(id_ref()), request


@dataclass(frozen=True)
class FrameRecipe:
    id_ref: tuple
    color: ImageRecipe | None      # None: no colour image
    depth: ImageRecipe | None
    pose: list[float] | None       # None: no camera_to_world
    has_frame: bool
    return_labels: bool
    options: segmentation_pb2.SegmentOptions | None
    sequence: int
    timestamp_ns: int


@functools.lru_cache(maxsize=None)
def frame_recipe() -> st.SearchStrategy[FrameRecipe]:
    maybe = lambda strategy: weighted((strategy, 4), (st.none(), 1))  # noqa: E731
    sequences = st.one_of(st.just(0), st.integers(1, 20), u64())
    return st.builds(FrameRecipe, id_ref(), maybe(image_recipe()), maybe(image_recipe(depth=True)),
                     maybe(pose_values()), st.sampled_from([True] * 15 + [False]), st.booleans(),
                     weighted((st.none(), 2), (segment_options(), 1)), sequences, i64())


@functools.lru_cache(maxsize=None)
def valid_frame_recipe() -> st.SearchStrategy[FrameRecipe]:
    """A frame a correct client sends to one of its sessions (random content and pose)."""
    return st.builds(FrameRecipe, valid_id_ref(), valid_image_recipe(), valid_image_recipe(depth=True),
                     weighted((valid_pose_values(), 3), (st.none(), 1)),
                     st.just(True), st.booleans(), st.one_of(st.none(), valid_segment_options()),
                     st.one_of(st.just(0), st.integers(1, 2**40)), st.integers(0, I64_MAX))


@functools.lru_cache(maxsize=None)
def any_frame_recipe() -> st.SearchStrategy[FrameRecipe]:
    """Half valid frames, half hostile ones."""
    return st.one_of(valid_frame_recipe(), frame_recipe())


def build_frame(recipe: FrameRecipe, session_id: str) -> mapping_pb2.IntegrateFrameRequest:
    request = mapping_pb2.IntegrateFrameRequest(session_id=session_id, return_labels=recipe.return_labels)
    if recipe.has_frame:
        request.frame.SetInParent()
        request.frame.sequence = recipe.sequence
        request.frame.timestamp_ns = recipe.timestamp_ns
        if recipe.color is not None:
            request.frame.color.CopyFrom(build_image(recipe.color))
        if recipe.depth is not None:
            request.frame.depth.CopyFrom(build_image(recipe.depth, depth=True))
    if recipe.pose is not None:
        request.camera_to_world.matrix.extend(recipe.pose)
    if recipe.options is not None:
        request.segment_options.CopyFrom(recipe.options)
    return request


@dataclass(frozen=True)
class SegmentRecipe:
    image: ImageRecipe | None
    options: segmentation_pb2.SegmentOptions | None
    sequence: int
    timestamp_ns: int


@functools.lru_cache(maxsize=None)
def valid_segment_recipe() -> st.SearchStrategy[SegmentRecipe]:
    return st.builds(SegmentRecipe, valid_image_recipe((40, 30)), st.one_of(st.none(), valid_segment_options()),
                     st.integers(0, 2**40), st.integers(0, I64_MAX))


@functools.lru_cache(maxsize=None)
def any_segment_recipe() -> st.SearchStrategy[SegmentRecipe]:
    return st.one_of(valid_segment_recipe(), segment_recipe())


@functools.lru_cache(maxsize=None)
def segment_recipe() -> st.SearchStrategy[SegmentRecipe]:
    images = weighted((image_recipe((40, 30)), 3), (st.none(), 1))
    return st.builds(SegmentRecipe, images, weighted((st.none(), 1), (segment_options(), 2)), u64(), i64())


def build_segment(recipe: SegmentRecipe) -> segmentation_pb2.SegmentRequest:
    request = segmentation_pb2.SegmentRequest(sequence=recipe.sequence, timestamp_ns=recipe.timestamp_ns)
    if recipe.image is not None:
        request.image.CopyFrom(build_image(recipe.image))
    if recipe.options is not None:
        request.options.CopyFrom(recipe.options)
    return request
