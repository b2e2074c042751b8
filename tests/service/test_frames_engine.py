"""Unit level: frame codecs, header size parsing, pose validation, the onnxruntime engine."""
from __future__ import annotations

import cv2
import grpc
import numpy as np
import onnx
import pytest

from svc_fixtures import tiny_model_dir  # noqa: F401 (fixture)
from svc_tiny_model import palette_image

from matmap.v1 import types_pb2
from matmap.service import frames, validation
from matmap.service.errors import InvalidArgument, status_of
from matmap.service.inference import ModelError, SegmenterEngine

E = types_pb2
RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 256, (37, 53, 3), dtype=np.uint8)


@pytest.mark.parametrize("encoding", [E.ENCODING_RGB8, E.ENCODING_BGR8, E.ENCODING_PNG])
def test_colour_round_trip_is_exact(encoding):
    msg = frames.color_image(RGB, encoding)
    np.testing.assert_array_equal(frames.decode_color(msg, "image", 10**7), RGB)


def test_jpeg_and_mono8():
    smooth = cv2.GaussianBlur(RGB, (9, 9), 3)
    decoded = frames.decode_color(frames.color_image(smooth, E.ENCODING_JPEG, jpeg_quality=95), "image", 10**7)
    assert decoded.shape == smooth.shape and np.abs(decoded.astype(int) - smooth).mean() < 4
    grey = RGB[:, :, 0].copy()
    mono = frames.decode_color(types_pb2.Image(width=53, height=37, encoding=E.ENCODING_MONO8, data=grey.tobytes()), "i", 10**7)
    assert mono.shape == (37, 53, 3) and np.array_equal(mono[:, :, 2], grey)


@pytest.mark.parametrize("ext,encoding", [(".png", E.ENCODING_PNG), (".jpg", E.ENCODING_JPEG)])
def test_header_sizes(ext, encoding):
    data = cv2.imencode(ext, RGB)[1].tobytes()
    assert frames.compressed_size(data, encoding, "image") == (53, 37)


def test_depth_round_trips():
    depth_mm = RNG.integers(0, 5000, (20, 30)).astype(np.uint16)
    for encoding in (E.ENCODING_DEPTH_16UC1, E.ENCODING_PNG):
        msg = frames.depth_image(depth_mm, encoding, 1000.0)
        np.testing.assert_allclose(frames.decode_depth(msg, "depth", 10**7), depth_mm / 1000.0, rtol=1e-6)
    metres = depth_mm / 1000.0
    metres = metres.astype(np.float32)
    metres[0, 0], metres[0, 1], metres[0, 2] = np.nan, -1.0, np.inf
    decoded = frames.decode_depth(frames.depth_image(metres, E.ENCODING_DEPTH_32FC1), "depth", 10**7)
    assert decoded[0, 0] == decoded[0, 1] == decoded[0, 2] == 0.0
    np.testing.assert_array_equal(decoded[1:], metres[1:])
    tum = frames.depth_image(np.full((4, 4), 5000, np.uint16), E.ENCODING_DEPTH_16UC1, 5000.0)
    np.testing.assert_allclose(frames.decode_depth(tum, "depth", 100), 1.0)


def test_label_encodings_round_trip():
    labels = RNG.integers(0, 23, (17, 29), dtype=np.uint8)
    for encoding in (E.ENCODING_LABELS_8UC1, E.ENCODING_PNG):
        np.testing.assert_array_equal(frames.decode_labels(frames.encode_labels(labels, encoding)), labels)


def test_pose_validation_tolerates_float32_noise_and_rejects_shear():
    angle = 0.3
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = rot.astype(np.float32)
    pose[:3, 3] = (1, 2, 3)
    np.testing.assert_allclose(validation.pose(validation.pose_message(pose), "p"), pose)
    pose[0, 1] += 0.05  # shear
    with pytest.raises(ValueError, match="not rigid") as err:  # the mapper's check (one tolerance) ...
        validation.pose(validation.pose_message(pose), "p")
    code, message = status_of(err.value)                      # ... mapped once to INVALID_ARGUMENT
    assert code == grpc.StatusCode.INVALID_ARGUMENT and message.startswith("p.matrix: not rigid")


def test_engine_resizes_both_ways(tiny_model_dir):
    engine = SegmenterEngine(tiny_model_dir, threads=1)
    assert engine.has_fcn and engine.num_classes == 23 and engine.crf_iterations == 5
    image = np.concatenate([palette_image(0, 120, 100), palette_image(22, 120, 100)], axis=1)
    result = engine.segment(image, working_size=(64, 48))
    assert result.labels.shape == (120, 200) and result.probs.shape == (23, 48, 64)
    assert np.all(result.labels[:, :90] == 0) and np.all(result.labels[:, 110:] == 22)
    assert result.confidence().shape == (120, 200)
    assert set(result.timings) == {"resize_ms", "inference_ms", "upsample_ms"}
    same = engine.segment(image[:48, :64], working_size=(64, 48))  # no resize at working size
    assert same.labels.shape == (48, 64)


def test_engine_spinning_option_reaches_onnxruntime(tiny_model_dir):
    """Idle intra-op threads yield by default (they would starve the mapper on shared cores)."""
    entry = "session.intra_op.allow_spinning"
    quiet = SegmenterEngine(tiny_model_dir, threads=2)
    spinning = SegmenterEngine(tiny_model_dir, threads=2, spinning=True)
    assert quiet._crf.session.get_session_options().get_session_config_entry(entry) == "0"
    assert spinning._crf.session.get_session_options().get_session_config_entry(entry) == "1"
    rgb = palette_image(3, 30, 40)
    assert np.array_equal(quiet.segment(rgb, working_size=(32, 32)).labels,
                          spinning.segment(rgb, working_size=(32, 32)).labels)


def test_engine_stream_sessions_use_their_own_thread_count(tiny_model_dir):
    """Streams segment several frames at once on one-thread sessions; same answers."""
    engine = SegmenterEngine(tiny_model_dir, threads=2, stream_threads=1)
    assert engine._crf_stream is not engine._crf and engine._fcn_stream is not engine._fcn
    assert engine._crf.session.get_session_options().intra_op_num_threads == 2
    assert engine._crf_stream.session.get_session_options().intra_op_num_threads == 1
    assert engine._fcn_stream.session.get_session_options().intra_op_num_threads == 1
    rgb = palette_image(5, 30, 40)
    for with_crf in (True, False):
        solo = engine.segment(rgb, working_size=(32, 32), with_crf=with_crf)
        streamed = engine.segment(rgb, working_size=(32, 32), with_crf=with_crf, stream=True)
        assert np.array_equal(solo.labels, streamed.labels)
        np.testing.assert_allclose(solo.probs, streamed.probs, atol=1e-5)
    assert engine.warmup((32, 32)) > 0
    entry = "session.use_env_allocators"   # all sessions draw on one shared CPU arena
    for model in (engine._crf, engine._fcn, engine._crf_stream, engine._fcn_stream):
        assert model.session.get_session_options().get_session_config_entry(entry) == "1"
    same = SegmenterEngine(tiny_model_dir, threads=2)          # no stream_threads: one set of sessions
    assert same._crf_stream is same._crf and same.stream_threads == 2
    capped = SegmenterEngine(tiny_model_dir, threads=1, stream_threads=4)
    assert capped.stream_threads == 1 and capped._crf_stream is capped._crf


def test_stream_window_settings(monkeypatch, tmp_path):
    from matmap.service import config
    monkeypatch.setattr(config, "usable_cpus", lambda: 2)
    auto = config.Settings(snapshot_dir=tmp_path)
    assert auto.stream_frames_in_flight() == 2 and auto.stream_inference_threads() == 1
    monkeypatch.setenv("MATMAP_STREAM_WINDOW", "1")
    one = config.Settings(snapshot_dir=tmp_path)
    assert one.stream_frames_in_flight() == 1 and one.stream_inference_threads() == 2
    monkeypatch.setattr(config, "usable_cpus", lambda: 16)
    wide = config.Settings(snapshot_dir=tmp_path, stream_window=0)
    assert wide.stream_frames_in_flight() == 4 and wide.stream_inference_threads() == 4
    assert config.Settings(snapshot_dir=tmp_path, stream_window=3, intra_op_threads=8).stream_inference_threads() == 2
    with pytest.raises(ValueError, match="stream_window"):
        config.Settings(snapshot_dir=tmp_path, stream_window=-1)


def test_engine_refuses_models_off_contract(tmp_path, tiny_model_dir):
    with pytest.raises(ModelError, match="no segmenter model"):
        SegmenterEngine(tmp_path)
    model = onnx.load(str(tiny_model_dir / "segmenter.onnx"))
    del model.metadata_props[:]
    onnx.save(model, str(tmp_path / "segmenter.onnx"))
    with pytest.raises(ModelError, match="metadata_props"):
        SegmenterEngine(tmp_path)
    (tmp_path / "segmenter.onnx").write_bytes(b"not onnx")
    with pytest.raises(ModelError, match="cannot load"):
        SegmenterEngine(tmp_path)
