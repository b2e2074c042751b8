"""A live (or recorded) 3D view of a mapping run in rerun (https://rerun.io; the `view` extra,
rerun-sdk): labelled camera frames, camera poses, the semantic voxel map coloured by material or
by confidence, and per-material region boxes. rerun is imported only when a view is asked for.

Entities (rerun's robotics conventions: right-handed, camera looks along +Z, RDF):
  world                          AnnotationContext: class id -> material name and colour (static)
  world/camera                   Transform3D camera-to-world, per frame on the `frame` timeline
  world/camera/image             Pinhole + Image (RGB)
  world/camera/image/labels      SegmentationImage (class ids; coloured by the annotation context)
  world/map                      Points3D voxel centres (class_ids, or colours from confidence)
  world/regions/<material>       Boxes3D the extent of each material's voxels, labelled
Destinations: a .rrd file (open later with `matmap view FILE.rrd`), `spawn` (a native viewer),
or `web` (rerun's web viewer served from this process). `matmap view --server ADDR --session ID`
follows a session on a running server (its map and region boxes, refreshed every few seconds).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np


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


def follow(server: str, session_id: str, destination: str, *, token: Optional[str] = None, every_s: float = 2.0,
           updates: int = 0, color_by: str = "material") -> int:
    """`matmap view --server ADDR --session ID`: the live map of a session on a running server,
    fetched every `every_s` (ExportMap voxels) and logged with its region boxes on an `update`
    timeline, until the session closes (or after `updates` fetches). Returns the fetches made."""
    import io
    import time

    from matmap.client import MatmapClient
    from matmap.service.cli_errors import require_reachable

    require_reachable(server)
    with MatmapClient(server, token=token) as client:
        info = client.model_info()
        view = MapView(destination, classes=list(info.classes), palette=[(c.r, c.g, c.b) for c in info.palette],
                       recording_name=f"matmap session {session_id}")
        done = 0
        try:
            while not updates or done < updates:
                try:
                    voxels = np.load(io.BytesIO(client.export_map(session_id, "voxels_npz")))
                except Exception as exc:  # noqa: BLE001 - a closed session ends the view
                    if done and "NOT_FOUND" in str(getattr(exc, "code", lambda: exc)()):
                        break
                    raise
                view.rec.set_time("update", sequence=done)
                view.voxel_map(voxels["centers"], voxels["labels"], voxels["confidence"],
                               float(voxels["voxel_size_m"]), color_by=color_by)
                view.regions(voxels["centers"], voxels["labels"], float(voxels["voxel_size_m"]))
                done += 1
                if not updates or done < updates:
                    time.sleep(every_s)
        finally:
            view.close()
    return done


def open_recording(path: Path, web: bool = False) -> None:
    """`matmap view FILE.rrd`: the recording in rerun's viewer (native, or web with --web)."""
    rr = _rerun()
    if not Path(path).is_file():
        from matmap.service.cli_errors import INPUT, CliError
        raise CliError(f"{path}: no such recording (.rrd, written by `matmap map --rerun FILE.rrd`)", INPUT)
    import subprocess
    import sys
    cmd = [sys.executable, "-m", "rerun", str(path)] + (["--web-viewer"] if web else [])
    raise SystemExit(subprocess.call(cmd))
    del rr
