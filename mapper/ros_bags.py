"""Read RGB-D sequences from ROS 2 bags (.mcap, .db3 or a rosbag2 folder) with `rosbags`.

Why: robot data lives in bags; this turns one into the same `SequenceFrame`s the folder
reader (mapper.sequences) yields, so `matmap map BAG` and the mapper need no ROS install.

What is read:
- colour: a sensor_msgs/Image topic, encodings rgb8, bgr8, rgba8, bgra8, mono8, or a
  sensor_msgs/CompressedImage (jpeg / png, image_transport "compressed");
- depth: a sensor_msgs/Image topic, 16UC1 (or mono16) in millimetres (depth_scale 1000, the
  ROS rule) or 32FC1 in metres, or a CompressedImage "16UC1; compressedDepth" (the
  compressed_depth_image_transport PNG; its 32FC1 form is refused); 0 / NaN / negative = invalid. Depth registered to the colour
  camera (e.g. aligned_depth_to_color); a colour image of another size is resized to the
  depth size as the folder reader does;
- sensor_msgs/CameraInfo of the depth topic (K, distortion_model + D). A distorted camera
  (plumb_bob, rational_polynomial) is rectified to K here (mapper.undistort);
- /tf and /tf_static (tf2_msgs/TFMessage): the camera pose is the chain from `world_frame`
  to `camera_frame` (mapper.tf_tree) at the depth image's stamp. camera_frame defaults to the
  depth image's header.frame_id (an optical frame: x right, y down, z forward, the mapper's
  convention), world_frame to the root of its TF tree.
Time sync: each depth image takes the colour image with the nearest header stamp within
`tolerance_s`; frames without a colour match or (when the bag has TF) without a pose are
skipped and listed in `BagSequence.skipped` with the reason. A bag without TF has no poses
(`has_poses` False: the map command uses server odometry).
"""
from __future__ import annotations

from bisect import bisect_left
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from matmap.mapper.geometry import Intrinsics, depth_to_metres
from matmap.mapper.sequences import SequenceFrame
from matmap.mapper.tf_tree import TfLookupError, TfTree
from matmap.mapper.undistort import Distortion, distortion, rectify_color, rectify_depth

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF = "tf2_msgs/msg/TFMessage"
COLOR_ENCODINGS = {"rgb8", "bgr8", "rgba8", "bgra8", "mono8"}
DEPTH_ENCODINGS = {"16uc1", "mono16", "32fc1"}


class BagError(ValueError):
    """The bag cannot be read as an RGB-D sequence; the message says what to pass or fix."""


def is_bag(path: str | Path) -> bool:
    """A .mcap / .db3 file, or a rosbag2 folder (metadata.yaml)."""
    p = Path(path)
    return (p.is_file() and p.suffix in (".mcap", ".db3")) or (p.is_dir() and (p / "metadata.yaml").is_file())


def stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def image_array(msg) -> np.ndarray:
    """The pixels of a sensor_msgs/Image as numpy (rows with padding (step) cropped, byte order fixed)."""
    enc = msg.encoding.lower()
    channels, dtype = {"rgb8": (3, np.uint8), "bgr8": (3, np.uint8), "rgba8": (4, np.uint8),
                       "bgra8": (4, np.uint8), "mono8": (1, np.uint8), "16uc1": (1, np.uint16),
                       "mono16": (1, np.uint16), "32fc1": (1, np.float32)}.get(enc, (None, None))
    if channels is None:
        raise BagError(f"image encoding {msg.encoding!r} is not supported "
                       f"(colour: {sorted(COLOR_ENCODINGS)}; depth: 16UC1 mm, 32FC1 m)")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * channels * np.dtype(dtype).itemsize
    data = np.asarray(msg.data, np.uint8)
    if step < row or data.size < step * h:
        raise BagError(f"image {w}x{h} {msg.encoding}: step {step} and {data.size} bytes are too short")
    rows = data[:step * h].reshape(h, step)[:, :row]
    order = ">" if msg.is_bigendian else "<"
    array = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(order)).astype(dtype)
    return array.reshape(h, w, channels) if channels > 1 else array.reshape(h, w)


def _compressed_kind(msg) -> str:
    """'depth16' for "16UC1; compressedDepth ...", 'depth32' for its 32FC1 form, else 'color'."""
    fmt = msg.format.lower()
    if "compresseddepth" in fmt:
        return "depth32" if fmt.startswith("32fc1") else "depth16"
    return "color"


COMPRESSED_DEPTH_HEADER = 12  # compressed_depth_image_transport ConfigHeader: int32 format + float32[2]


def _decode_compressed(msg, flags: int) -> np.ndarray:
    data = np.asarray(msg.data, np.uint8)
    if _compressed_kind(msg) != "color":
        data = data[COMPRESSED_DEPTH_HEADER:]
    array = cv2.imdecode(data, flags)
    if array is None:
        raise BagError(f"CompressedImage ({msg.format!r}): undecodable data")
    return array


def color_rgb(msg) -> np.ndarray:
    if not hasattr(msg, "encoding"):  # CompressedImage
        bgr = _decode_compressed(msg, cv2.IMREAD_COLOR)
        return np.ascontiguousarray(bgr[:, :, ::-1])
    a = image_array(msg)
    enc = msg.encoding.lower()
    if enc == "mono8":
        return np.repeat(a[:, :, None], 3, axis=2)
    if enc == "bgr8":
        return np.ascontiguousarray(a[:, :, ::-1])
    if enc == "bgra8":
        return np.ascontiguousarray(a[:, :, 2::-1])
    if enc == "rgba8":
        return np.ascontiguousarray(a[:, :, :3])
    if enc == "rgb8":
        return a
    raise BagError(f"colour topic has encoding {msg.encoding!r}; use one of {sorted(COLOR_ENCODINGS)}")


def depth_metres(msg) -> np.ndarray:
    if not hasattr(msg, "encoding"):  # CompressedImage, compressedDepth
        if _compressed_kind(msg) != "depth16":
            raise BagError(f"CompressedImage format {msg.format!r} is not 16UC1 compressedDepth (32FC1 compressedDepth "
                           "is quantised: record 16UC1 or raw 32FC1)")
        raw = _decode_compressed(msg, cv2.IMREAD_UNCHANGED)
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise BagError(f"compressedDepth PNG must be 16-bit grey, got {raw.dtype} {raw.shape}")
        return depth_to_metres(raw, 1000.0)
    enc = msg.encoding.lower()
    if enc not in DEPTH_ENCODINGS:
        raise BagError(f"depth topic has encoding {msg.encoding!r}; use 16UC1 (mm) or 32FC1 (m)")
    a = image_array(msg)
    return depth_to_metres(a, 1000.0)  # 16UC1: millimetres (REP 118); 32FC1: metres


@dataclass
class CameraModel:
    intrinsics: Intrinsics
    distortion: Distortion | None
    frame_id: str


def camera_model(msg) -> CameraModel:
    k = np.asarray(msg.k, np.float64).reshape(3, 3)
    try:
        intr = Intrinsics.from_matrix(k, int(msg.width), int(msg.height))
        dist = distortion(msg.distortion_model, np.asarray(msg.d, np.float64))
    except ValueError as exc:
        raise BagError(f"CameraInfo: {exc}") from None
    return CameraModel(intr, dist, msg.header.frame_id)


@dataclass
class _Entry:
    stamp: int       # header stamp (ns)
    log_time: int    # bag timestamp (ns), for random access
    rank: int        # index among this topic's messages with the same log time


class BagSequence:
    """Frames of one bag; images are read lazily (one random access per image). Close it (or use
    `with`) to release the bag."""

    kind = "rosbag2"

    def __init__(self, path: Path, reader, color_conn, depth_conn, entries: list[tuple[_Entry, _Entry]],
                 poses: list, camera: CameraModel, world_frame: str | None, camera_frame: str,
                 skipped: list[str]) -> None:
        self.root, self._reader = path, reader
        self._color, self._depth = color_conn, depth_conn
        self.entries, self.poses, self.camera = entries, poses, camera
        self.intrinsics, self.depth_scale = camera.intrinsics, 1000.0
        self.world_frame, self.camera_frame, self.skipped = world_frame, camera_frame, skipped

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def has_poses(self) -> bool:
        return bool(self.poses) and all(p is not None for p in self.poses)

    def stamp_ns(self, i: int) -> int:
        """Frame i's depth header stamp, exact (SequenceFrame.timestamp is float seconds)."""
        return self.entries[i][1].stamp

    def _message(self, conn, entry: _Entry):
        for rank, (c, _, raw) in enumerate(self._reader.messages(connections=[conn], start=entry.log_time,
                                                                 stop=entry.log_time + 1)):
            if rank == entry.rank:
                return self._reader.deserialize(raw, c.msgtype)
        raise BagError(f"{self.root}: message at {entry.log_time} vanished from topic {conn.topic}")

    def __getitem__(self, i: int) -> SequenceFrame:
        color_entry, depth_entry = self.entries[i]
        depth = depth_metres(self._message(self._depth, depth_entry))
        rgb = color_rgb(self._message(self._color, color_entry))
        k = self.intrinsics
        if depth.shape != (k.height, k.width):
            raise BagError(f"{self.root}: depth image {i} is {depth.shape[1]}x{depth.shape[0]} but its "
                           f"CameraInfo says {k.width}x{k.height}")
        if rgb.shape[:2] != depth.shape:
            rgb = cv2.resize(rgb, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA)
        if self.camera.distortion is not None:
            K = k.matrix()
            depth = rectify_depth(depth, K, self.camera.distortion)
            rgb = rectify_color(rgb, K, self.camera.distortion)
        pose = self.poses[i]
        return SequenceFrame(rgb=np.ascontiguousarray(rgb), depth_m=depth,
                             camera_to_world=None if pose is None else pose.copy(),
                             timestamp=depth_entry.stamp / 1e9, index=i)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def __enter__(self) -> "BagSequence":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_HUMBLE)


def _pick(conns: dict, wanted: str | None, role: str, candidates: list[str]) -> str:
    if wanted:
        if wanted not in conns:
            raise BagError(f"{role} topic {wanted!r} is not in the bag (image topics: {sorted(candidates)})")
        return wanted
    if len(candidates) != 1:
        raise BagError(f"cannot choose the {role} topic among {sorted(candidates)}; pass it "
                       f"(--{role}-topic)")
    return candidates[0]


def _index(reader, conn) -> tuple[list[_Entry], str]:
    """Header stamps of one image topic and its first message's encoding."""
    entries: list[_Entry] = []
    first_encoding = ""
    last_log, rank = None, 0
    for c, log_time, raw in reader.messages(connections=[conn]):
        msg = reader.deserialize(raw, c.msgtype)
        rank = rank + 1 if log_time == last_log else 0
        last_log = log_time
        entries.append(_Entry(stamp_ns(msg.header), int(log_time), rank))
        if not first_encoding:
            kind = _compressed_kind(msg) if c.msgtype == COMPRESSED else ""
            first_encoding = {"depth16": "16uc1", "depth32": "32fc1-compressed", "color": "rgb8"}.get(
                kind, getattr(msg, "encoding", "").lower())
    return entries, first_encoding


def open_bag(path: str | Path, *, color_topic: str | None = None, depth_topic: str | None = None,
             camera_info_topic: str | None = None, world_frame: str | None = None,
             camera_frame: str | None = None, tolerance_s: float = 0.02) -> BagSequence:
    """Open a ROS 2 bag as an RGB-D sequence (see the module docstring for the rules)."""
    from rosbags.highlevel import AnyReader

    path = Path(path)
    if not path.exists():
        raise BagError(f"bag {path} does not exist")
    tolerance_ns = int(round(tolerance_s * 1e9))
    reader = AnyReader([path], default_typestore=_typestore())
    try:
        reader.open()
    except Exception as exc:  # rosbags raises several types for unreadable bags
        raise BagError(f"{path}: not a readable ROS 2 bag ({type(exc).__name__}: {exc})") from None
    try:
        return _open(path, reader, color_topic, depth_topic, camera_info_topic, world_frame, camera_frame,
                     tolerance_ns)
    except BaseException:
        reader.close()
        raise


def _open(path, reader, color_topic, depth_topic, camera_info_topic, world_frame, camera_frame, tolerance_ns):
    conns = {c.topic: c for c in reader.connections}
    images = [t for t, c in conns.items() if c.msgtype in (IMAGE, COMPRESSED)]
    indexed = {}
    for topic in images if not (color_topic and depth_topic) else [color_topic, depth_topic]:
        if topic in conns:
            indexed[topic] = _index(reader, conns[topic])
    depth_like = [t for t in images if t in indexed and indexed[t][1] in DEPTH_ENCODINGS]
    color_like = [t for t in images if t in indexed and indexed[t][1] in COLOR_ENCODINGS]
    depth_topic = _pick(conns, depth_topic, "depth", depth_like)
    color_topic = _pick(conns, color_topic, "color", color_like)
    depth_entries, depth_encoding = indexed[depth_topic]
    color_entries, _ = indexed[color_topic]
    if not depth_entries or not color_entries:
        raise BagError(f"{path}: topic {depth_topic if not depth_entries else color_topic} has no messages")
    if depth_encoding not in DEPTH_ENCODINGS:
        raise BagError(f"depth topic {depth_topic} has encoding {depth_encoding!r}; use 16UC1 (mm) or 32FC1 (m)")

    infos = [t for t, c in conns.items() if c.msgtype == CAMERA_INFO]
    if camera_info_topic is None:
        base = depth_topic
        for suffix in ("/compressedDepth", "/compressed"):  # image_transport sub-topics
            base = base[:-len(suffix)] if base.endswith(suffix) else base
        sibling = base.rsplit("/", 1)[0] + "/camera_info"
        camera_info_topic = sibling if sibling in infos else (infos[0] if len(infos) == 1 else None)
        if camera_info_topic is None:
            raise BagError(f"{path}: no CameraInfo beside {depth_topic} (CameraInfo topics: {infos}); "
                           "pass --camera-info-topic")
    elif camera_info_topic not in infos:
        raise BagError(f"CameraInfo topic {camera_info_topic!r} is not in the bag (CameraInfo topics: {infos})")
    camera = None
    for c, _, raw in reader.messages(connections=[conns[camera_info_topic]]):
        model = camera_model(reader.deserialize(raw, c.msgtype))
        if camera is None:
            camera = model
        elif (model.intrinsics, model.distortion) != (camera.intrinsics, camera.distortion):
            raise BagError(f"{camera_info_topic}: the camera changes during the bag "
                           f"({camera.intrinsics} then {model.intrinsics}); split the bag")
    if camera is None:
        raise BagError(f"{camera_info_topic} has no messages")

    tree, has_tf = TfTree(), False
    tf_conns = [c for c in reader.connections if c.msgtype == TF and c.topic in ("/tf", "/tf_static")]
    for c, _, raw in reader.messages(connections=tf_conns) if tf_conns else ():  # () would read every topic
        for tf in reader.deserialize(raw, c.msgtype).transforms:
            t, q = tf.transform.translation, tf.transform.rotation
            tree.add(tf.header.frame_id, tf.child_frame_id, stamp_ns(tf.header), (t.x, t.y, t.z),
                     (q.x, q.y, q.z, q.w), static=c.topic == "/tf_static")
            has_tf = True

    first_depth = reader.deserialize(next(reader.messages(connections=[conns[depth_topic]]))[2],
                                     conns[depth_topic].msgtype)
    camera_frame = (camera_frame or first_depth.header.frame_id or camera.frame_id).lstrip("/")
    if has_tf:
        if camera_frame not in tree.frames():
            raise BagError(f"camera frame {camera_frame!r} is not in the bag's TF tree "
                           f"(frames: {sorted(tree.frames())}); pass --camera-frame")
        world_frame = (world_frame or tree.root_of(camera_frame)).lstrip("/")
    elif world_frame:
        raise BagError(f"{path}: world frame {world_frame!r} given but the bag has no /tf or /tf_static")

    color_stamps = [e.stamp for e in color_entries]
    order = np.argsort(color_stamps, kind="stable")
    color_sorted = [color_entries[i] for i in order]
    color_stamps = [color_stamps[i] for i in order]
    entries, poses, skipped = [], [], []
    for d in sorted(depth_entries, key=lambda e: e.stamp):
        i = bisect_left(color_stamps, d.stamp)
        near = [j for j in (i - 1, i) if 0 <= j < len(color_stamps)]
        j = min(near, key=lambda j: abs(color_stamps[j] - d.stamp))
        if abs(color_stamps[j] - d.stamp) > tolerance_ns:
            skipped.append(f"depth t={d.stamp / 1e9:.9f}: no colour image within {tolerance_ns / 1e9:g} s")
            continue
        pose = None
        if has_tf:
            try:
                pose = tree.lookup(world_frame, camera_frame, d.stamp, tolerance_ns)
            except TfLookupError as exc:
                skipped.append(f"depth t={d.stamp / 1e9:.9f}: no pose ({exc})")
                continue
        entries.append((color_sorted[j], d))
        poses.append(pose)
    if not entries:
        raise BagError(f"{path}: no frame has a colour image and a pose within {tolerance_ns / 1e9:g} s "
                       f"({len(skipped)} skipped; first: {skipped[0] if skipped else '-'})")
    return BagSequence(path, reader, conns[color_topic], conns[depth_topic], entries, poses, camera,
                       world_frame, camera_frame, skipped)


def open_recording(path: str | Path, **bag_options):
    """A bag (open_bag) or a TUM / Redwood folder (mapper.sequences.open_sequence)."""
    if is_bag(path):
        return open_bag(path, **{k: v for k, v in bag_options.items() if v is not None})
    from matmap.mapper.sequences import open_sequence
    return open_sequence(path)
