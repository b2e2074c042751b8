"""The synthetic ray-cast scene and the structured prediction noise."""
import numpy as np

from matmap.mapper.classes import IGNORE_INDEX, class_index
from matmap.mapper.geometry import back_project, transform_points
from matmap.devkit.synthetic import corrupt_probabilities, look_at, orbit_poses


def test_render_is_consistent_with_geometry(scene, small_k):
    pose = orbit_poses(5)[2]
    f = scene.render(pose, small_k)
    assert f.rgb.shape == (120, 160, 3) and f.rgb.dtype == np.uint8
    assert f.depth_m.dtype == np.float32 and f.labels.dtype == np.uint8
    assert np.all((f.depth_m > 0) == (f.labels != IGNORE_INDEX))
    pts, pix = back_project(f.depth_m, small_k, min_depth=0.01, max_depth=20.0)
    world = transform_points(pts, pose)
    lab = f.labels[pix[:, 0], pix[:, 1]]
    floor = lab == class_index("wood")
    assert floor.sum() > 100
    np.testing.assert_allclose(world[floor, 2], scene.floor_z, atol=2e-3)  # the floor's top
    # every labelled point's nearest surface carries the same label (ground truth is coherent)
    assert np.mean(scene.surface_labels(world) == lab) > 0.995
    assert len({*np.unique(f.labels)} - {IGNORE_INDEX}) >= 4
    assert f.rgb[f.labels != IGNORE_INDEX].std() > 10  # textured, not flat colour


def test_objects_and_look_at(scene):
    names = [o.name for o in scene.objects]
    assert "metal box" in names and all(np.all(o.aabb_min < o.aabb_max) for o in scene.objects)
    p = look_at([1, 0, 0], [0, 0, 0])
    np.testing.assert_allclose(p[:3, 2], [-1, 0, 0])        # looks at the target
    np.testing.assert_allclose(p[:3, 1], [0, 0, -1])        # camera y points down
    np.testing.assert_allclose(p[:3, :3] @ p[:3, :3].T, np.eye(3), atol=1e-12)


def test_corrupted_predictions_are_soft_structured_and_vary(scene, small_k):
    f = scene.render(orbit_poses(3)[1], small_k)
    rng = np.random.default_rng(0)
    a = corrupt_probabilities(f.labels, rng)
    b = corrupt_probabilities(f.labels, rng)
    assert a.shape == (23, 120, 160) and a.dtype == np.float32
    np.testing.assert_allclose(a.sum(0), 1.0, atol=1e-5)
    valid = f.labels != IGNORE_INDEX
    acc_a = np.mean(a.argmax(0)[valid] == f.labels[valid])
    assert 0.45 < acc_a < 0.92                       # wrong often, right mostly
    wrong_a = (a.argmax(0) != f.labels) & valid
    wrong_b = (b.argmax(0) != f.labels) & valid
    # errors come in blobs (a wrong pixel's neighbour is usually wrong too) ...
    right_nb = wrong_a[:, 1:] & wrong_a[:, :-1]
    assert right_nb.sum() / max(wrong_a[:, 1:].sum(), 1) > 0.5
    # ... and move between frames
    assert (wrong_a & wrong_b).sum() < 0.7 * min(wrong_a.sum(), wrong_b.sum())
    assert 0.3 < float(a.max(0)[valid].mean()) < 0.98  # soft, not one-hot
