"""Map a sequence: segment each frame, get its pose, fuse it into a SemanticVoxelMap.

Poses come from the frames (client or trajectory file) or, with `odometry`, from an
OdometryTracker; with keyframes_only the map fuses only keyframes, as the paper did.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from matmap.mapper.geometry import Intrinsics


@dataclass
class MappingResult:
    frames: int = 0
    integrated: int = 0
    tracking_failures: int = 0
    skipped_no_pose: int = 0
    poses: list = field(default_factory=list)          # camera-to-world used per frame (None if skipped)
    seconds: dict = field(default_factory=lambda: {"segment": 0.0, "odometry": 0.0, "integrate": 0.0})


def map_sequence(frames: Iterable, segment_fn: Callable[[np.ndarray], np.ndarray], voxel_map, *,
                 odometry=None, progress: bool = True, intrinsics: Intrinsics | None = None,
                 keyframes_only: bool = False, stride: int = 1, min_depth: float = 0.1,
                 max_depth: float = 4.0, tsdf=None, max_frames: int | None = None) -> MappingResult:
    """Fuse frames into voxel_map; returns counts, poses and time per stage.

    frames: iterable of objects with rgb uint8 [H,W,3], depth_m float32 [H,W] and
    camera_to_world (4x4 or None), e.g. a mapper.sequences.Sequence (whose .intrinsics is used
    unless `intrinsics` is given). segment_fn(rgb) -> probs float32 [C,h,w].
    odometry: an OdometryTracker; poses then come from it instead of the frames.
    tsdf: optional mapper.tsdf.DenseGeometry fused with the same poses.
    """
    k = intrinsics or getattr(frames, "intrinsics", None)
    if k is None:
        raise ValueError("map_sequence needs intrinsics (pass intrinsics= or frames with .intrinsics)")
    total = len(frames) if hasattr(frames, "__len__") else None
    if max_frames is not None and total is not None:
        total = min(total, max_frames)
    it = iter(frames)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, total=total, desc="mapping", unit="frame")
    res = MappingResult()
    for frame in it:
        if max_frames is not None and res.frames >= max_frames:
            break
        res.frames += 1
        pose, is_key = frame.camera_to_world, True
        if odometry is not None:
            t0 = time.perf_counter()
            tr = odometry.track(frame.rgb, frame.depth_m)
            res.seconds["odometry"] += time.perf_counter() - t0
            if not tr.success:
                res.tracking_failures += 1
                res.poses.append(None)
                continue
            pose, is_key = tr.camera_to_world, tr.is_keyframe
        if pose is None:
            res.skipped_no_pose += 1
            res.poses.append(None)
            continue
        res.poses.append(np.asarray(pose, np.float64))
        if keyframes_only and not is_key:
            continue
        t0 = time.perf_counter()
        probs = segment_fn(frame.rgb)
        t1 = time.perf_counter()
        voxel_map.integrate_frame(frame.depth_m, probs, k, pose, color=frame.rgb, stride=stride,
                                  min_depth=min_depth, max_depth=max_depth)
        if tsdf is not None:
            tsdf.integrate(frame.depth_m, frame.rgb, k, pose)
        res.seconds["segment"] += t1 - t0
        res.seconds["integrate"] += time.perf_counter() - t1
        res.integrated += 1
        if progress and hasattr(it, "set_postfix"):
            it.set_postfix(voxels=len(voxel_map), fused=res.integrated)
    return res
