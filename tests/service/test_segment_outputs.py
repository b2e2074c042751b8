"""Segment fetches only the ONNX outputs a request needs (labels alone unless probabilities or
confidence are asked for), with the same labels either way."""
from __future__ import annotations

import numpy as np
import pytest

from svc_fixtures import client, running, tiny_model_dir  # noqa: F401 (fixtures)
from svc_tiny_model import palette_image

from matmap.mapper.classes import MINC_CLASSES
from matmap.service import frames
from matmap.service.inference import SegmenterEngine
from matmap.service.servicers import needs_probabilities
from matmap.v1 import segmentation_pb2, types_pb2


def two_materials(height=48, width=64):
    """Left half brick, right half wood (the tiny model labels palette colours)."""
    image = palette_image(MINC_CLASSES.index("brick"), height, width)
    image[:, width // 2:] = palette_image(MINC_CLASSES.index("wood"), height, width - width // 2)
    return image


def test_engine_labels_only_matches_the_full_call(tiny_model_dir):
    engine = SegmenterEngine(tiny_model_dir, threads=1)
    image = two_materials()
    full = engine.segment(image, working_size=(64, 48))
    labels_only = engine.segment(image, working_size=(64, 48), probs=False)
    assert labels_only.probs is None and full.probs.shape == (23, 48, 64)
    np.testing.assert_array_equal(labels_only.labels, full.labels)
    with pytest.raises(ValueError, match="probabilities"):
        labels_only.confidence()
    labels, probs = engine.run_working(image, probs=False)
    assert probs is None and labels.shape == (48, 64) and labels.dtype == np.uint8


@pytest.mark.parametrize("options, needed", [
    (segmentation_pb2.SegmentOptions(), False),
    (segmentation_pb2.SegmentOptions(label_encoding=types_pb2.ENCODING_PNG), False),
    (segmentation_pb2.SegmentOptions(return_probabilities=True), True),
    (segmentation_pb2.SegmentOptions(return_confidence=True), True),
])
def test_which_requests_fetch_probabilities(options, needed):
    assert needs_probabilities(options) is needed


def test_labels_only_round_trip_equals_the_one_with_probabilities(client):
    image = two_materials()
    message = frames.color_image(image, types_pb2.ENCODING_JPEG)
    plain = client.segment(message)
    rich = client.segment(message, return_probabilities=True, return_confidence=True)
    np.testing.assert_array_equal(plain.labels, rich.labels)
    assert plain.probabilities is None and rich.probabilities is not None
    np.testing.assert_allclose(plain.class_fractions, rich.class_fractions)
    assert np.count_nonzero(plain.class_fractions) == 2  # both materials, labels only
