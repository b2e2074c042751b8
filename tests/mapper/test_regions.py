"""mapper.regions: typed regions validate once, name the field, and answer through queries.query."""
import math

import numpy as np
import pytest

from matmap.mapper.errors import BadArgumentError, BadGeometryError
from matmap.mapper.geometry import ROTATION_TOLERANCE
from matmap.mapper.queries import query
from matmap.mapper.regions import Box, OrientedBox, Point, Sphere, voxel_bound
from matmap.mapper.voxel_map import SemanticVoxelMap

NAMES = ["a", "b", "c"]


@pytest.fixture
def line_map():
    """Ten voxels of 0.1 m along x (centres 0.05 .. 0.95), class a for x < 0.5, else b."""
    m = SemanticVoxelMap(NAMES, 0.1, log_storage="float32")
    pts = np.array([[0.05 + 0.1 * i, 0.05, 0.05] for i in range(10)])
    probs = np.array([[0.9, 0.05, 0.05] if i < 5 else [0.05, 0.9, 0.05] for i in range(10)], np.float32)
    m.integrate_points(pts, probs)
    return m


@pytest.mark.parametrize("build, field, message", [
    (lambda: Box([1, 0, 0], [0, 1, 1]), "box.max", "must be >= box.min"),
    (lambda: Box([0, 0], [1, 1, 1]), "box.min", "3 finite numbers"),
    (lambda: Box([0, 0, 0], [1, math.inf, 1]), "box.max", "3 finite numbers"),
    (lambda: Sphere([0, 0, 0], -1), "sphere.radius", ">= 0"),
    (lambda: Sphere([0, 0, 0], math.nan), "sphere.radius", "finite"),
    (lambda: Sphere([0, math.nan, 0], 1), "sphere.center", "3 finite numbers"),
    (lambda: OrientedBox([0, 0, 0], [1, -1, 1], np.eye(3)), "oriented_box.extent", ">= 0"),
    (lambda: OrientedBox([0, 0, 0], [1, 1, 1], [1, 0, 0]), "oriented_box.rotation", "9 values"),
    (lambda: OrientedBox([0, 0, 0], [1, 1, 1], np.ones((3, 3))), "oriented_box.rotation", "not rigid"),
    (lambda: OrientedBox([0, 0, 0], [1, 1, 1], np.diag([1.0, 1, -1])), "oriented_box.rotation", "reflection"),
    (lambda: Point([0, 0, math.inf]), "point", "3 finite numbers"),
])
def test_invalid_regions_name_the_field(build, field, message):
    with pytest.raises(BadGeometryError, match=message) as info:
        build()
    assert info.value.field == field and str(info.value).startswith(f"{field}: ")


def test_one_rotation_tolerance():
    c, s = math.cos(1e-3), math.sin(1e-3)
    r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    OrientedBox([0, 0, 0], [1, 1, 1], r * (1 + ROTATION_TOLERANCE / 4))  # inside: accepted
    with pytest.raises(BadGeometryError, match="not rigid"):
        OrientedBox([0, 0, 0], [1, 1, 1], r * (1 + 2 * ROTATION_TOLERANCE))


def test_regions_are_frozen_float64_and_read_only():
    box = Box([0, 0, 0], [1, 2, 3])
    assert box.max.dtype == np.float64 and box.max.tolist() == [1.0, 2.0, 3.0]
    with pytest.raises(Exception):
        box.min = np.zeros(3)
    with pytest.raises(ValueError):
        box.max[0] = 5.0


def test_each_region_answers_its_voxels(line_map):
    assert query(line_map, Box([0, 0, 0], [0.5, 0.1, 0.1])).voxel_count == 5     # centres 0.05..0.45
    assert query(line_map, Sphere([0.5, 0.05, 0.05], 0.16)).voxel_count == 4     # 0.35, 0.45, 0.55, 0.65
    assert query(line_map, Point([0.52, 0.01, 0.09])).voxel_count == 1
    assert query(line_map, Point([0.52, 0.2, 0.09])).voxel_count == 0
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    r45 = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    # a thin box along the world diagonal through (0.05, 0.05) holds only that voxel of the line
    assert query(line_map, OrientedBox([0.05, 0.05, 0.05], [0.6, 0.02, 0.02], r45)).voxel_count == 1
    assert query(line_map, OrientedBox([0.5, 0.05, 0.05], [1.0, 0.02, 0.02], np.eye(3))).voxel_count == 10


def test_per_class_is_sorted_by_count_once(line_map):
    answer = query(line_map, Box([0, 0, 0], [0.7, 0.1, 0.1]))   # 5 of a, 2 of b
    assert [(c.class_name, c.voxel_count) for c in answer.per_class] == [("a", 5), ("b", 2)]
    assert answer.dominant_class_name == "a"


def test_filters_are_checked_once_and_name_the_field(line_map):
    with pytest.raises(BadArgumentError, match="must be in") as info:
        query(line_map, Box([0, 0, 0], [1, 1, 1]), min_confidence=1.5)
    assert info.value.field == "min_confidence"
    with pytest.raises(BadArgumentError) as info:
        query(line_map, Box([0, 0, 0], [1, 1, 1]), min_observations=-1)
    assert info.value.field == "min_observations"
    with pytest.raises(BadArgumentError) as info:
        query(line_map, ("box", [0, 0, 0], [1, 1, 1]))
    assert info.value.field == "region"


def test_voxel_bound_prices_the_bounding_box():
    assert voxel_bound(Point([0, 0, 0]), 0.1) == 1.0
    assert voxel_bound(Box([0, 0, 0], [1.0, 0.5, 0.0]), 0.1) == pytest.approx(11 * 6 * 1)
    assert voxel_bound(Sphere([0, 0, 0], 0.5), 0.1) == pytest.approx(11 ** 3)
    assert voxel_bound(Box([-1e300] * 3, [1e300] * 3), 0.02) == math.inf
