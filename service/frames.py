"""Decode and validate `matmap.v1.Image` messages; encode label maps (client frames: matmap.client.images).

Colour comes out as RGB uint8 [H, W, 3]; depth as float32 metres [H, W] with 0 for invalid
pixels (ROS conventions: DEPTH_16UC1 raw / depth_scale, DEPTH_32FC1 metres, 0/NaN invalid).
Every problem raises `InvalidArgument` naming the field (e.g. `frame.depth.data`). PNG/JPEG
sizes are read from the file header and checked against `max_pixels` BEFORE decoding, so a
decompression bomb costs nothing.
"""
from __future__ import annotations

import math
import struct

import cv2
import numpy as np

from matmap.client.images import color_image, decode_labels, depth_image, encoding_name  # noqa: F401  (client side; one copy)
from matmap.service.errors import InvalidArgument
from matmap.v1 import types_pb2

E = types_pb2.Encoding
_RAW_COLOR_CHANNELS = {E.ENCODING_RGB8: 3, E.ENCODING_BGR8: 3, E.ENCODING_MONO8: 1}
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def compressed_size(data: bytes, encoding: int, field: str) -> tuple[int, int]:
    """(width, height) from a PNG IHDR or JPEG SOF header, without decoding pixels."""
    if encoding == E.ENCODING_PNG:
        if len(data) < 24 or not data.startswith(_PNG_MAGIC) or data[12:16] != b"IHDR":
            raise InvalidArgument(f"{field}.data", "not a PNG file (bad signature or IHDR)")
        width, height = struct.unpack(">II", data[16:24])
        return width, height
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        raise InvalidArgument(f"{field}.data", "not a JPEG file (no SOI marker)")
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise InvalidArgument(f"{field}.data", "corrupt JPEG marker stream")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
        if marker in _JPEG_SOF:
            if pos + 9 > len(data):
                break
            height, width = struct.unpack(">HH", data[pos + 5:pos + 9])
            return width, height
        pos += 2 + length
    raise InvalidArgument(f"{field}.data", "JPEG has no frame header (SOF)")


def _check_pixels(width: int, height: int, max_pixels: int, field: str) -> None:
    if width <= 0 or height <= 0:
        raise InvalidArgument(field, f"image size {width}x{height} must be positive")
    if width * height > max_pixels:
        raise InvalidArgument(field, f"{width}x{height} = {width * height} pixels exceeds the limit of {max_pixels}")


def _check_declared(image: types_pb2.Image, width: int, height: int, field: str) -> None:
    if (image.width and image.width != width) or (image.height and image.height != height):
        raise InvalidArgument(field, f"declared {image.width}x{image.height} but the file is {width}x{height}")


def _decode_file(image: types_pb2.Image, field: str, max_pixels: int, flags: int) -> np.ndarray:
    data = bytes(image.data)
    width, height = compressed_size(data, image.encoding, field)
    _check_pixels(width, height, max_pixels, field)
    _check_declared(image, width, height, field)
    array = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if array is None:
        raise InvalidArgument(f"{field}.data", f"undecodable {encoding_name(image.encoding)} data")
    if array.shape[:2] != (height, width):
        raise InvalidArgument(f"{field}.data", "decoded size disagrees with the file header")
    return array


def _raw_view(image: types_pb2.Image, field: str, max_pixels: int, dtype: np.dtype, channels: int) -> np.ndarray:
    width, height = image.width, image.height
    if width == 0 or height == 0:
        raise InvalidArgument(field, f"width and height are required for {encoding_name(image.encoding)}")
    _check_pixels(width, height, max_pixels, field)
    expected = width * height * channels * np.dtype(dtype).itemsize
    if len(image.data) != expected:
        raise InvalidArgument(
            f"{field}.data",
            f"{len(image.data)} bytes, but {width}x{height} {encoding_name(image.encoding)} needs {expected}")
    array = np.frombuffer(image.data, dtype=np.dtype(dtype).newbyteorder("<"))
    return array.reshape((height, width, channels) if channels > 1 else (height, width))


def decode_color(image: types_pb2.Image, field: str, max_pixels: int) -> np.ndarray:
    """RGB uint8 [H, W, 3] from RGB8/BGR8/MONO8 raw bytes or a PNG/JPEG file."""
    if not image.data:
        raise InvalidArgument(f"{field}.data", "empty")
    enc = image.encoding
    if enc in _RAW_COLOR_CHANNELS:
        array = _raw_view(image, field, max_pixels, np.uint8, _RAW_COLOR_CHANNELS[enc])
        if enc == E.ENCODING_RGB8:
            return array
        if enc == E.ENCODING_BGR8:
            return np.ascontiguousarray(array[:, :, ::-1])
        return np.repeat(array[:, :, None], 3, axis=2)
    if enc == E.ENCODING_JPEG:  # 8-bit grey or colour: decoded straight to RGB (no BGR copy to convert)
        return _decode_file(image, field, max_pixels, cv2.IMREAD_COLOR_RGB | cv2.IMREAD_IGNORE_ORIENTATION)
    if enc == E.ENCODING_PNG:
        array = _decode_file(image, field, max_pixels, cv2.IMREAD_UNCHANGED)
        if array.dtype == np.uint16:
            array = (array >> 8).astype(np.uint8)
        if array.ndim == 2:
            return np.repeat(array[:, :, None], 3, axis=2)
        if array.shape[2] == 4:
            return cv2.cvtColor(array, cv2.COLOR_BGRA2RGB)
        return cv2.cvtColor(array, cv2.COLOR_BGR2RGB)
    raise InvalidArgument(f"{field}.encoding",
                          f"{encoding_name(enc)} is not a colour encoding (use RGB8, BGR8, MONO8, PNG or JPEG)")


_F32 = np.finfo(np.float32)


def _depth_scale(image: types_pb2.Image, field: str) -> float:
    scale = image.depth_scale
    if not math.isfinite(scale) or scale <= 0:
        raise InvalidArgument(f"{field}.depth_scale",
                              f"must be a finite value > 0 (raw units per metre, 1000 for mm), got {scale}")
    if not float(_F32.tiny) <= scale <= float(_F32.max):  # the division is in float32: 1e-300 was 0 (inf depth)
        raise InvalidArgument(f"{field}.depth_scale",
                              f"{scale} is outside the float32 range the depth is converted in "
                              f"({float(_F32.tiny):.3g}..{float(_F32.max):.3g}; 1000 for mm)")
    return scale


def decode_depth(image: types_pb2.Image, field: str, max_pixels: int) -> np.ndarray:
    """float32 metres [H, W], 0 where invalid, from DEPTH_16UC1, DEPTH_32FC1 or 16-bit PNG."""
    if not image.data:
        raise InvalidArgument(f"{field}.data", "empty")
    enc = image.encoding
    if enc == E.ENCODING_DEPTH_16UC1:
        scale = _depth_scale(image, field)
        raw = _raw_view(image, field, max_pixels, np.uint16, 1)
        return raw.astype(np.float32) / np.float32(scale)
    if enc == E.ENCODING_DEPTH_32FC1:
        metres = _raw_view(image, field, max_pixels, np.float32, 1).astype(np.float32)
        metres[~np.isfinite(metres) | (metres < 0)] = 0.0
        return metres
    if enc == E.ENCODING_PNG:
        scale = _depth_scale(image, field)
        raw = _decode_file(image, field, max_pixels, cv2.IMREAD_UNCHANGED)
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise InvalidArgument(f"{field}.data", "a depth PNG must be 16-bit single-channel grey")
        return raw.astype(np.float32) / np.float32(scale)
    raise InvalidArgument(f"{field}.encoding",
                          f"{encoding_name(enc)} is not a depth encoding (use DEPTH_16UC1, DEPTH_32FC1 or 16-bit PNG)")


# ----------------------------------------------------------------------------- encoding out
def encode_labels(labels: np.ndarray, encoding: int = E.ENCODING_LABELS_8UC1) -> types_pb2.Image:
    """A label map (uint8 [H, W]) as LABELS_8UC1 raw bytes or a PNG file."""
    height, width = labels.shape
    if encoding in (E.ENCODING_UNSPECIFIED, E.ENCODING_LABELS_8UC1):
        return types_pb2.Image(width=width, height=height, encoding=E.ENCODING_LABELS_8UC1,
                               data=np.ascontiguousarray(labels, np.uint8).tobytes())
    if encoding == E.ENCODING_PNG:
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(labels, np.uint8))
        if not ok:  # pragma: no cover - cv2 does not fail on uint8 grey
            raise RuntimeError("PNG encoding failed")
        return types_pb2.Image(width=width, height=height, encoding=E.ENCODING_PNG, data=buf.tobytes())
    raise InvalidArgument("options.label_encoding",
                          f"{encoding_name(encoding)} is not a label encoding (use LABELS_8UC1 or PNG)")


def encode_mono8(values: np.ndarray) -> types_pb2.Image:
    height, width = values.shape
    return types_pb2.Image(width=width, height=height, encoding=E.ENCODING_MONO8,
                           data=np.ascontiguousarray(values, np.uint8).tobytes())
