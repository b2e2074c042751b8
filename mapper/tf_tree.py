"""A TF tree (ROS /tf and /tf_static) that answers "pose of frame B in frame A at time t".

Why: a robot's camera pose is a chain (map -> odom -> base_link -> camera_link ->
camera_color_optical_frame), part static, part moving, each edge sampled at its own rate.
`lookup(world, camera, t)` composes the chain into the row-major 4x4 camera-to-world matrix
the mapper takes. Each edge is `T_parent_child` (the child's pose in the parent, as in a
geometry_msgs/TransformStamped). A moving edge is interpolated between the samples around t
(translation linearly, rotation by slerp); t outside its samples is accepted within
`tolerance_ns` of the nearest one (that sample is used), else the lookup fails.
"""
from __future__ import annotations

from bisect import bisect_left
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def matrix_from_tq(translation, quaternion_xyzw) -> np.ndarray:
    """4x4 float64 from a translation (x, y, z) and a quaternion (x, y, z, w)."""
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(np.asarray(quaternion_xyzw, np.float64)).as_matrix()
    m[:3, 3] = np.asarray(translation, np.float64)
    return m


def tq_from_matrix(matrix) -> tuple[np.ndarray, np.ndarray]:
    """(translation (3,), quaternion x, y, z, w (4,)) of a rigid 4x4 matrix."""
    m = np.asarray(matrix, np.float64)
    return m[:3, 3].copy(), Rotation.from_matrix(m[:3, :3]).as_quat()


def invert(matrix: np.ndarray) -> np.ndarray:
    r, t = matrix[:3, :3], matrix[:3, 3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t
    return out


class TfLookupError(LookupError):
    """A frame is unknown, the frames are not connected, or a moving edge has no sample near t."""


@dataclass
class _Edge:
    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)
    translations: list[np.ndarray] = field(default_factory=list)
    quaternions: list[np.ndarray] = field(default_factory=list)
    _sorted: bool = True

    def add(self, stamp_ns: int, translation, quaternion) -> None:
        if self.static:  # a re-published static transform replaces the old one
            self.stamps, self.translations, self.quaternions = [], [], []
        if self.stamps and stamp_ns < self.stamps[-1]:
            self._sorted = False
        self.stamps.append(int(stamp_ns))
        self.translations.append(np.asarray(translation, np.float64))
        self.quaternions.append(np.asarray(quaternion, np.float64))

    def _sort(self) -> None:
        if not self._sorted:
            order = np.argsort(self.stamps, kind="stable")
            self.stamps = [self.stamps[i] for i in order]
            self.translations = [self.translations[i] for i in order]
            self.quaternions = [self.quaternions[i] for i in order]
            self._sorted = True

    def at(self, stamp_ns: int, tolerance_ns: int, child: str) -> np.ndarray:
        if self.static:
            return matrix_from_tq(self.translations[-1], self.quaternions[-1])
        self._sort()
        i = bisect_left(self.stamps, stamp_ns)
        if i < len(self.stamps) and self.stamps[i] == stamp_ns:
            return matrix_from_tq(self.translations[i], self.quaternions[i])
        if 0 < i < len(self.stamps):
            t0, t1 = self.stamps[i - 1], self.stamps[i]
            a = (stamp_ns - t0) / (t1 - t0)
            rot = Slerp([0.0, 1.0], Rotation.from_quat([self.quaternions[i - 1], self.quaternions[i]]))([a])[0]
            m = np.eye(4)
            m[:3, :3] = rot.as_matrix()
            m[:3, 3] = (1 - a) * self.translations[i - 1] + a * self.translations[i]
            return m
        j = 0 if i == 0 else len(self.stamps) - 1
        gap = abs(self.stamps[j] - stamp_ns)
        if gap <= tolerance_ns:
            return matrix_from_tq(self.translations[j], self.quaternions[j])
        raise TfLookupError(f"transform {self.parent} -> {child}: no sample within {tolerance_ns / 1e9:g} s of "
                           f"t={stamp_ns / 1e9:.9f} (samples span {self.stamps[0] / 1e9:.9f}.."
                           f"{self.stamps[-1] / 1e9:.9f}, nearest {gap / 1e9:.6f} s away)")


class TfTree:
    """Edges keyed by child frame (TF allows one parent per frame)."""

    def __init__(self) -> None:
        self.edges: dict[str, _Edge] = {}

    def add(self, parent: str, child: str, stamp_ns: int, translation, quaternion, *, static: bool) -> None:
        parent, child = parent.lstrip("/"), child.lstrip("/")
        edge = self.edges.get(child)
        if edge is None or edge.parent != parent or edge.static != static:
            edge = self.edges[child] = _Edge(parent, static)
        edge.add(stamp_ns, translation, quaternion)

    def frames(self) -> set[str]:
        return set(self.edges) | {e.parent for e in self.edges.values()}

    def _chain(self, frame: str) -> list[str]:
        """frame, its parent, ..., the root."""
        chain, seen = [frame], {frame}
        while chain[-1] in self.edges:
            parent = self.edges[chain[-1]].parent
            if parent in seen:
                raise TfLookupError(f"the TF tree has a cycle through {parent!r}")
            chain.append(parent)
            seen.add(parent)
        return chain

    def root_of(self, frame: str) -> str:
        return self._chain(frame.lstrip("/"))[-1]

    def _down(self, chain: list[str], stamp_ns: int, tolerance_ns: int) -> np.ndarray:
        """T_chain[-1]_chain[0]: the pose of chain[0] in the ancestor chain[-1]."""
        m = np.eye(4)
        for child in chain[:-1]:
            m = self.edges[child].at(stamp_ns, tolerance_ns, child) @ m
        return m

    def lookup(self, target: str, source: str, stamp_ns: int, tolerance_ns: int = 0) -> np.ndarray:
        """T_target_source at stamp_ns: maps points in `source` to `target` (for target = world
        and source = the camera's optical frame: camera_to_world)."""
        target, source = target.lstrip("/"), source.lstrip("/")
        known = self.frames()
        for name in (target, source):
            if name not in known:
                raise TfLookupError(f"frame {name!r} is not in the TF tree (frames: {sorted(known)})")
        up_source, up_target = self._chain(source), self._chain(target)
        common = next((f for f in up_source if f in set(up_target)), None)
        if common is None:
            raise TfLookupError(f"frames {target!r} and {source!r} are not connected in the TF tree "
                               f"(roots {up_target[-1]!r} and {up_source[-1]!r})")
        a_source = self._down(up_source[:up_source.index(common) + 1], stamp_ns, tolerance_ns)
        a_target = self._down(up_target[:up_target.index(common) + 1], stamp_ns, tolerance_ns)
        return invert(a_target) @ a_source
