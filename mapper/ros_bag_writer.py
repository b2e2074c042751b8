"""Write ROS 2 bags (.mcap or .db3) with `rosbags`: images, CameraInfo, TF, semantic clouds.

Why: `matmap export-bag` gives the labelled result back in the robot's own format, so RViz or
Foxglove can play it next to the input; tests build their input bags with the same writer.
Messages use the ROS 2 Humble definitions (embedded in the bag). Point clouds are
sensor_msgs/PointCloud2 with fields x, y, z (float32, metres, in the world frame), rgb (float32
holding packed 0x00RRGGBB, the PCL/RViz convention), label (uint8 class index) and confidence
(float32 max posterior); point_step 24 bytes, little-endian, one row.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from matmap.mapper.geometry import Intrinsics
from matmap.mapper.tf_tree import tq_from_matrix
from matmap.mapper.undistort import Distortion

# PointField datatypes (sensor_msgs/PointField)
UINT8, FLOAT32 = 2, 7
CLOUD_FIELDS = (("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("rgb", 12, FLOAT32),
                ("confidence", 16, FLOAT32), ("label", 20, UINT8))
POINT_STEP = 24
CLOUD_DTYPE = np.dtype({"names": ["x", "y", "z", "rgb", "confidence", "label"],
                        "formats": ["<f4", "<f4", "<f4", "<u4", "<f4", "u1"],
                        "offsets": [0, 4, 8, 12, 16, 20], "itemsize": POINT_STEP})
_IMAGE_ENCODINGS = {"rgb8": (3, np.uint8), "bgr8": (3, np.uint8), "mono8": (1, np.uint8),
                    "16UC1": (1, np.uint16), "32FC1": (1, np.float32)}


def typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_HUMBLE)


class BagWriter:
    """A new bag at `path` (a folder, as rosbag2 writes; storage "mcap" or "sqlite3")."""

    def __init__(self, path: str | Path, storage: str = "mcap") -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugins = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3, "db3": StoragePlugin.SQLITE3}
        if storage not in plugins:
            raise ValueError(f"storage must be one of {sorted(plugins)}, got {storage!r}")
        self.path = Path(path)
        self.store = typestore()
        self.types = self.store.types
        self._writer = Writer(self.path, version=9, storage_plugin=plugins[storage])
        self._writer.open()
        self._conns: dict[str, object] = {}

    # ------------------------------------------------------------------ plumbing
    def _conn(self, topic: str, msgtype: str):
        if topic not in self._conns:
            self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=self.store)
        return self._conns[topic]

    def _header(self, stamp_ns: int, frame_id: str):
        t = self.types
        return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](
            sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)), frame_id=frame_id)

    def write(self, topic: str, msgtype: str, msg, stamp_ns: int) -> None:
        self._writer.write(self._conn(topic, msgtype), int(stamp_ns), self.store.serialize_cdr(msg, msgtype))

    def custom_data(self, key: str, value: str) -> None:
        """A key/value string in the bag's metadata.yaml (custom_data)."""
        self._writer.set_custom_data(key, value)

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.close()
        else:
            self._writer.close()

    # ------------------------------------------------------------------ messages
    def image(self, topic: str, stamp_ns: int, frame_id: str, array: np.ndarray, encoding: str) -> None:
        channels, dtype = _IMAGE_ENCODINGS[encoding]
        a = np.ascontiguousarray(array, np.dtype(dtype).newbyteorder("<"))
        h, w = a.shape[:2]
        msg = self.types["sensor_msgs/msg/Image"](
            header=self._header(stamp_ns, frame_id), height=h, width=w, encoding=encoding, is_bigendian=0,
            step=w * channels * a.itemsize, data=np.frombuffer(a.tobytes(), np.uint8))
        self.write(topic, "sensor_msgs/msg/Image", msg, stamp_ns)

    def compressed_image(self, topic: str, stamp_ns: int, frame_id: str, array: np.ndarray, fmt: str) -> None:
        """A sensor_msgs/CompressedImage: fmt "jpeg" / "png" for RGB colour, or "16UC1; compressedDepth png"
        for uint16 depth (the compressed_depth_image_transport layout: 12-byte header + PNG)."""
        import cv2

        if "compresseddepth" in fmt.lower():
            ok, buf = cv2.imencode(".png", np.ascontiguousarray(array, np.uint16))
            data = b"\x00" * 12 + buf.tobytes()
        else:
            ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", np.ascontiguousarray(array[:, :, ::-1]))
            data = buf.tobytes()
        if not ok:
            raise ValueError(f"cannot encode {fmt}")
        msg = self.types["sensor_msgs/msg/CompressedImage"](header=self._header(stamp_ns, frame_id), format=fmt,
                                                           data=np.frombuffer(data, np.uint8))
        self.write(topic, "sensor_msgs/msg/CompressedImage", msg, stamp_ns)

    def camera_info(self, topic: str, stamp_ns: int, frame_id: str, k: Intrinsics,
                    distortion: Distortion | None = None) -> None:
        t = self.types
        K = k.matrix()
        P = np.hstack([K, np.zeros((3, 1))])
        msg = t["sensor_msgs/msg/CameraInfo"](
            header=self._header(stamp_ns, frame_id), height=k.height, width=k.width,
            distortion_model=distortion.model if distortion else "plumb_bob",
            d=np.asarray(distortion.coefficients if distortion else [0.0] * 5, np.float64),
            k=K.reshape(9).astype(np.float64), r=np.eye(3).reshape(9), p=P.reshape(12).astype(np.float64),
            binning_x=0, binning_y=0,
            roi=t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
        self.write(topic, "sensor_msgs/msg/CameraInfo", msg, stamp_ns)

    def transform(self, stamp_ns: int, parent: str, child: str, matrix, *, static: bool = False) -> None:
        """The pose of `child` in `parent` (T_parent_child) on /tf or /tf_static."""
        t = self.types
        trans, quat = tq_from_matrix(matrix)
        stamped = t["geometry_msgs/msg/TransformStamped"](
            header=self._header(stamp_ns, parent), child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=float(trans[0]), y=float(trans[1]), z=float(trans[2])),
                rotation=t["geometry_msgs/msg/Quaternion"](x=float(quat[0]), y=float(quat[1]), z=float(quat[2]),
                                                           w=float(quat[3]))))
        self.write("/tf_static" if static else "/tf", "tf2_msgs/msg/TFMessage",
                   t["tf2_msgs/msg/TFMessage"](transforms=[stamped]), stamp_ns)

    def cloud(self, topic: str, stamp_ns: int, frame_id: str, centers: np.ndarray, colors: np.ndarray,
              labels: np.ndarray, confidence: np.ndarray) -> None:
        """A semantic PointCloud2 (fields in CLOUD_FIELDS)."""
        t = self.types
        n = int(len(labels))
        points = np.zeros(n, CLOUD_DTYPE)
        centers = np.asarray(centers, np.float32).reshape(n, 3)
        points["x"], points["y"], points["z"] = centers[:, 0], centers[:, 1], centers[:, 2]
        rgb = np.asarray(colors, np.uint32).reshape(n, 3)
        points["rgb"] = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
        points["confidence"] = np.asarray(confidence, np.float32)
        points["label"] = np.asarray(labels, np.uint8)
        fields = [t["sensor_msgs/msg/PointField"](name=name, offset=offset, datatype=dtype, count=1)
                  for name, offset, dtype in CLOUD_FIELDS]
        msg = t["sensor_msgs/msg/PointCloud2"](
            header=self._header(stamp_ns, frame_id), height=1, width=n, fields=fields, is_bigendian=False,
            point_step=POINT_STEP, row_step=POINT_STEP * n, data=np.frombuffer(points.tobytes(), np.uint8),
            is_dense=True)
        self.write(topic, "sensor_msgs/msg/PointCloud2", msg, stamp_ns)


def cloud_arrays(msg) -> dict[str, np.ndarray]:
    """A semantic PointCloud2 (as written by BagWriter.cloud) back as arrays: centers float32
    [N,3], colors uint8 [N,3], labels uint8 [N], confidence float32 [N]."""
    names = {f.name: (int(f.offset), int(f.datatype)) for f in msg.fields}
    want = {name: (offset, dtype) for name, offset, dtype in CLOUD_FIELDS}
    if names != want or int(msg.point_step) != POINT_STEP:
        raise ValueError(f"not a matmap semantic cloud: fields {names}, point_step {msg.point_step}")
    n = int(msg.width) * int(msg.height)
    points = np.frombuffer(np.asarray(msg.data, np.uint8).tobytes(), CLOUD_DTYPE, count=n)
    rgb = points["rgb"].astype(np.uint32)
    colors = np.stack([(rgb >> 16) & 255, (rgb >> 8) & 255, rgb & 255], axis=1).astype(np.uint8)
    return {"centers": np.stack([points["x"], points["y"], points["z"]], axis=1).astype(np.float32),
            "colors": colors, "labels": points["label"].copy(), "confidence": points["confidence"].copy()}


def read_clouds(path: str | Path, topic: str = "/matmap/map") -> list[dict[str, np.ndarray]]:
    """Every semantic cloud on `topic` of a bag, in order (see cloud_arrays)."""
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(path)], default_typestore=typestore()) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [cloud_arrays(reader.deserialize(raw, c.msgtype)) for c, _, raw in reader.messages(connections=conns)]
