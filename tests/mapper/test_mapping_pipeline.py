"""map_sequence end to end on the synthetic scene, TSDF mesh, rendered PNG, `bench map` CLI wiring."""
import cv2
import numpy as np

from matmap.mapper.classes import MINC_CLASSES, class_index
from matmap.mapper.pipeline import map_sequence
from matmap.mapper.synthetic import orbit_poses
from matmap.mapper.voxel_map import SemanticVoxelMap


class Frames(list):
    intrinsics = None


def oracle(labels_by_id, c=23, p=0.8):
    def segment(rgb):
        lab = labels_by_id[id(rgb)]
        out = np.full((c,) + lab.shape, (1 - p) / (c - 1), np.float32)
        r, cc = np.nonzero(lab != 255)
        out[lab[r, cc], r, cc] = p
        return out
    return segment


def test_map_sequence_with_poses_tsdf_mesh_and_render(scene, small_k, tmp_path):
    from matmap.mapper.render import render_map_png
    from matmap.mapper.tsdf import DenseGeometry
    frames = Frames(scene.render(p, small_k) for p in orbit_poses(4))
    frames.intrinsics = small_k
    by_id = {id(f.rgb): f.labels for f in frames}
    m = SemanticVoxelMap(MINC_CLASSES, 0.03)
    dense = DenseGeometry(0.03)
    res = map_sequence(frames, oracle(by_id), m, progress=False, tsdf=dense)
    assert res.frames == res.integrated == 4 and len(res.poses) == 4
    v = m.voxel_arrays()
    assert np.mean(v.labels == scene.surface_labels(v.centers)) > 0.9
    metal = next(o for o in scene.objects if o.name == "metal box")
    ans = m.query_aabb(metal.aabb_min - 0.02, metal.aabb_max + 0.02)
    assert ans.dominant_class == class_index("metal")
    n_tri = dense.export_mesh_ply(tmp_path / "mesh.ply", m)
    import open3d as o3d
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    assert n_tri > 1000 and len(mesh.triangles) == n_tri
    png = render_map_png(m, tmp_path / "view.png", width=320, height=240)
    img = cv2.imread(str(png))
    assert img.shape[0] == 240 and img.shape[1] > 640  # material view + rgb view + legend
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 20


def test_map_sequence_with_odometry_and_keyframes(scene, small_k):
    from matmap.mapper.odometry import OdometryTracker
    poses = orbit_poses(6, arc_deg=15)
    frames = Frames(scene.render(p, small_k) for p in poses)
    for f in frames:
        f.camera_to_world = None  # poses must come from odometry
    by_id = {id(f.rgb): f.labels for f in frames}
    m = SemanticVoxelMap(MINC_CLASSES, 0.03)
    tracker = OdometryTracker(small_k, initial_pose=poses[0], keyframe_translation_m=0.15)
    res = map_sequence(frames, oracle(by_id), m, odometry=tracker, keyframes_only=True,
                       intrinsics=small_k, progress=False)
    assert res.tracking_failures == 0
    assert 2 <= res.integrated < 6  # keyframes only
    err = max(np.linalg.norm(p[:3, 3] - q[:3, 3]) for p, q in zip(res.poses, poses))
    assert err < 0.03
    without = map_sequence(frames, oracle(by_id), SemanticVoxelMap(MINC_CLASSES, 0.03),
                           intrinsics=small_k, progress=False)
    assert without.integrated == 0 and without.skipped_no_pose == 6


def test_bench_map_command_is_registered():
    import typer
    from typer.testing import CliRunner
    from matmap.mapper.cli import register
    app, bench = typer.Typer(), typer.Typer()
    app.add_typer(bench, name="bench")
    register(app, bench)
    out = CliRunner().invoke(app, ["bench", "map", "--help"])
    assert out.exit_code == 0 and "--json" in out.output and "--out" in out.output


def test_bench_pieces_run_at_small_size(tmp_path):
    """The benchmark code paths (timings are not asserted: benchmarks measure, tests check)."""
    from matmap.mapper import bench
    q = bench.bench_query(repeats=3, n_side=100)
    assert q["map_voxels"] == 10000 and q["aabb_1m"]["mean_voxels_answered"] == 2500
    assert q["point"]["runs"] == 3
    f = bench.bench_fusion(frames=3, width=80, height=60, progress=False, view_png=tmp_path / "v.png")
    assert 0 < f["single_frame_pixel_accuracy"] < 1 and 0 < f["fused_voxel_accuracy"] <= 1
    assert f["memory"]["bytes_per_voxel"] <= 32 and (tmp_path / "v.png").stat().st_size > 1000
