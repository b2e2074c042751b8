"""Build small ROS 2 bags with rosbags itself: an RGB-D sequence as colour + depth Images,
CameraInfo and a TF chain (map -> base_link moving, base_link -> camera_link ->
camera_color_optical_frame static), as a RealSense driver records them."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from matmap.mapper.ros_bag_writer import BagWriter
from matmap.mapper.tf_tree import invert

WORLD, BASE, LINK, OPTICAL = "map", "base_link", "camera_link", "camera_color_optical_frame"
# camera_link (x forward, y left, z up) -> optical frame (x right, y down, z forward), REP 103
LINK_TO_OPTICAL = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], np.float64)
BASE_TO_LINK = np.array([[1, 0, 0, 0.10], [0, 1, 0, 0.02], [0, 0, 1, 0.35], [0, 0, 0, 1]], np.float64)
T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 33_333_333


def stamp(i: int) -> int:
    return T0_NS + i * PERIOD_NS


def write_rgbd_bag(path: Path, frames, intrinsics, *, storage: str = "mcap", depth_encoding: str = "16UC1",
                   color_encoding: str = "rgb8", distortion=None, tf: bool = True, skew_ns: int = 0,
                   compressed: bool = False,
                   color_topic: str = "/camera/color/image_raw",
                   depth_topic: str = "/camera/aligned_depth_to_color/image_raw") -> Path:
    """frames: SequenceFrame-like (rgb, depth_m, camera_to_world). The optical frame's pose in
    map is camera_to_world; base_link's pose is derived so that the chain composes back to it.
    skew_ns: colour stamps are this much later than depth stamps (sync tests)."""
    chain = BASE_TO_LINK @ LINK_TO_OPTICAL
    with BagWriter(path, storage=storage) as bag:
        if tf:
            bag.transform(stamp(0), BASE, LINK, BASE_TO_LINK, static=True)
            bag.transform(stamp(0), LINK, OPTICAL, LINK_TO_OPTICAL, static=True)
        for i, f in enumerate(frames):
            t = stamp(i)
            rgb = np.asarray(f.rgb)
            color = {"rgb8": rgb, "bgr8": rgb[:, :, ::-1], "mono8": rgb[:, :, 0]}[color_encoding]
            if compressed:  # image_transport "compressed" / "compressedDepth" topics
                bag.compressed_image(color_topic + "/compressed", t + skew_ns, OPTICAL, rgb, "png")
            else:
                bag.image(color_topic, t + skew_ns, OPTICAL, color, color_encoding)
            if depth_encoding == "16UC1":
                depth = np.clip(np.rint(np.asarray(f.depth_m, np.float64) * 1000.0), 0, 65535).astype(np.uint16)
            else:
                depth = np.asarray(f.depth_m, np.float32)
            if compressed:
                bag.compressed_image(depth_topic + "/compressedDepth", t, OPTICAL, depth, "16UC1; compressedDepth png")
            else:
                bag.image(depth_topic, t, OPTICAL, depth, depth_encoding)
            bag.camera_info(depth_topic.rsplit("/", 1)[0] + "/camera_info", t, OPTICAL, intrinsics, distortion)
            if tf and f.camera_to_world is not None:
                bag.transform(t, WORLD, BASE, np.asarray(f.camera_to_world, np.float64) @ invert(chain))
    return path
