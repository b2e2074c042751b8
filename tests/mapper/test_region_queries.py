"""Region queries on a hand-built map: counts, volumes, posteriors, dominance, entropy, filters."""
import numpy as np
import pytest

from matmap.mapper.voxel_map import SemanticVoxelMap

C = 4
NAMES = ["brick", "metal", "wood", "glass"]
VS = 0.1


def peaked(k, p):
    out = np.full(C, (1 - p) / (C - 1), np.float32)
    out[k] = p
    return out


@pytest.fixture
def hand_map():
    """3 metal voxels (x = 0.05, 0.15, 0.25), 2 wood voxels (x = 1.05, 1.15), one brick far away.
    The first metal voxel is observed 3 times, the rest once."""
    m = SemanticVoxelMap(NAMES, VS, probability_floor=1e-3, log_storage="float32")
    metal = np.array([[0.05, 0.05, 0.05], [0.15, 0.05, 0.05], [0.25, 0.05, 0.05]])
    wood = np.array([[1.05, 0.05, 0.05], [1.15, 0.05, 0.05]])
    brick = np.array([[5.05, 5.05, 5.05]])
    pts = np.vstack([metal, wood, brick])
    probs = np.stack([peaked(1, 0.7)] * 3 + [peaked(2, 0.55)] * 2 + [peaked(0, 0.9)])
    m.integrate_points(pts, probs)
    for _ in range(2):
        m.integrate_points(metal[:1], peaked(1, 0.7)[None])
    return m


def post(k, p, n=1):
    q = peaked(k, p).astype(np.float64) ** n
    return q / q.sum()


def entropy(q):
    return float(-(q * np.log(q)).sum())


def test_aabb_answer_matches_hand_computation(hand_map):
    a = hand_map.query_aabb([0, 0, 0], [1.2, 0.1, 0.1])
    assert a.voxel_count == 5
    assert [c.class_name for c in a.per_class] == ["metal", "wood"]
    metal, wood = a.per_class
    assert metal.voxel_count == 3 and wood.voxel_count == 2
    assert metal.volume_m3 == pytest.approx(3 * VS ** 3) and wood.volume_m3 == pytest.approx(2 * VS ** 3)
    p3, p1, pw = post(1, 0.7, 3), post(1, 0.7), post(2, 0.55)
    assert metal.mean_posterior == pytest.approx((p3[1] + 2 * p1[1]) / 3, abs=1e-5)
    assert wood.mean_posterior == pytest.approx(pw[2], abs=1e-5)
    assert a.dominant_class == 1 and a.dominant_class_name == "metal"
    assert a.dominant_confidence == pytest.approx((p3[1] + 2 * p1[1] + 2 * pw[1]) / 5, abs=1e-5)
    assert a.mean_entropy == pytest.approx((entropy(p3) + 2 * entropy(p1) + 2 * entropy(pw)) / 5, abs=1e-4)
    assert a.voxels is None


def test_filters_and_returned_voxels(hand_map):
    a = hand_map.query_aabb([0, 0, 0], [1.2, 0.1, 0.1], min_observations=2, return_voxels=True)
    assert a.voxel_count == 1 and a.per_class[0].class_name == "metal"
    np.testing.assert_allclose(a.voxels.centers, [[0.05, 0.05, 0.05]], atol=1e-6)
    assert a.voxels.observations.tolist() == [3]
    b = hand_map.query_aabb([0, 0, 0], [1.2, 0.1, 0.1], min_confidence=0.6)
    assert b.voxel_count == 3 and b.dominant_class_name == "metal"  # wood at 0.55 is filtered
    empty = hand_map.query_aabb([10, 10, 10], [11, 11, 11])
    assert empty.voxel_count == 0 and empty.dominant_class is None and empty.per_class == []


def test_box_boundaries_use_voxel_centres(hand_map):
    assert hand_map.query_aabb([0.0, 0, 0], [0.149, 0.1, 0.1]).voxel_count == 1
    assert hand_map.query_aabb([0.0, 0, 0], [0.15, 0.1, 0.1]).voxel_count == 2
    assert hand_map.query_aabb([0.151, 0, 0], [0.3, 0.1, 0.1]).voxel_count == 1


def test_sphere_point_and_oriented_box(hand_map):
    s = hand_map.query_sphere([0.15, 0.05, 0.05], 0.1)
    assert s.voxel_count == 3
    assert hand_map.query_sphere([0.15, 0.05, 0.05], 0.09).voxel_count == 1
    p = hand_map.query_point([5.0, 5.09, 5.01])
    assert p.voxel_count == 1 and p.dominant_class_name == "brick"
    assert hand_map.query_point([3.0, 3.0, 3.0]).voxel_count == 0
    # a 1.0 x 0.1 x 0.1 box centred at (0.6, 0.05, 0.05): unrotated it spans x in [0.1, 1.1]
    # (metal at 0.15, 0.25 and wood at 1.05); rotated 90 deg about z, x in [0.55, 0.65]: nothing
    rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    assert hand_map.query_obb([0.6, 0.05, 0.05], [1.0, 0.1, 0.1], rz).voxel_count == 0
    a = hand_map.query_obb([0.6, 0.05, 0.05], [1.0, 0.1, 0.1], np.eye(3))
    assert a.voxel_count == 3 and [c.voxel_count for c in a.per_class] == [2, 1]
    c45, s45 = np.cos(np.pi / 4), np.sin(np.pi / 4)
    r45 = np.array([[c45, -s45, 0], [s45, c45, 0], [0, 0, 1.0]])
    # 45 deg box centred at the middle metal voxel, long axis 0.3: reaches only its centre voxel
    assert hand_map.query_obb([0.15, 0.05, 0.05], [0.3, 0.05, 0.05], r45).voxel_count == 1


def test_bad_query_arguments_name_the_field(hand_map):
    with pytest.raises(ValueError, match="box.max"):
        hand_map.query_aabb([1, 1, 1], [0, 0, 0])
    with pytest.raises(ValueError, match="radius"):
        hand_map.query_sphere([0, 0, 0], -1)
    with pytest.raises(ValueError, match="rotation"):
        hand_map.query_obb([0, 0, 0], [1, 1, 1], np.ones((3, 3)))
    with pytest.raises(ValueError, match="min_confidence"):
        hand_map.query_aabb([0, 0, 0], [1, 1, 1], min_confidence=2.0)
    with pytest.raises(ValueError, match="sphere.center"):
        hand_map.query_sphere([0, 0], 1.0)
