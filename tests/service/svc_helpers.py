"""Helpers shared by the service tests (plain module: conftest names collide across folders)."""
from __future__ import annotations

import socket

import numpy as np

from svc_tiny_model import palette_image
from matmap.service.config import Settings
from matmap.service.launch import start_local

WIDTH, HEIGHT = 80, 60
INTRINSICS = {"width": WIDTH, "height": HEIGHT, "fx": 70.0, "fy": 70.0, "cx": 39.5, "cy": 29.5}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def make_settings(model_dir, snapshot_dir, **overrides) -> Settings:
    values = dict(host="127.0.0.1", port=0, metrics_port=free_port(), model_dir=model_dir,
                  snapshot_dir=snapshot_dir, working_width=64, working_height=48, log_json=True,
                  drain_grace_s=5.0, drain_notice_s=0.0, intra_op_threads=1)
    values.update(overrides)
    return Settings(**values)


def start_server(settings: Settings, **kw):
    """(server, port), the model loading in the background (service.launch.start_local)."""
    return start_local(settings, **kw)


def wall_frame(class_index: int, depth_m: float = 1.0):
    """(rgb uint8 [H,W,3], depth uint16 mm [H,W]) of a flat wall of one material."""
    rgb = palette_image(class_index, HEIGHT, WIDTH)
    depth = np.full((HEIGHT, WIDTH), int(round(depth_m * 1000)), np.uint16)
    return rgb, depth


def translation(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = (x, y, z)
    return pose
