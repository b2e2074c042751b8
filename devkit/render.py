"""A rendered PNG view of a semantic map, coloured by material, with a legend.

Headless-safe: a numpy point splat with a z-buffer (no OpenGL). Each voxel is drawn as a
square whose size is the voxel's projected footprint; nearer voxels overwrite farther ones.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from matmap.devkit.camera import look_at
from matmap.mapper.geometry import Intrinsics
from matmap.mapper.classes import palette_array


def default_view(centers: np.ndarray, width: int, height: int,
                 camera_poses=None) -> tuple[np.ndarray, Intrinsics]:
    """A view that frames all points: behind and above the recording cameras when their
    camera-to-world poses are given (up = the cameras' mean -y axis, so any world convention
    works), else an elevated three-quarter view of a z-up world."""
    lo, hi = np.percentile(centers, 1, axis=0), np.percentile(centers, 99, axis=0)
    c = (lo + hi) / 2
    diag = float(np.linalg.norm(hi - lo)) or 1.0
    poses = [np.asarray(p, np.float64) for p in (camera_poses or []) if p is not None]
    if poses:
        pos = np.mean([p[:3, 3] for p in poses], axis=0)
        fwd = np.mean([p[:3, 2] for p in poses], axis=0)
        up = -np.mean([p[:3, 1] for p in poses], axis=0)
        fwd /= np.linalg.norm(fwd) or 1.0
        up /= np.linalg.norm(up) or 1.0
        eye = pos - fwd * 0.4 * diag + up * 0.5 * diag
    else:
        up = np.array([0.0, 0.0, 1.0])
        eye = c + np.array([-0.55, -0.75, 0.65]) / np.linalg.norm([-0.55, -0.75, 0.65]) * diag * 1.05
    d = (c - eye) / np.linalg.norm(c - eye)
    if abs(float(d @ up)) > 0.99:  # looking straight along up: pick another up
        up = np.array([0.0, 1.0, 0.0]) if abs(up[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    f = 0.9 * width
    return look_at(eye, c, up), Intrinsics(width, height, f, f, width / 2 - 0.5, height / 2 - 0.5)


def splat(centers: np.ndarray, colors: np.ndarray, voxel_size_m: float, camera_to_world: np.ndarray,
          intrinsics: Intrinsics, background=(255, 255, 255)) -> np.ndarray:
    """uint8 [H,W,3] image of coloured points [N,3] seen from camera_to_world."""
    h, w = intrinsics.height, intrinsics.width
    img = np.empty((h, w, 3), np.uint8)
    img[:] = background
    world_to_cam = np.linalg.inv(camera_to_world)
    p = centers.astype(np.float64) @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    front = p[:, 2] > 1e-3
    p, col = p[front], colors[front]
    if p.shape[0] == 0:
        return img
    u = intrinsics.fx * p[:, 0] / p[:, 2] + intrinsics.skew * p[:, 1] / p[:, 2] + intrinsics.cx
    v = intrinsics.fy * p[:, 1] / p[:, 2] + intrinsics.cy
    r = np.clip(np.ceil(0.6 * voxel_size_m * intrinsics.fx / p[:, 2]).astype(np.int64), 0, 6)
    order = np.argsort(-p[:, 2])  # far first; near overwrite
    u, v, r, col, z = u[order], v[order], r[order], col[order], p[order, 2]
    ui, vi = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    # simple diffuse-like shading by depth for depth cues
    zmin, zmax = z.min(), z.max()
    shade = 1.0 - 0.35 * (z - zmin) / max(zmax - zmin, 1e-6)
    col = np.clip(col.astype(np.float32) * shade[:, None], 0, 255).astype(np.uint8)
    for rad in np.unique(r):
        sel = np.flatnonzero(r == rad)
        for dv in range(-rad, rad + 1):
            for du in range(-rad, rad + 1):
                x, y = ui[sel] + du, vi[sel] + dv
                ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
                img[y[ok], x[ok]] = col[sel[ok]]
    return img


def legend(class_names, palette: np.ndarray, counts: np.ndarray, height: int, width: int = 260) -> np.ndarray:
    """Legend panel listing present classes with their share of voxels."""
    panel = np.full((height, width, 3), 255, np.uint8)
    total = max(int(counts.sum()), 1)
    cv2.putText(panel, "material (share of voxels)", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    y = 48
    for k in np.argsort(-counts, kind="stable"):
        if counts[k] == 0 or y > height - 10:
            continue
        cv2.rectangle(panel, (10, y - 13), (30, y + 3), tuple(int(c) for c in palette[k]), -1)
        cv2.rectangle(panel, (10, y - 13), (30, y + 3), (0, 0, 0), 1)
        cv2.putText(panel, f"{class_names[k]}  {100 * counts[k] / total:.1f}%", (38, y),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        y += 24
    return panel


def render_map_png(voxel_map, path, *, camera_to_world: np.ndarray | None = None,
                   intrinsics: Intrinsics | None = None, width: int = 960, height: int = 720,
                   with_rgb_panel: bool = True, min_observations: int = 1, palette=None,
                   title: str | None = None, camera_poses=None) -> Path:
    """Write a PNG: the map coloured by material (and, beside it, by observed colour) + legend.
    The view: camera_to_world + intrinsics if given, else default_view (pass the sequence's
    camera_poses, e.g. MappingResult.poses, for a view from behind the cameras)."""
    path = Path(path)
    v = voxel_map.voxel_arrays()
    keep = v.observations >= min_observations
    if not keep.any():
        raise ValueError("render_map_png: the map has no voxels to draw")
    centers, labels, colors = v.centers[keep], v.labels[keep], v.colors[keep]
    if camera_to_world is None or intrinsics is None:
        camera_to_world, intrinsics = default_view(centers, width, height, camera_poses)
    pal = palette_array(palette, voxel_map.num_classes)
    panels = [splat(centers, pal[labels], voxel_map.voxel_size_m, camera_to_world, intrinsics)]
    if with_rgb_panel:
        panels.append(splat(centers, colors, voxel_map.voxel_size_m, camera_to_world, intrinsics))
    counts = np.bincount(labels, minlength=voxel_map.num_classes)
    panels.append(legend(voxel_map.class_names, pal, counts, intrinsics.height))
    img = np.hstack(panels)
    text = title or f"{len(centers)} voxels at {voxel_map.voxel_size_m * 100:.1f} cm"
    cv2.putText(img, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img[:, :, ::-1]):
        raise OSError(f"could not write {path}")
    return path


def render_points_png(path, centers: np.ndarray, labels: np.ndarray, *, class_names, palette=None,
                      voxel_size_m: float | None = None, width: int = 960, height: int = 720,
                      title: str | None = None, camera_poses=None) -> Path:
    """Render labelled points (e.g. an exported map: centres float [N,3], labels uint8 [N])
    coloured by material, with a legend, from the default view. Returns the path."""
    path = Path(path)
    centers = np.asarray(centers, np.float64).reshape(-1, 3)
    labels = np.asarray(labels).astype(np.int64).reshape(-1)
    if centers.shape[0] == 0 or centers.shape[0] != labels.shape[0]:
        raise ValueError(f"render_points_png: need N > 0 centres and N labels, got {centers.shape[0]} and {labels.shape[0]}")
    c = len(class_names)
    pal = palette_array(palette, c)
    if voxel_size_m is None:  # typical spacing: median nearest coordinate step
        d = np.abs(np.diff(np.sort(centers[:, 0])))
        d = d[d > 1e-6]
        voxel_size_m = float(np.median(d)) if d.size else 0.02
    pose, k = default_view(centers, width, height, camera_poses)
    valid = (labels >= 0) & (labels < c)
    img = splat(centers[valid], pal[labels[valid]], voxel_size_m, pose, k)
    counts = np.bincount(labels[valid], minlength=c)
    img = np.hstack([img, legend(list(class_names), pal, counts, height)])
    cv2.putText(img, title or f"{int(valid.sum())} voxels", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                (0, 0, 0), 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img[:, :, ::-1]):
        raise OSError(f"could not write {path}")
    return path
