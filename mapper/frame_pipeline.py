"""The one per-frame pipeline: track -> keyframe -> integrate -> TSDF -> counters.

Used by the gRPC Mapping servicer (one `FramePipeline` per session), by `matmap map` and by
anything else that fuses RGB-D frames (a robot's streaming RPC, offline tools). It owns the
domain decisions so the transport only translates messages:

    pipeline = FramePipeline(voxel_map, intrinsics, FrameConfig(...), tracker=None, tsdf=None)
    result = pipeline.process(rgb, depth_m, probs, camera_to_world)   # -> FrameResult
    result.integrated, result.skipped, result.tracking, result.camera_to_world, result.points

Stable API (others build on it):
- `FramePipeline(voxel_map, intrinsics, config=FrameConfig(), *, tracker=None, tsdf=None,
  frames_received=0, frames_integrated=0, last_keyframe_pose=None)`; `from_map_config(...)`
  builds the map, tracker and TSDF from a MapConfig/FrameConfig.
- `check_camera(camera_to_world, field)`: the cheap bounded-translation check (OutOfRangeError)
  a caller runs before any expensive work (decode, inference).
- `process(rgb, depth_m, probs, camera_to_world=None, *, before_change=None) -> FrameResult`.
  `probs` is float32 [C, h, w] or a zero-argument callable returning it (called only when the
  frame will be fused: tools segment keyframes only). `before_change()` runs after every
  check and before the first change to the map (the service's last deadline check); if it
  raises, nothing changed except `frames_received`.
- `frames_received`, `frames_integrated`, `last_keyframe_pose` (the session counters).

Poses: with a tracker (odometry) the pose comes from it and `camera_to_world` is ignored;
otherwise the caller's pose is used (no pose: not integrated, `Skip.NO_POSE`). Keyframes:
the tracker's decision, or motion since the last fused frame >= keyframe_translation_m /
keyframe_rotation_deg. Colour of any size is resized to the depth size (INTER_AREA) for
tracking, voxel colour and the TSDF. Not thread-safe: the caller serialises frames of one
map (the service holds the session lock).
"""
from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field
from typing import Callable, Optional, Union

import cv2
import numpy as np

from matmap.mapper.config import FRAME_DEFAULTS, MAP_DEFAULTS, FrameConfig, MapConfig
from matmap.mapper.errors import OverBudgetError
from matmap.mapper.geometry import Intrinsics
from matmap.mapper.voxel_map import SemanticVoxelMap

Probs = Union[np.ndarray, Callable[[], np.ndarray]]
TSDF_INITIAL_BLOCKS = 256   # Open3D VoxelBlockGrid capacity at start, far below Open3D's usual (docs/mapper.md)


class Tracking(str, enum.Enum):
    """Where the frame's pose came from."""

    CLIENT_POSE = "client_pose"   # the caller's pose (no tracker)
    OK = "ok"                     # odometry tracked the frame
    LOST = "lost"                 # odometry lost track (not integrated)
    NO_POSE = "no_pose"           # no tracker and no pose given (not integrated)


class Skip(str, enum.Enum):
    """Why a frame was not integrated."""

    TRACKING_LOST = "tracking_lost"
    NO_POSE = "no_pose"
    NOT_KEYFRAME = "not_keyframe"   # keyframes_only and the camera barely moved


@dataclass(frozen=True)
class FrameResult:
    """What one frame did. `camera_to_world` is the pose used (float64 4x4; None without one)."""

    tracking: Tracking
    camera_to_world: Optional[np.ndarray]
    keyframe: bool
    integrated: bool
    skipped: Optional[Skip] = None     # None when integrated
    points: int = 0                    # valid depth pixels fused
    voxels_updated: int = 0            # voxels that received the frame's measurement
    voxels_created: int = 0
    voxels_evicted: int = 0
    voxels_refused: int = 0
    frames_received: int = 0           # the pipeline's counters after this frame
    frames_integrated: int = 0
    seconds: dict = field(default_factory=dict)   # track, segment, integrate, tsdf (those that ran)


def motion_keyframe(last_pose: Optional[np.ndarray], pose: np.ndarray, config: FrameConfig) -> bool:
    """True when `pose` moved at least the config's translation or rotation from last_pose."""
    if last_pose is None:
        return True
    delta = np.linalg.inv(last_pose) @ pose
    translation = float(np.linalg.norm(delta[:3, 3]))
    angle = float(np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1))))
    return translation >= config.keyframe_translation_m or angle >= config.keyframe_rotation_deg


def tsdf_capacity_limit(max_blocks: int) -> int:
    """Most block slots a TSDF grid may allocate: the power of two >= 2 * max_blocks, so that a
    grid holding max_blocks can still take a frame touching as many again."""
    return 1 << max(0, (2 * max_blocks - 1).bit_length())


class FramePipeline:
    """One map's frame path (see the module docstring)."""

    def __init__(self, voxel_map, intrinsics: Intrinsics, config: FrameConfig = FRAME_DEFAULTS, *,
                 tracker=None, tsdf=None, frames_received: int = 0, frames_integrated: int = 0,
                 last_keyframe_pose: Optional[np.ndarray] = None) -> None:
        self.voxel_map = voxel_map            # mapper.voxel_map.SemanticVoxelMap
        self.intrinsics = intrinsics          # of the depth image
        self.config = config
        self.tracker = tracker                # mapper.odometry.OdometryTracker | None
        self.tsdf = tsdf                      # mapper.tsdf.DenseGeometry | None
        self.frames_received = int(frames_received)
        self.frames_integrated = int(frames_integrated)
        self.last_keyframe_pose = None if last_keyframe_pose is None else np.asarray(last_keyframe_pose, np.float64)

    @classmethod
    def from_map_config(cls, class_names, intrinsics: Intrinsics, map_config: MapConfig = MAP_DEFAULTS,
                        config: FrameConfig = FRAME_DEFAULTS, *, odometry: bool = False, tsdf: bool = False,
                        voxel_map=None, initial_pose: Optional[np.ndarray] = None, **counters) -> "FramePipeline":
        """Build the map (unless given), the odometry tracker and the TSDF from the configs.
        initial_pose: where odometry starts (a resumed session: its last fused pose)."""
        if voxel_map is None:
            voxel_map = SemanticVoxelMap.from_config(class_names, map_config)
        tracker = dense = None
        if odometry:  # Open3D (heavy) only when a session tracks or keeps a TSDF
            from matmap.mapper.odometry import OdometryTracker
            tracker = OdometryTracker(intrinsics, initial_pose=initial_pose, min_depth=config.min_depth_m,
                                      max_depth=config.max_depth_m,
                                      keyframe_translation_m=config.keyframe_translation_m,
                                      keyframe_rotation_deg=config.keyframe_rotation_deg)
        if tsdf:
            from matmap.mapper.tsdf import DenseGeometry
            dense = DenseGeometry(voxel_map.voxel_size_m, initial_blocks=TSDF_INITIAL_BLOCKS,
                                  max_depth=config.max_depth_m)
        return cls(voxel_map, intrinsics, config, tracker=tracker, tsdf=dense, **counters)

    # ------------------------------------------------------------------ checks before work
    def check_camera(self, camera_to_world: np.ndarray, field: str = "camera_to_world",
                     intrinsics: Optional[Intrinsics] = None) -> None:
        """Bounded translation (OutOfRangeError naming `field`): all the camera sees fits the map.
        intrinsics: another camera of the session (default: the pipeline's)."""
        self.voxel_map.check_camera(camera_to_world, intrinsics or self.intrinsics, self.config.max_depth_m, field)

    # ------------------------------------------------------------------ the frame
    def process(self, rgb: np.ndarray, depth_m: np.ndarray, probs: Probs,
                camera_to_world: Optional[np.ndarray] = None, *,
                before_change: Optional[Callable[[], None]] = None,
                intrinsics: Optional[Intrinsics] = None) -> FrameResult:
        """Track, decide, fuse one frame; see the module docstring. rgb uint8 [H, W, 3] (any
        size), depth_m float32 [h, w] metres at the intrinsics size. intrinsics: the camera that
        took this frame when the map has several (default: the pipeline's; no tracker then)."""
        if intrinsics is not None and self.tracker is not None and intrinsics != self.intrinsics:
            raise ValueError("odometry tracks one camera: a frame of another camera needs a client pose")
        k = intrinsics or self.intrinsics
        seconds: dict[str, float] = {}
        depth_h, depth_w = depth_m.shape
        rgb_d = rgb if rgb.shape[:2] == (depth_h, depth_w) else \
            cv2.resize(rgb, (depth_w, depth_h), interpolation=cv2.INTER_AREA)
        if self.tracker is not None:
            t0 = time.perf_counter()
            track = self.tracker.track(rgb_d, depth_m)
            seconds["track"] = time.perf_counter() - t0
            pose = np.asarray(track.camera_to_world, np.float64)
            tracking = Tracking.OK if track.success else Tracking.LOST
            keyframe = bool(track.is_keyframe)
        elif camera_to_world is None:
            pose, tracking, keyframe = None, Tracking.NO_POSE, False
        else:
            pose = np.asarray(camera_to_world, np.float64)
            tracking = Tracking.CLIENT_POSE
            keyframe = motion_keyframe(self.last_keyframe_pose, pose, self.config)
        self.frames_received += 1
        skip = {Tracking.LOST: Skip.TRACKING_LOST, Tracking.NO_POSE: Skip.NO_POSE}.get(tracking)
        if skip is None and self.config.keyframes_only and not keyframe:
            skip = Skip.NOT_KEYFRAME
        if skip is not None:
            return self._result(tracking, pose, keyframe, seconds, skipped=skip)
        if callable(probs):
            t0 = time.perf_counter()
            probs = probs()
            seconds["segment"] = time.perf_counter() - t0
        plan = self._tsdf_plan(depth_m, pose, k)  # refused before any map changes
        if before_change is not None:
            before_change()
        c = self.config
        t0 = time.perf_counter()
        stats = self.voxel_map.integrate_frame(depth_m, probs, k, pose, color=rgb_d,
                                               min_depth=c.min_depth_m, max_depth=c.max_depth_m,
                                               stride=int(c.pixel_stride))
        seconds["integrate"] = time.perf_counter() - t0
        if self.tsdf is not None:
            t0 = time.perf_counter()
            self.tsdf.integrate(depth_m, rgb_d, k, pose, plan=plan)
            seconds["tsdf"] = time.perf_counter() - t0
        self.frames_integrated += 1
        self.last_keyframe_pose = pose
        return self._result(tracking, pose, keyframe, seconds, points=int(stats.points),
                            voxels_updated=int(stats.voxels_updated), voxels_created=int(stats.voxels_created),
                            voxels_evicted=int(stats.voxels_evicted), voxels_refused=int(stats.voxels_refused))

    def _result(self, tracking, pose, keyframe, seconds, *, skipped: Optional[Skip] = None, **counts) -> FrameResult:
        return FrameResult(tracking=tracking, camera_to_world=pose, keyframe=keyframe, integrated=skipped is None,
                           skipped=skipped, frames_received=self.frames_received,
                           frames_integrated=self.frames_integrated, seconds=seconds, **counts)

    def _tsdf_plan(self, depth_m: np.ndarray, pose: np.ndarray, intrinsics: Optional[Intrinsics] = None):
        """The frame's TSDF blocks, refused (OverBudgetError) when the grid would pass
        max_tsdf_blocks: a moving camera must not grow the dense grid by gigabytes."""
        if self.tsdf is None:
            return None
        plan = self.tsdf.plan(depth_m, intrinsics or self.intrinsics, pose)
        cap = self.config.max_tsdf_blocks
        if plan.coords is None or cap is None:  # no valid depth pixel: the grid cannot grow
            return plan
        held = self.tsdf.blocks
        if held + plan.new_blocks > cap or plan.capacity_after > tsdf_capacity_limit(cap):
            raise OverBudgetError(
                f"would add {plan.new_blocks} TSDF blocks to the {held} this session holds "
                f"(touching {int(plan.coords.shape[0])}), over max_tsdf_blocks={cap} (MATMAP_MAX_TSDF_BLOCKS, "
                f"~85 KiB each); nothing was integrated. Lower config.max_depth_m, or export the mesh and "
                f"continue in a new session", "frame")
        return plan
