"""Back-projection (eq. 4) with the full intrinsic matrix, depth decoding, intrinsics I/O."""
import json

import numpy as np
import pytest

from matmap.mapper.geometry import Intrinsics, back_project, depth_to_metres, project, transform_points


def test_back_project_matches_hand_computed_points_with_skew():
    k = Intrinsics(width=4, height=3, fx=100.0, fy=200.0, cx=1.5, cy=1.0, skew=10.0)
    depth = np.zeros((3, 4), np.float32)
    depth[0, 0] = 2.0   # (v=0, u=0)
    depth[2, 3] = 1.0   # (v=2, u=3)
    depth[1, 1] = 0.5
    pts, pix = back_project(depth, k, min_depth=0.1, max_depth=4.0)
    # by hand: y = (v - cy)/fy ; x = (u - cx - skew*y)/fx ; P = z*(x, y, 1)
    y0 = (0 - 1.0) / 200.0
    x0 = (0 - 1.5 - 10.0 * y0) / 100.0
    y2 = (2 - 1.0) / 200.0
    x2 = (3 - 1.5 - 10.0 * y2) / 100.0
    y1 = 0.0
    x1 = (1 - 1.5) / 100.0
    expected = np.array([[2 * x0, 2 * y0, 2.0], [0.5 * x1, 0.5 * y1, 0.5], [1 * x2, 1 * y2, 1.0]])
    np.testing.assert_array_equal(pix, [[0, 0], [1, 1], [2, 3]])
    np.testing.assert_allclose(pts, expected, rtol=1e-6, atol=1e-7)
    # and K maps them back onto the pixels (u, v)
    np.testing.assert_allclose(project(pts, k), [[0, 0], [1, 1], [3, 2]], atol=1e-4)
    uvw = (k.matrix() @ pts.T.astype(np.float64)).T
    np.testing.assert_allclose(uvw[:, :2] / uvw[:, 2:], [[0, 0], [1, 1], [3, 2]], atol=1e-4)


def test_invalid_depth_dropped_and_range_and_stride():
    k = Intrinsics(6, 4, 50.0, 50.0, 2.5, 1.5)
    d = np.full((4, 6), 1.0, np.float32)
    d[0, 0] = 0.0
    d[0, 1] = np.nan
    d[0, 2] = 0.05      # below min
    d[0, 3] = 9.0       # above max
    pts, pix = back_project(d, k, min_depth=0.1, max_depth=4.0)
    assert pts.shape == (24 - 4, 3) and pix.dtype == np.int32
    assert not {(0, 0), (0, 1), (0, 2), (0, 3)} & {tuple(p) for p in pix.tolist()}
    pts2, pix2 = back_project(d, k, min_depth=0.1, max_depth=4.0, stride=2)
    assert {tuple(p) for p in pix2.tolist()} == {(0, 4), (2, 0), (2, 2), (2, 4)}
    assert np.all(pts2[:, 2] == 1.0)


def test_depth_to_metres_encodings():
    raw = np.array([[0, 1000], [5000, 65535]], np.uint16)
    np.testing.assert_allclose(depth_to_metres(raw, 1000.0), [[0, 1.0], [5.0, 65.535]], rtol=1e-6)
    np.testing.assert_allclose(depth_to_metres(raw, 5000.0)[1, 0], 1.0)
    f = np.array([[1.5, np.nan], [-1.0, np.inf]], np.float32)
    out = depth_to_metres(f)
    assert out.dtype == np.float32 and out.tolist() == [[1.5, 0.0], [0.0, 0.0]]
    with pytest.raises(ValueError, match="depth_scale"):
        depth_to_metres(raw, 0.0)
    with pytest.raises(ValueError, match="dtype"):
        depth_to_metres(raw.astype(np.int32))
    with pytest.raises(ValueError, match=r"\[H,W\]"):
        depth_to_metres(np.zeros((2, 2, 1), np.float32))


def test_intrinsics_validation_scaling_and_json(tmp_path):
    with pytest.raises(ValueError, match="fx"):
        Intrinsics(640, 480, 0.0, 525, 319.5, 239.5)
    with pytest.raises(ValueError, match="width"):
        Intrinsics(0, 480, 525, 525, 319.5, 239.5)
    k = Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5, skew=2.0)
    h = k.scaled(320, 240)
    assert (h.fx, h.fy, h.cx, h.cy, h.skew) == (262.5, 262.5, 159.5, 119.5, 1.0)
    js = tmp_path / "cam.json"
    js.write_text(json.dumps({"width": 640, "height": 480,
                              "intrinsic_matrix": [525.0, 0, 0, 0, 520.0, 0, 319.5, 239.5, 1]}))
    r = Intrinsics.from_json(js)
    assert (r.fx, r.fy, r.cx, r.cy, r.skew) == (525.0, 520.0, 319.5, 239.5, 0.0)
    with pytest.raises(ValueError, match="does not match"):
        back_project(np.ones((10, 10), np.float32), k)


def test_transform_points_applies_camera_to_world():
    t = np.eye(4)
    t[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    t[:3, 3] = [1, 2, 3]
    out = transform_points(np.array([[1.0, 0, 0]]), t)
    np.testing.assert_allclose(out, [[1, 3, 3]])


def test_metres_to_depth_units_inverts_depth_to_metres_and_marks_invalid():
    from matmap.mapper.geometry import depth_to_metres, metres_to_depth_units
    d = np.array([[0.5, np.nan, -1.0, 1e9, np.inf, 1.2345]], np.float32)
    raw = metres_to_depth_units(d)
    assert raw.dtype == np.uint16 and raw.tolist() == [[500, 0, 0, 65535, 0, 1235]]
    np.testing.assert_allclose(depth_to_metres(raw), [[0.5, 0, 0, 65.535, 0, 1.235]], atol=1e-6)
    assert metres_to_depth_units(np.full((1, 1), 0.2, np.float32), 5000.0).tolist() == [[1000]]  # TUM
    with pytest.raises(ValueError, match="depth_scale"):
        metres_to_depth_units(d, 0.0)
