"""The single source of the mapper's defaults: `MapConfig` (the map) and `FrameConfig` (how a
frame reaches it).

Why one place: the voxel size, depth range, floor and the rest used to be re-listed in the
voxel map's signature, the snapshot header, the service's validation, the sessions and the
docs, and drifted. Everyone now reads these dataclasses: `SemanticVoxelMap.from_config`,
`persistence` (writes and reads `dataclasses.asdict(map.config)`), `service.validation`
(fills zero-valued proto fields from `MAP_DEFAULTS` / `FRAME_DEFAULTS`), the proto comments
and docs/mapper.md ("Settings").
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional


@dataclass(frozen=True)
class MapConfig:
    """Settings of one SemanticVoxelMap (saved in its snapshots)."""

    voxel_size_m: float = 0.02            # edge of a voxel (m)
    probability_floor: float = 1e-3       # smallest class probability a measurement may carry (< 1/C)
    measurement_confidence: float = 1.0   # mixes each measurement with uniform: 1 = trust fully
    max_voxels: Optional[int] = None      # voxel cap (None = unlimited)
    eviction: str = "farthest"            # over the cap: "farthest" voxels go, or "refuse" new ones
    eviction_low_water: float = 0.9       # 'farthest' evicts down to this fraction of max_voxels
    clearing_radius_m: Optional[float] = None  # keep only voxels within this radius of the camera
    log_storage: str = "uint8"            # per-class log-probabilities: "uint8" (quantised) or "float32"
    log_range: float = 40.0               # uint8 storage: log-probabilities clipped to [-log_range, 0]

    def replace(self, **changes) -> "MapConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "MapConfig":
        """The fields of `values` this class knows (others, e.g. a snapshot's arrays, are ignored);
        missing ones take their defaults."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in names})


@dataclass(frozen=True)
class FrameConfig:
    """How frames are selected and fused (mapper.frame_pipeline.FramePipeline)."""

    min_depth_m: float = 0.1              # depth pixels outside [min_depth_m, max_depth_m] are not fused
    max_depth_m: float = 4.0
    pixel_stride: int = 1                 # fuse every n-th depth pixel per axis
    keyframes_only: bool = False          # fuse only keyframes (as the paper did)
    keyframe_translation_m: float = 0.10  # a keyframe after this motion since the last fused frame ...
    keyframe_rotation_deg: float = 10.0   # ... or this rotation
    max_tsdf_blocks: Optional[int] = None  # refuse a frame that would grow the TSDF past this (None: no cap)

    def replace(self, **changes) -> "FrameConfig":
        return dataclasses.replace(self, **changes)


MAP_DEFAULTS = MapConfig()
FRAME_DEFAULTS = FrameConfig()
