"""`matmap bench map`: the mapper's targets measured in one run, with baselines from the same run.

- integrate: one 640x480 frame, 23-class soft probabilities, 2 cm voxels, vs Open3D
  VoxelBlockGrid TSDF + colour integrate of the same frame (target ratio <= 1.0); rows for
  the compiled path (mapper.kernels: default threads and 1 thread), the numpy reference and
  the service's 540x960 depth / 500x500 probs case;
- query: region queries on a 1 M-voxel map (target median <= 5 ms);
- memory: bytes per voxel (every array, keys included; target <= 32) and argmax agreement of
  the uint8 store with float32 fusion of the same frames (target >= 99.9 %);
- fusion gain: synthetic multi-view sequence, fused voxel accuracy minus single-frame pixel
  accuracy (target >= 8 points);
- odometry: drift against trajectory.log on ../shared/data/rgbd/redwood_livingroom (reported).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from matmap.mapper.geometry import metres_to_depth_units
from matmap.mapper.classes import MINC_CLASSES

REDWOOD = "rgbd/redwood_livingroom"


def shared_data_dir() -> Path | None:
    """../shared/data relative to the repository root, or None when absent."""
    p = Path(__file__).resolve().parents[1].parent / "shared" / "data"
    return p if p.is_dir() else None


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)),
            "min_ms": float(a.min()), "runs": int(a.size)}


def _timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def soft_probs(rng, shape_hw, c: int = len(MINC_CLASSES)) -> np.ndarray:
    """Peaky random softmax probabilities float32 [C,H,W] (like a segmenter's output)."""
    logits = rng.standard_normal((c,) + tuple(shape_hw)).astype(np.float32) * 2.0
    logits -= logits.max(axis=0, keepdims=True)
    p = np.exp(logits)
    return (p / p.sum(axis=0, keepdims=True)).astype(np.float32)


def _test_frame():
    """(rgb, depth_m, intrinsics, source) 640x480: Redwood frame 0 or a synthetic view."""
    from matmap.mapper.geometry import Intrinsics
    data = shared_data_dir()
    if data is not None and (data / REDWOOD).is_dir():
        from matmap.mapper.sequences import open_sequence
        seq = open_sequence(data / REDWOOD)
        f = seq[0]
        return f.rgb, f.depth_m, seq.intrinsics, "redwood_livingroom frame 0"
    from matmap.devkit.synthetic import make_scene, orbit_poses
    k = Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)
    f = make_scene(0).render(orbit_poses(1)[0], k)
    return f.rgb, f.depth_m, k, "synthetic scene (shared data absent)"


def _service_frame(rgb, depth, k):
    """The service's streaming case: the 640x480 frame resized to 960x540 (nearest depth) with
    500x500 probabilities -> (rgb, depth_m, intrinsics, probs)."""
    import cv2
    k2 = k.scaled(960, 540)
    d2 = cv2.resize(depth, (960, 540), interpolation=cv2.INTER_NEAREST)
    c2 = cv2.resize(rgb, (960, 540), interpolation=cv2.INTER_LINEAR)
    return c2, d2, k2, soft_probs(np.random.default_rng(1), (500, 500))


def bench_integrate(repeats: int = 15) -> dict:
    import open3d as o3d
    import open3d.core as o3c
    from matmap.mapper.threads import mapper_threads
    from matmap.mapper.voxel_map import warm_up_kernels
    from matmap.mapper.voxel_map import SemanticVoxelMap
    t0 = time.perf_counter()
    warm_up_kernels()   # compiles, or loads the numba cache (see mapper/kernels.py)
    warm_up_s = time.perf_counter() - t0
    rgb, depth, k, source = _test_frame()
    probs = soft_probs(np.random.default_rng(0), depth.shape)
    pose = np.eye(4)
    vmap = SemanticVoxelMap(MINC_CLASSES, 0.02)                     # compiled kernels (default)
    ref = SemanticVoxelMap(MINC_CLASSES, 0.02, backend="numpy")     # the numpy reference
    one = SemanticVoxelMap(MINC_CLASSES, 0.02, threads=1)           # compiled, one thread
    for m in (vmap, ref, one):
        m.integrate_frame(depth, probs, k, pose, color=rgb)  # warm-up (imports, caches)
    s_rgb, s_depth, s_k, s_probs = _service_frame(rgb, depth, k)
    smap = SemanticVoxelMap(MINC_CLASSES, 0.02)
    smap.integrate_frame(s_depth, s_probs, s_k, pose, color=s_rgb)

    empty_maps = iter([SemanticVoxelMap(MINC_CLASSES, 0.02) for _ in range(repeats)])

    def fresh():  # into an empty map (built outside the timing)
        next(empty_maps).integrate_frame(depth, probs, k, pose, color=rgb)

    # Open3D baseline: TSDF + colour VoxelBlockGrid, 16^3 blocks, same frame and pose
    dev = o3c.Device("CPU:0")
    grid = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight", "color"), (o3c.float32, o3c.float32, o3c.float32),
                                         ((1,), (1,), (3,)), 0.02, 16, 4000, dev)
    depth_mm = metres_to_depth_units(depth)  # Open3D takes (uint16, uint8) or (float, float)
    depth_img = o3d.t.geometry.Image(o3c.Tensor(depth_mm))
    color_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb)))
    kt = o3c.Tensor(k.matrix())
    ext = o3c.Tensor(np.linalg.inv(pose))

    def o3d_integrate():
        blocks = grid.compute_unique_block_coordinates(depth_img, kt, ext, 1000.0, 4.0)
        grid.integrate(blocks, depth_img, color_img, kt, ext, 1000.0, 4.0)

    o3d_integrate()
    # interleaved rounds (every variant, then Open3D): on a shared machine the load drifts
    # within seconds, so timing one after the other in blocks can swing the ratio by +-30 %
    fns = {"again": lambda: vmap.integrate_frame(depth, probs, k, pose, color=rgb),
           "fresh": fresh,
           "stride2": lambda: vmap.integrate_frame(depth, probs, k, pose, color=rgb, stride=2),
           "numpy": lambda: ref.integrate_frame(depth, probs, k, pose, color=rgb),
           "one_thread": lambda: one.integrate_frame(depth, probs, k, pose, color=rgb),
           "service1": lambda: smap.integrate_frame(s_depth, s_probs, s_k, pose, color=s_rgb),
           "service2": lambda: smap.integrate_frame(s_depth, s_probs, s_k, pose, color=s_rgb, stride=2),
           "base": o3d_integrate}
    runs = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            runs[name] += _timed(fn, 1)
    st = {name: _stats(r) for name, r in runs.items()}
    base = st["base"]["median_ms"]
    return {
        "frame": source, "resolution": [int(depth.shape[1]), int(depth.shape[0])],
        "classes": len(MINC_CLASSES), "voxel_size_m": 0.02,
        "points": int(np.count_nonzero((depth >= 0.1) & (depth <= 4.0))),
        "voxels_per_frame": len(vmap),
        "mapper_threads": mapper_threads(), "jit_warm_up_s": warm_up_s,
        "ours_update_existing": st["again"], "ours_into_empty_map": st["fresh"],
        "ours_stride2": st["stride2"], "numpy_reference_update_existing": st["numpy"],
        "ours_update_existing_1_thread": st["one_thread"],
        "open3d_vbg_tsdf_color": st["base"],
        "ratio_median": st["again"]["median_ms"] / base,
        "ratio_into_empty_map_median": st["fresh"]["median_ms"] / base,
        "ratio_paired_median": float(np.median(np.asarray(runs["again"]) / np.asarray(runs["base"]))),
        "ratio_stride2_median": st["stride2"]["median_ms"] / base,
        "ratio_numpy_reference_median": st["numpy"]["median_ms"] / base,
        "ratio_1_thread_median": st["one_thread"]["median_ms"] / base,
        "service_540x960_probs500": {"points": int(np.count_nonzero((s_depth >= 0.1) & (s_depth <= 4.0))),
                                     "stride1": st["service1"], "stride2": st["service2"]},
        "target_ratio": 1.0,
    }


def build_million_voxel_map(n_side: int = 1000, voxel_size_m: float = 0.02, seed: int = 0):
    """A 1 M-voxel map: a rolling 20 m x 20 m terrain surface, one voxel per (x, y) column."""
    from matmap.mapper.voxel_map import SemanticVoxelMap
    rng = np.random.default_rng(seed)
    vmap = SemanticVoxelMap(MINC_CLASSES, voxel_size_m)
    x, y = np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="ij")
    z = np.rint(20 * np.sin(x / 80.0) * np.cos(y / 60.0)).astype(np.int64)
    pts = (np.stack([x.ravel(), y.ravel(), z.ravel()], 1) + 0.5) * voxel_size_m
    for chunk in np.array_split(np.arange(pts.shape[0]), 8):
        probs = soft_probs(rng, (chunk.size,)).T.copy()  # [N,C]
        vmap.integrate_points(pts[chunk], probs)
    return vmap


def bench_query(repeats: int = 200, n_side: int = 1000) -> dict:
    t0 = time.perf_counter()
    vmap = build_million_voxel_map(n_side)
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(1)
    extent = n_side * vmap.voxel_size_m
    res = {"map_voxels": len(vmap), "build_s": build_s}
    kinds = {
        "aabb_1m": lambda c: vmap.query_aabb(c - 0.5, c + 0.5),
        "aabb_4m": lambda c: vmap.query_aabb(c - 2.0, c + 2.0),
        "obb_1m": lambda c: vmap.query_obb(c, (1.0, 1.0, 1.0), _rot_z(0.6)),
        "sphere_r0.5m": lambda c: vmap.query_sphere(c, 0.5),
        "point": lambda c: vmap.query_point(c),
    }
    for name, q in kinds.items():
        ms, counts = [], []
        for _ in range(repeats):
            c = np.array([rng.uniform(1, extent - 1), rng.uniform(1, extent - 1), 0.0])
            t1 = time.perf_counter()
            ans = q(c)
            ms.append((time.perf_counter() - t1) * 1e3)
            counts.append(ans.voxel_count)
        res[name] = {**_stats(ms), "mean_voxels_answered": float(np.mean(counts))}
    res["target_median_ms"] = 5.0
    return res


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def fusion_view_png(path, vmap, gt_labels: np.ndarray, title: str) -> Path:
    """Side by side: fused voxel labels | ground-truth voxel labels | legend."""
    import cv2
    from matmap.mapper.classes import palette_array
    from matmap.devkit.render import default_view, legend, splat
    v = vmap.voxel_arrays()
    pal = palette_array(None, vmap.num_classes)
    pose, k = default_view(v.centers, 640, 480)
    wrong = v.labels != gt_labels
    panels = [splat(v.centers, pal[v.labels], vmap.voxel_size_m, pose, k),
              splat(v.centers, pal[gt_labels], vmap.voxel_size_m, pose, k),
              splat(v.centers, np.where(wrong[:, None], [220, 30, 30], [200, 200, 200]).astype(np.uint8),
                    vmap.voxel_size_m, pose, k)]
    for img, text in zip(panels, ("fused map", "ground truth", "wrong voxels (red)")):
        cv2.putText(img, text, (10, 470), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    img = np.hstack(panels + [legend(vmap.class_names, pal, np.bincount(gt_labels, minlength=vmap.num_classes), 480)])
    cv2.putText(img, title, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img[:, :, ::-1])
    return path


def bench_fusion(frames: int = 24, width: int = 320, height: int = 240, seed: int = 0, progress: bool = True,
                 view_png: Path | None = None) -> dict:
    """Synthetic multi-view run: single-frame accuracy vs fused, and uint8 vs float32 storage."""
    from matmap.mapper.geometry import Intrinsics
    from matmap.devkit.synthetic import corrupt_probabilities, make_scene, orbit_poses
    from matmap.mapper.voxel_map import SemanticVoxelMap
    k = Intrinsics(width, height, 0.82 * width, 0.82 * width, width / 2 - 0.5, height / 2 - 0.5)
    scene = make_scene(seed)
    rng = np.random.default_rng(seed + 1)
    q_map = SemanticVoxelMap(MINC_CLASSES, 0.02)
    f_map = SemanticVoxelMap(MINC_CLASSES, 0.02, log_storage="float32")
    single_map = SemanticVoxelMap(MINC_CLASSES, 0.02)
    pixel_acc, single_voxel_acc = [], []
    it = orbit_poses(frames)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="fusion bench", unit="frame")
    for i, pose in enumerate(it):
        f = scene.render(pose, k)
        probs = corrupt_probabilities(f.labels, rng)
        valid = f.labels != 255
        pixel_acc.append(float(np.mean(probs.argmax(0)[valid] == f.labels[valid])))
        q_map.integrate_frame(f.depth_m, probs, k, pose, color=f.rgb)
        f_map.integrate_frame(f.depth_m, probs, k, pose, color=f.rgb)
        if i % 6 == 0:  # a one-frame map: voxel accuracy without fusion
            single_map = SemanticVoxelMap(MINC_CLASSES, 0.02)
            single_map.integrate_frame(f.depth_m, probs, k, pose)
            sv = single_map.voxel_arrays()
            single_voxel_acc.append(float(np.mean(sv.labels == scene.surface_labels(sv.centers))))
    qv, fv = q_map.voxel_arrays(), f_map.voxel_arrays()
    gt = scene.surface_labels(qv.centers)
    assert np.array_equal(qv.centers, fv.centers)
    fused = float(np.mean(qv.labels == gt))
    fused_f32 = float(np.mean(fv.labels == gt))
    multi = qv.observations >= 3
    st = q_map.stats()
    if view_png is not None:
        fusion_view_png(view_png, q_map, gt, f"{frames} frames: single-frame pixel accuracy "
                        f"{np.mean(pixel_acc):.1%}, fused voxel accuracy {fused:.1%}")
    return {
        "frames": frames, "resolution": [width, height], "voxels": st.voxels,
        "single_frame_pixel_accuracy": float(np.mean(pixel_acc)),
        "single_frame_voxel_accuracy": float(np.mean(single_voxel_acc)),
        "fused_voxel_accuracy": fused, "fused_voxel_accuracy_float32": fused_f32,
        "fused_voxel_accuracy_seen_3plus": float(np.mean(qv.labels[multi] == gt[multi])),
        "gain_points": 100 * (fused - float(np.mean(pixel_acc))), "target_gain_points": 8.0,
        "memory": {"bytes": st.bytes, "bytes_per_voxel": st.bytes_per_voxel, "target_bytes_per_voxel": 32.0,
                   "float32_reference_bytes_per_voxel": f_map.stats().bytes_per_voxel,
                   "argmax_agreement_uint8_vs_float32": float(np.mean(qv.labels == fv.labels)),
                   "target_agreement": 0.999},
    }


def bench_odometry() -> dict:
    from matmap.mapper.odometry import OdometryTracker, trajectory_errors
    from matmap.mapper.sequences import open_sequence
    data = shared_data_dir()
    if data is None or not (data / REDWOOD).is_dir():
        return {"skipped": "../shared/data/rgbd/redwood_livingroom is absent"}
    seq = open_sequence(data / REDWOOD)
    tracker = OdometryTracker(seq.intrinsics, initial_pose=seq.poses[0],
                              keyframe_translation_m=0.0, keyframe_rotation_deg=0.0)
    est, ms, ok = [], [], []
    for f in seq:
        t0 = time.perf_counter()
        r = tracker.track(f.rgb, f.depth_m)
        ms.append((time.perf_counter() - t0) * 1e3)
        est.append(r.camera_to_world)
        ok.append(r.success)
    out = trajectory_errors(est, seq.poses)
    out.update({"sequence": "redwood_livingroom (5 frames, frame-to-frame: every frame a keyframe)",
                "tracked": int(sum(ok)), "ms_per_frame": _stats(ms[1:])})
    return out


def bench_odometry_synthetic(frames: int = 12, width: int = 320, height: int = 240) -> dict:
    """Drift of frame-to-keyframe odometry along a synthetic orbit (exact ground-truth poses)."""
    from matmap.mapper.geometry import Intrinsics
    from matmap.mapper.odometry import OdometryTracker, trajectory_errors
    from matmap.devkit.synthetic import make_scene, orbit_poses
    k = Intrinsics(width, height, 0.82 * width, 0.82 * width, width / 2 - 0.5, height / 2 - 0.5)
    scene = make_scene(0)
    poses = orbit_poses(frames, arc_deg=40.0)
    tracker = OdometryTracker(k, initial_pose=poses[0])
    est, ok = [], []
    for p in poses:
        f = scene.render(p, k)
        r = tracker.track(f.rgb, f.depth_m)
        est.append(r.camera_to_world)
        ok.append(r.success)
    out = trajectory_errors(est, poses)
    out.update({"sequence": f"synthetic orbit, {frames} frames over 40 deg, {width}x{height}",
                "tracked": int(sum(ok)), "keyframes": tracker.keyframes})
    return out


def run(progress: bool = True, quick: bool = False, artifacts_dir: Path | None = None) -> dict:
    """All mapper benchmarks; artifacts_dir (optional) receives fusion_map_view.png."""
    t0 = time.perf_counter()
    out = {"bench": "map"}
    out["integrate"] = bench_integrate(repeats=5 if quick else 15)
    out["query"] = bench_query(repeats=30 if quick else 200)
    view = None if artifacts_dir is None else Path(artifacts_dir) / "fusion_map_view.png"
    fusion = bench_fusion(frames=8 if quick else 24, progress=progress, view_png=view)
    if view is not None:
        fusion["view_png"] = str(view)
    out["memory"] = fusion.pop("memory")
    out["fusion"] = fusion
    out["odometry"] = bench_odometry()
    out["odometry_synthetic"] = bench_odometry_synthetic(frames=6 if quick else 12)
    out["targets_met"] = {
        "integrate_ratio_le_1": out["integrate"]["ratio_median"] <= 1.0,
        "query_median_le_5ms": out["query"]["aabb_1m"]["median_ms"] <= 5.0,
        "bytes_per_voxel_le_32": out["memory"]["bytes_per_voxel"] <= 32.0,
        "argmax_agreement_ge_99.9": out["memory"]["argmax_agreement_uint8_vs_float32"] >= 0.999,
        "fusion_gain_ge_8_points": out["fusion"]["gain_points"] >= 8.0,
    }
    out["seconds"] = time.perf_counter() - t0
    return out
