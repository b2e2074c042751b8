"""Client-side frame encoding (numpy in, `matmap.v1.Image` out) and label decoding.

Raw encodings (RGB8, BGR8, MONO8 colour; DEPTH_16UC1, DEPTH_32FC1 depth; LABELS_8UC1 labels)
need numpy only. PNG/JPEG encoding and PNG label decoding use opencv when it is installed
(`pip install 'matmap-client[codecs]'`); without it, send a file you already have with
`image_file(data, encoding)` (the server reads the size from the file header).
This is the one copy: the server's matmap.service.frames re-exports these.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from matmap.v1 import types_pb2

E = types_pb2.Encoding


def _cv2():
    try:
        import cv2
    except ImportError as exc:  # the light client: numpy only
        raise RuntimeError("PNG/JPEG needs opencv: pip install 'matmap-client[codecs]' "
                           "(or send raw RGB8 / DEPTH_16UC1, or an encoded file via image_file())") from exc
    return cv2


def encoding_name(value: int) -> str:
    try:
        return E.Name(value)
    except ValueError:
        return f"unknown({value})"


def image_file(data: bytes, encoding: "types_pb2.Encoding") -> types_pb2.Image:
    """An already encoded PNG or JPEG file as an Image (no decoding here)."""
    if encoding not in (E.ENCODING_PNG, E.ENCODING_JPEG):
        raise ValueError(f"image_file takes PNG or JPEG bytes, not {encoding_name(encoding)}")
    return types_pb2.Image(encoding=encoding, data=bytes(data))


def color_image(rgb: np.ndarray, encoding: "types_pb2.Encoding" = E.ENCODING_RGB8, jpeg_quality: int = 90) -> types_pb2.Image:
    """An RGB uint8 [H, W, 3] array as RGB8, BGR8, PNG or JPEG."""
    rgb = np.ascontiguousarray(rgb, np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"colour must be uint8 [H, W, 3], got shape {rgb.shape}")
    height, width = rgb.shape[:2]
    if encoding == E.ENCODING_RGB8:
        data = rgb.tobytes()
    elif encoding == E.ENCODING_BGR8:
        data = np.ascontiguousarray(rgb[:, :, ::-1]).tobytes()
    elif encoding in (E.ENCODING_PNG, E.ENCODING_JPEG):
        cv2 = _cv2()
        ext, params = (".png", []) if encoding == E.ENCODING_PNG else (".jpg", [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
        if not ok:
            raise ValueError("image encoding failed")
        data = buf.tobytes()
    else:
        raise ValueError(f"{encoding_name(encoding)} is not a colour encoding")
    return types_pb2.Image(width=width, height=height, encoding=encoding, data=data)


def depth_image(depth: np.ndarray, encoding: Optional["types_pb2.Encoding"] = None,
                depth_scale: float = 1000.0) -> types_pb2.Image:
    """Depth as DEPTH_16UC1 (uint16 input or metres * depth_scale), DEPTH_32FC1 or 16-bit PNG.

    float input defaults to DEPTH_32FC1 (metres), uint16 input to DEPTH_16UC1 (raw units).
    """
    depth = np.asarray(depth)
    height, width = depth.shape
    if encoding is None:
        encoding = E.ENCODING_DEPTH_16UC1 if depth.dtype == np.uint16 else E.ENCODING_DEPTH_32FC1
    if encoding == E.ENCODING_DEPTH_32FC1:
        data = np.ascontiguousarray(depth, "<f4").tobytes()
        return types_pb2.Image(width=width, height=height, encoding=encoding, data=data)
    raw = depth if depth.dtype == np.uint16 else \
        np.clip(np.nan_to_num(depth) * depth_scale, 0, 65535).round().astype(np.uint16)
    if encoding == E.ENCODING_DEPTH_16UC1:
        data = np.ascontiguousarray(raw, "<u2").tobytes()
    elif encoding == E.ENCODING_PNG:
        ok, buf = _cv2().imencode(".png", raw)
        if not ok:
            raise ValueError("PNG encoding failed")
        data = buf.tobytes()
    else:
        raise ValueError(f"{encoding_name(encoding)} is not a depth encoding")
    return types_pb2.Image(width=width, height=height, encoding=encoding, data=data, depth_scale=depth_scale)


def decode_labels(image: types_pb2.Image) -> np.ndarray:
    """A label map from the server (LABELS_8UC1 or PNG) as uint8 [H, W]."""
    if image.encoding == E.ENCODING_PNG:
        cv2 = _cv2()
        array = cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if array is None:
            raise ValueError("undecodable label PNG")
        return array
    return np.frombuffer(image.data, np.uint8).reshape(image.height, image.width)
