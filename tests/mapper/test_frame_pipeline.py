"""mapper.frame_pipeline.FramePipeline: the one per-frame path (track -> keyframe -> fuse -> TSDF -> counters)."""
import cv2
import numpy as np
import pytest

from matmap.devkit.synthetic import orbit_poses
from matmap.mapper.classes import MINC_CLASSES, class_index
from matmap.mapper.config import FrameConfig, MapConfig
from matmap.mapper.errors import OverBudgetError
from matmap.mapper.frame_pipeline import FramePipeline, Skip, Tracking
from matmap.mapper.voxel_map import SemanticVoxelMap


def oracle_probs(labels, c=23, p=0.8):
    out = np.full((c,) + labels.shape, (1 - p) / (c - 1), np.float32)
    r, cc = np.nonzero(labels != 255)
    out[labels[r, cc], r, cc] = p
    return out


def test_client_poses_fuse_every_frame_with_tsdf_and_counts(scene, small_k, tmp_path):
    from matmap.devkit.render import render_map_png
    pipe = FramePipeline.from_map_config(MINC_CLASSES, small_k, MapConfig(voxel_size_m=0.03), tsdf=True)
    results = []
    for pose in orbit_poses(4):
        f = scene.render(pose, small_k)
        results.append(pipe.process(f.rgb, f.depth_m, oracle_probs(f.labels), f.camera_to_world))
    assert [r.integrated for r in results] == [True] * 4 and all(r.skipped is None for r in results)
    assert [r.tracking for r in results] == [Tracking.CLIENT_POSE] * 4
    assert [r.frames_received for r in results] == [1, 2, 3, 4] and results[-1].frames_integrated == 4
    assert pipe.frames_received == pipe.frames_integrated == 4
    assert all(r.points > 1000 and r.voxels_updated > 0 for r in results)
    assert results[0].voxels_created == results[0].voxels_updated  # into an empty map every voxel is new
    np.testing.assert_allclose(pipe.last_keyframe_pose, orbit_poses(4)[-1])
    assert {"integrate", "tsdf"} <= set(results[0].seconds)
    m = pipe.voxel_map
    v = m.voxel_arrays()
    assert np.mean(v.labels == scene.surface_labels(v.centers)) > 0.9
    metal = next(o for o in scene.objects if o.name == "metal box")
    assert m.query_aabb(metal.aabb_min - 0.02, metal.aabb_max + 0.02).dominant_class == class_index("metal")
    from matmap.mapper.io import material_mesh_ply
    mesh_bytes = material_mesh_ply(pipe.tsdf, m)
    (tmp_path / "mesh.ply").write_bytes(mesh_bytes)
    n_tri = int(mesh_bytes.split(b"element face ")[1].split(b"\n")[0])
    import open3d as o3d
    assert n_tri > 1000 and len(o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply")).triangles) == n_tri
    png = render_map_png(m, tmp_path / "view.png", width=320, height=240)
    img = cv2.imread(str(png))
    assert img.shape[0] == 240 and img.shape[1] > 640


def test_odometry_keyframes_only_skips_non_keyframes_and_segments_only_keyframes(scene, small_k):
    poses = orbit_poses(6, arc_deg=15)
    config = FrameConfig(keyframes_only=True, keyframe_translation_m=0.15)
    pipe = FramePipeline.from_map_config(MINC_CLASSES, small_k, MapConfig(voxel_size_m=0.03), config,
                                         odometry=True, initial_pose=poses[0])
    segmented = []
    results = []
    for pose in poses:
        f = scene.render(pose, small_k)

        def segment(labels=f.labels):
            segmented.append(1)
            return oracle_probs(labels)
        results.append(pipe.process(f.rgb, f.depth_m, segment, camera_to_world=None))
    assert all(r.tracking == Tracking.OK for r in results)
    fused = [r for r in results if r.integrated]
    assert 2 <= len(fused) < 6 and len(segmented) == len(fused)  # probs asked for keyframes only
    assert {r.skipped for r in results if not r.integrated} == {Skip.NOT_KEYFRAME}
    assert all(not r.keyframe for r in results if not r.integrated)
    assert pipe.frames_received == 6 and pipe.frames_integrated == len(fused)
    err = max(np.linalg.norm(r.camera_to_world[:3, 3] - p[:3, 3]) for r, p in zip(results, poses))
    assert err < 0.03


def test_no_pose_and_no_tracker_is_not_integrated(scene, small_k):
    pipe = FramePipeline(SemanticVoxelMap(MINC_CLASSES, 0.03), small_k)
    f = scene.render(orbit_poses(1)[0], small_k)
    called = []
    r = pipe.process(f.rgb, f.depth_m, lambda: called.append(1), None)
    assert (r.integrated, r.skipped, r.tracking, r.camera_to_world) == (False, Skip.NO_POSE, Tracking.NO_POSE, None)
    assert not called and len(pipe.voxel_map) == 0
    assert (pipe.frames_received, pipe.frames_integrated) == (1, 0)


def test_client_pose_keyframes_by_motion(scene, small_k):
    """keyframes_only with client poses: a frame is fused after >= 10 cm or >= 10 deg since the last fused one."""
    pipe = FramePipeline(SemanticVoxelMap(MINC_CLASSES, 0.03), small_k, FrameConfig(keyframes_only=True))
    base = orbit_poses(1)[0]
    f = scene.render(base, small_k)
    probs = oracle_probs(f.labels)
    moved = base.copy()
    moved[:3, 3] += [0.05, 0, 0]   # 5 cm: not a keyframe
    far = base.copy()
    far[:3, 3] += [0.12, 0, 0]     # 12 cm: a keyframe
    out = [pipe.process(f.rgb, f.depth_m, probs, p) for p in (base, moved, far, far)]
    assert [r.integrated for r in out] == [True, False, True, False]
    assert [r.skipped for r in out] == [None, Skip.NOT_KEYFRAME, None, Skip.NOT_KEYFRAME]
    assert out[1].points == 0 and out[1].voxels_updated == 0
    assert (pipe.frames_received, pipe.frames_integrated) == (4, 2)
    np.testing.assert_allclose(pipe.last_keyframe_pose, far)


def test_before_change_refusal_leaves_the_map_as_it_was(scene, small_k):
    pipe = FramePipeline(SemanticVoxelMap(MINC_CLASSES, 0.03), small_k)
    f = scene.render(orbit_poses(1)[0], small_k)

    def deadline():
        raise TimeoutError("deadline passed")
    with pytest.raises(TimeoutError):
        pipe.process(f.rgb, f.depth_m, oracle_probs(f.labels), f.camera_to_world, before_change=deadline)
    assert len(pipe.voxel_map) == 0 and pipe.voxel_map.frames == 0
    assert (pipe.frames_received, pipe.frames_integrated, pipe.last_keyframe_pose) == (1, 0, None)


def test_tsdf_block_cap_refuses_before_any_change(scene, small_k):
    pipe = FramePipeline.from_map_config(MINC_CLASSES, small_k, MapConfig(voxel_size_m=0.03),
                                         FrameConfig(max_tsdf_blocks=2), tsdf=True)
    f = scene.render(orbit_poses(1)[0], small_k)
    with pytest.raises(OverBudgetError, match="max_tsdf_blocks=2") as info:
        pipe.process(f.rgb, f.depth_m, oracle_probs(f.labels), f.camera_to_world)
    assert info.value.field == "frame"
    assert len(pipe.voxel_map) == 0 and pipe.tsdf.blocks == 0 and pipe.frames_integrated == 0


def test_colour_of_another_size_is_resized_to_the_depth(scene, small_k):
    pipe = FramePipeline(SemanticVoxelMap(MINC_CLASSES, 0.03), small_k)
    f = scene.render(orbit_poses(1)[0], small_k)
    big = cv2.resize(f.rgb, (small_k.width * 2, small_k.height * 2), interpolation=cv2.INTER_NEAREST)
    r = pipe.process(big, f.depth_m, oracle_probs(f.labels), f.camera_to_world)
    assert r.integrated and r.points > 1000
    ref = FramePipeline(SemanticVoxelMap(MINC_CLASSES, 0.03), small_k)
    ref.process(f.rgb, f.depth_m, oracle_probs(f.labels), f.camera_to_world)
    diff = np.abs(pipe.voxel_map.voxel_arrays().colors.astype(int) - ref.voxel_map.voxel_arrays().colors.astype(int))
    assert diff.max() <= 2


def test_map_config_round_trips_through_the_map():
    config = MapConfig(voxel_size_m=0.05, max_voxels=1000, eviction="refuse", clearing_radius_m=3.0)
    m = SemanticVoxelMap.from_config(MINC_CLASSES, config)
    assert m.config == config and SemanticVoxelMap(MINC_CLASSES).config == MapConfig()
