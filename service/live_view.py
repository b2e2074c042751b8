"""The rerun view of a mapping run (rerun-sdk, the `view` extra; imported only when a view is
asked for): `MapView` logs labelled camera frames, camera poses, the semantic voxel map coloured
by material or by confidence, and per-material region boxes; `LiveViewPublisher` is the server
option (Settings.live_view) that pushes every session's frames and map to a viewer.

Entities (rerun's robotics conventions: right-handed, camera looks along +Z, RDF):
  world                          AnnotationContext: class id -> material name and colour (static)
  world/camera                   Transform3D camera-to-world, per frame on the `frame` timeline
  world/camera/image             Pinhole + Image (RGB, JPEG-compressed)
  world/camera/image/labels      SegmentationImage (class ids; coloured by the annotation context)
  world/map                      Points3D voxel centres (class_ids, or colours from confidence)
  world/regions/<material>       Boxes3D the extent of each material's voxels, labelled
Destinations: a .rrd file, `spawn` (a native viewer), `web` (rerun's web viewer served from this
process), or a viewer's gRPC address (`rerun+http://HOST:9876/proxy`: run `rerun` there).
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

log = logging.getLogger(__name__)


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        from matmap.service.cli_errors import USAGE, CliError
        raise CliError("the live view needs rerun-sdk: pip install 'matmap[view]'", USAGE) from None
    return rr


def confidence_colors(confidence: np.ndarray) -> np.ndarray:
    """uint8 [N,3]: low confidence dark blue -> high confidence yellow (a viridis-like ramp)."""
    c = np.clip(np.asarray(confidence, np.float32), 0.0, 1.0)[:, None]
    low, mid, high = np.array([68, 1, 84], np.float32), np.array([33, 145, 140], np.float32), np.array([253, 231, 37], np.float32)
    ramp = np.where(c < 0.5, low + (mid - low) * (c / 0.5), mid + (high - mid) * ((c - 0.5) / 0.5))
    return np.rint(ramp).astype(np.uint8)


class MapView:
    """One rerun recording of a mapping run."""

    def __init__(self, destination: str, *, classes: Sequence[str], palette: Sequence[tuple[int, int, int]],
                 application_id: str = "matmap", recording_name: Optional[str] = None) -> None:
        rr = self.rr = _rerun()
        self.rec = rr.RecordingStream(application_id)
        self.destination = destination
        if destination == "spawn":
            self.rec.spawn()
        elif destination.startswith("rerun+http"):
            self.rec.connect_grpc(destination)
        elif destination == "web":
            self.url = self.rec.serve_grpc()
            rr.serve_web_viewer(connect_to=self.url)
        else:
            Path(destination).parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(destination)
        if recording_name:
            self.rec.send_recording_name(recording_name)
        self.classes = list(classes)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.rec.log("world", rr.AnnotationContext(
            [rr.AnnotationInfo(id=i, label=name, color=tuple(int(v) for v in palette[i]))
             for i, name in enumerate(self.classes)]), static=True)

    def frame(self, index: int, rgb: np.ndarray, camera_to_world: Optional[np.ndarray], intrinsics,
              labels: Optional[np.ndarray] = None) -> None:
        """A camera frame: its pose (if known), image and, when given, its per-pixel labels."""
        rr = self.rr
        self.rec.set_time("frame", sequence=int(index))
        if camera_to_world is not None:
            pose = np.asarray(camera_to_world, np.float64)
            self.rec.log("world/camera", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        self.rec.log("world/camera/image", rr.Pinhole(
            focal_length=[float(intrinsics.fx), float(intrinsics.fy)],
            principal_point=[float(intrinsics.cx), float(intrinsics.cy)],
            resolution=[int(intrinsics.width), int(intrinsics.height)], camera_xyz=rr.ViewCoordinates.RDF))
        # JPEG in the recording: a 640x480 frame is ~40 kB instead of 900 kB raw
        self.rec.log("world/camera/image", rr.Image(np.ascontiguousarray(rgb)).compress(jpeg_quality=85))
        if labels is not None:
            self.rec.log("world/camera/image/labels", rr.SegmentationImage(np.ascontiguousarray(labels, np.uint8)))

    def voxel_map(self, centers: np.ndarray, labels: np.ndarray, confidence: np.ndarray, voxel_size_m: float,
                  *, color_by: str = "material") -> None:
        """The semantic voxel map as points one voxel wide, coloured by material or confidence."""
        rr = self.rr
        centers = np.asarray(centers, np.float32)
        radius = 0.5 * float(voxel_size_m)
        if color_by == "confidence":
            points = rr.Points3D(centers, colors=confidence_colors(confidence), radii=radius)
        elif color_by == "material":
            points = rr.Points3D(centers, class_ids=np.asarray(labels, np.uint16), radii=radius)
        else:
            raise ValueError(f"color_by must be 'material' or 'confidence', got {color_by!r}")
        self.rec.log("world/map", points)

    def semantic_map(self, centers: np.ndarray, labels: np.ndarray, confidence: np.ndarray, voxel_size_m: float,
                     *, color_by: str = "material") -> list[str]:
        """The voxel map and its region boxes (what every view logs at a map update); returns the
        materials that got a box."""
        self.voxel_map(centers, labels, confidence, voxel_size_m, color_by=color_by)
        return self.regions(centers, labels, voxel_size_m)

    def regions(self, centers: np.ndarray, labels: np.ndarray, voxel_size_m: float, min_voxels: int = 20) -> list[str]:
        """A box around each material's voxels (those with at least `min_voxels`); returns their names."""
        rr = self.rr
        centers, labels = np.asarray(centers, np.float32), np.asarray(labels)
        logged = []
        for class_id in np.unique(labels):
            mine = centers[labels == class_id]
            if len(mine) < min_voxels:
                continue
            lo, hi = mine.min(axis=0) - voxel_size_m / 2, mine.max(axis=0) + voxel_size_m / 2
            name = self.classes[int(class_id)]
            self.rec.log(f"world/regions/{name}", rr.Boxes3D(
                centers=[(lo + hi) / 2], half_sizes=[(hi - lo) / 2], class_ids=[int(class_id)],
                labels=[f"{name}: {len(mine)} voxels"]))
            logged.append(name)
        return logged

    def close(self) -> None:
        self.rec.flush()
        if self.destination not in ("spawn", "web"):
            self.rec.disconnect()




class LiveViewPublisher:
    """Settings.live_view: every mapping session's frames (image, pose used, labels) and, every
    `map_every_s`, its voxel map and region boxes, in one rerun recording per session.

    destination: a viewer's gRPC address (`rerun+http://HOST:PORT/proxy`; the operator runs
    `rerun`) or a folder (one SESSION_ID.rrd per session). The frame path only enqueues: a worker
    thread encodes and sends, and when `queue_items` are waiting a new item is dropped (counted in
    `dropped`), so a slow viewer never slows a robot.
    """

    def __init__(self, destination: str, classes: Sequence[str], palette: Sequence[tuple[int, int, int]], *,
                 map_every_s: float = 2.0, queue_items: int = 16) -> None:
        _rerun()  # fail at start, with the install hint, when rerun-sdk is missing
        self.destination = destination
        self.classes, self.palette = list(classes), [tuple(int(v) for v in c) for c in palette]
        self.map_every_s = float(map_every_s)
        self.dropped = 0
        self._views: dict[str, MapView] = {}
        self._last_map: dict[str, float] = {}
        self._queue: queue.Queue = queue.Queue(maxsize=queue_items)
        self._worker = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._worker.start()

    def map_due(self, session_id: str) -> bool:
        """Whether the session's map should be sent now (then call `voxel_map`)."""
        return time.monotonic() - self._last_map.get(session_id, -1e9) >= self.map_every_s

    def frame(self, session_id: str, index: int, rgb: np.ndarray, camera_to_world: Optional[np.ndarray],
              intrinsics, labels: Optional[np.ndarray]) -> None:
        self._put(("frame", session_id, (index, rgb, camera_to_world, intrinsics, labels)))

    def voxel_map(self, session_id: str, centers: np.ndarray, labels: np.ndarray, confidence: np.ndarray,
                  voxel_size_m: float) -> None:
        self._last_map[session_id] = time.monotonic()
        self._put(("map", session_id, (centers, labels, confidence, voxel_size_m)))

    def close_session(self, session_id: str) -> None:
        self._last_map.pop(session_id, None)
        self._put(("close", session_id, None), block=True)

    def close(self, timeout_s: float = 10.0) -> None:
        """Send what is queued, end every recording."""
        self._put(("stop", "", None), block=True)
        self._worker.join(timeout_s)

    def _put(self, item, block: bool = False) -> None:
        try:
            self._queue.put(item, block=block, timeout=5.0 if block else None)
        except queue.Full:
            self.dropped += 1

    def _view(self, session_id: str) -> MapView:
        view = self._views.get(session_id)
        if view is None:
            target = self.destination
            if not target.startswith("rerun+http"):
                target = str(Path(target) / f"{session_id}.rrd")
            view = self._views[session_id] = MapView(target, classes=self.classes, palette=self.palette,
                                                     recording_name=f"matmap session {session_id}")
        return view

    def _run(self) -> None:
        while True:
            kind, session_id, payload = self._queue.get()
            try:
                if kind == "stop":
                    for view in self._views.values():
                        view.close()
                    self._views.clear()
                    return
                if kind == "close":
                    view = self._views.pop(session_id, None)
                    if view is not None:
                        view.close()
                elif kind == "frame":
                    index, rgb, pose, intrinsics, labels = payload
                    self._view(session_id).frame(index, rgb, pose, intrinsics, labels=labels)
                elif kind == "map":
                    centers, labels, confidence, voxel_size_m = payload
                    self._view(session_id).semantic_map(centers, labels, confidence, voxel_size_m)
            except Exception:  # noqa: BLE001 - a viewer problem never reaches a robot's call
                log.exception("live view: could not send %s of session %s", kind, session_id)
