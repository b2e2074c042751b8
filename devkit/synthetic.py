"""A synthetic RGB-D scene with known per-pixel materials and poses.

A room (floor, three walls) with boxes, ray-cast with Open3D's RaycastingScene. Surfaces are
textured with real photos that ship inside scikit-image (brick, grass, gravel, a page of
text) and procedural textures where nothing ships (wood rings, brushed metal, plastic,
paint, tiles, woven fabric), lit with a Lambert term so views differ in shading.

`corrupt_probabilities` turns ground-truth labels into per-frame soft predictions with the
kinds of errors real segmenters make, for the fusion-gain benchmark and the demo:
spatially coherent wrong blobs that change from frame to frame, confusion along material
boundaries, swaps between confusable classes, and soft, over/under-confident probabilities.
World frame: z up, metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from matmap.mapper.classes import IGNORE_INDEX, MINC_CLASSES, class_index
from matmap.mapper.geometry import Intrinsics, ray_table
from matmap.devkit.camera import look_at

# pairs a segmenter plausibly confuses (symmetric)
CONFUSABLE = {
    "metal": ("plastic", "mirror", "stone"), "plastic": ("metal", "paper", "painted"),
    "stone": ("brick", "tile", "metal"), "brick": ("stone", "wood", "painted"),
    "wood": ("brick", "paper", "carpet"), "paper": ("plastic", "wood", "fabric"),
    "painted": ("wallpaper", "plastic", "tile"), "tile": ("ceramic", "stone", "painted"),
    "fabric": ("carpet", "paper", "leather"), "foliage": ("carpet", "fabric", "wood"),
    "carpet": ("fabric", "foliage", "wood"), "wallpaper": ("painted", "paper", "fabric"),
}


@dataclass(frozen=True)
class SceneObject:
    name: str              # e.g. "metal box"
    label: int             # MINC index of its material
    aabb_min: np.ndarray   # float64 [3] m, world axis-aligned bounds
    aabb_max: np.ndarray


@dataclass
class SyntheticFrame:
    rgb: np.ndarray              # uint8 [H,W,3]
    depth_m: np.ndarray          # float32 [H,W], 0 = no surface
    labels: np.ndarray           # uint8 [H,W] MINC index, 255 = nothing
    camera_to_world: np.ndarray  # float64 4x4


def _tile(img: np.ndarray, tint) -> np.ndarray:
    g = img.astype(np.float32) / 255.0
    if g.ndim == 2:
        g = g[..., None]
    return np.clip(g * np.asarray(tint, np.float32) * 255.0, 0, 255).astype(np.uint8)


def _noise(rng, shape, sigma: float) -> np.ndarray:
    n = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigma)
    n -= n.mean()
    return n / (n.std() + 1e-6)


def _textures(rng) -> dict[str, np.ndarray]:
    from skimage import data
    s = 256
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32)
    rings = np.sin((np.hypot(xx - 40, (yy - 300) * 0.25) + 6 * _noise(rng, (s, s), 8)) * 0.35)
    wood = np.stack([150 + 40 * rings, 100 + 30 * rings, 55 + 15 * rings], -1)
    brushed = 150 + 25 * cv2.GaussianBlur(rng.standard_normal((s, s)).astype(np.float32), (0, 0), sigmaX=30, sigmaY=0.7)
    metal = np.stack([brushed, brushed * 1.02, brushed * 1.06], -1)
    plastic = np.stack([200 + 8 * _noise(rng, (s, s), 20), 40 + 5 * _noise(rng, (s, s), 20),
                        35 + 5 * _noise(rng, (s, s), 20)], -1)
    paint = 175 + 6 * _noise(rng, (s, s), 3)
    painted = np.stack([paint * 0.75, paint * 0.9, paint * 1.05], -1)
    grout = ((xx % 64) < 4) | ((yy % 64) < 4)
    tile = np.where(grout[..., None], 90.0, np.stack([225 + 5 * _noise(rng, (s, s), 2)] * 3, -1))
    weave = 120 + 35 * np.sin(xx * 1.6) * np.sin(yy * 1.6) + 10 * _noise(rng, (s, s), 1)
    fabric = np.stack([weave * 0.6, weave * 0.65, weave * 1.1], -1)
    tex = {
        "brick": _tile(data.brick(), (1.0, 0.55, 0.45)),
        "foliage": _tile(data.grass(), (0.55, 0.9, 0.35)),
        "stone": _tile(data.gravel(), (0.95, 0.92, 0.88)),
        "paper": _tile(data.text(), (1.0, 0.98, 0.92)),
        "wood": wood, "metal": metal, "plastic": plastic, "painted": painted,
        "tile": tile, "fabric": fabric,
    }
    return {k: np.clip(v, 0, 255).astype(np.uint8) for k, v in tex.items()}


# (material, centre xyz, size xyz, yaw degrees); the room is [-2, 2] x [-2, 2] x [0, 2.5]
_LAYOUT = (
    ("wood", (0.0, 0.0, -0.05), (4.0, 4.0, 0.1), 0.0),        # floor
    ("brick", (0.0, 2.05, 1.25), (4.0, 0.1, 2.5), 0.0),       # back wall
    ("painted", (-2.05, 0.0, 1.25), (0.1, 4.0, 2.5), 0.0),    # left wall
    ("tile", (2.05, 0.0, 1.25), (0.1, 4.0, 2.5), 0.0),        # right wall
    ("metal", (-0.7, 0.6, 0.35), (0.6, 0.5, 0.7), 20.0),
    ("plastic", (0.6, 0.8, 0.25), (0.5, 0.5, 0.5), -15.0),
    ("stone", (0.1, -0.2, 0.2), (0.7, 0.4, 0.4), 35.0),
    ("paper", (0.6, 0.8, 0.6), (0.35, 0.3, 0.2), 10.0),
    ("foliage", (-0.9, -0.8, 0.05), (0.8, 0.6, 0.1), 0.0),
    ("fabric", (1.1, -0.7, 0.3), (0.5, 0.7, 0.6), -30.0),
)


# The layout is shifted off the voxel grid: surfaces exactly on voxel faces (z = 0 with 2 cm
# voxels) would split into two voxel layers by rounding noise, which no real scene does.
LAYOUT_OFFSET_M = np.array([0.0063, 0.0041, 0.0071])


class SyntheticScene:
    """Ray-castable textured room. Build with make_scene()."""

    def __init__(self, seed: int = 0, texture_size_m: float = 0.8) -> None:
        import open3d as o3d
        rng = np.random.default_rng(seed)
        self.textures = _textures(rng)
        self.texture_size_m = float(texture_size_m)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.materials: list[int] = []  # geometry id -> MINC index
        self.boxes = []
        for name, centre, size, yaw in _LAYOUT:
            mesh = o3d.geometry.TriangleMesh.create_box(*size)
            mesh.translate(-np.asarray(size) / 2)
            c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
            rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
            mesh.rotate(rot, center=(0, 0, 0))
            centre = np.asarray(centre, float) + LAYOUT_OFFSET_M
            mesh.translate(centre)
            gid = self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
            assert gid == len(self.materials)
            self.materials.append(class_index(name))
            self.boxes.append((name, centre, np.asarray(size, float), rot))
        self.floor_z = float(LAYOUT_OFFSET_M[2])  # height of the floor's top surface
        self._material_lut = np.array(self.materials + [IGNORE_INDEX], np.uint8)
        self.light_dir = np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81])

    @property
    def objects(self) -> list[SceneObject]:
        """The boxes standing in the room (not floor or walls), with world AABBs."""
        out = []
        for (name, centre, size, rot), label in zip(self.boxes[4:], self.materials[4:]):
            half = np.abs(rot) @ (size / 2)
            out.append(SceneObject(f"{name} box", int(label), centre - half, centre + half))
        return out

    @property
    def center(self) -> np.ndarray:
        """Centre of the objects' work area (orbits look at it)."""
        objs = self.objects
        lo = np.min([o.aabb_min for o in objs], axis=0)
        hi = np.max([o.aabb_max for o in objs], axis=0)
        return (lo + hi) / 2

    @property
    def material_names(self) -> list[str]:
        return sorted({MINC_CLASSES[m] for m in self.materials})

    def render(self, camera_to_world: np.ndarray, intrinsics: Intrinsics) -> SyntheticFrame:
        """Ray-cast one view: rgb, z-depth (m), per-pixel MINC labels."""
        import open3d as o3d
        pose = np.asarray(camera_to_world, np.float64)
        x_n, y_n = ray_table(intrinsics)
        dirs_cam = np.stack([x_n, y_n, np.ones_like(x_n)], 1)  # z = 1: t_hit is the z depth
        dirs = dirs_cam @ pose[:3, :3].T.astype(np.float32)
        origin = np.broadcast_to(pose[:3, 3].astype(np.float32), dirs.shape)
        rays = o3d.core.Tensor(np.concatenate([origin, dirs], 1).astype(np.float32))
        ans = self.scene.cast_rays(rays)
        t = ans["t_hit"].numpy()
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        normals = ans["primitive_normals"].numpy()
        hit = np.isfinite(t)
        gid = np.where(hit, gid, len(self.materials))
        labels = self._material_lut[gid]
        depth = np.where(hit, t, 0.0).astype(np.float32)
        points = pose[:3, 3] + dirs * np.where(hit, t, 0.0)[:, None]
        rgb = np.zeros((t.size, 3), np.float32)
        for g, m in enumerate(self.materials):
            sel = np.flatnonzero(gid == g)
            if sel.size:
                rgb[sel] = self._shade(MINC_CLASSES[m], points[sel], normals[sel], dirs[sel])
        h, w = intrinsics.height, intrinsics.width
        return SyntheticFrame(rgb=np.clip(rgb, 0, 255).astype(np.uint8).reshape(h, w, 3),
                              depth_m=depth.reshape(h, w), labels=labels.reshape(h, w),
                              camera_to_world=pose.copy())

    def _shade(self, material: str, points: np.ndarray, normals: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        tex = self.textures[material]
        n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-9)
        # texture axes in the face plane: horizontal edge and the one orthogonal to it
        ref = np.where(np.abs(n[:, 2:3]) > 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 0, 1.0]]))
        a1 = np.cross(n, ref)
        a1 /= np.linalg.norm(a1, axis=1, keepdims=True)
        a2 = np.cross(n, a1)
        scale = tex.shape[0] / self.texture_size_m
        u = (np.einsum("ij,ij->i", points, a1) * scale).astype(np.int64) % tex.shape[1]
        v = (np.einsum("ij,ij->i", points, a2) * scale).astype(np.int64) % tex.shape[0]
        albedo = tex[v, u].astype(np.float32)
        lambert = np.abs(n @ self.light_dir)
        view = np.abs(np.einsum("ij,ij->i", n, dirs / np.linalg.norm(dirs, axis=1, keepdims=True)))
        return albedo * (0.45 + 0.45 * lambert + 0.15 * view)[:, None]

    def surface_labels(self, points_world: np.ndarray) -> np.ndarray:
        """MINC label (uint8) of the surface nearest to each point [N,3] (voxel ground truth)."""
        import open3d as o3d
        q = o3d.core.Tensor(np.asarray(points_world, np.float32).reshape(-1, 3))
        gid = self.scene.compute_closest_points(q)["geometry_ids"].numpy().astype(np.int64)
        return self._material_lut[np.clip(gid, 0, len(self.materials))]


def make_scene(seed: int = 0) -> SyntheticScene:
    return SyntheticScene(seed=seed)


def orbit_poses(n: int, *, radius_m: float = 1.6, height_m: float = 1.3, target=(0.0, 0.2, 0.35),
                start_deg: float = -150.0, arc_deg: float = 120.0, bob_m: float = 0.1,
                scene: "SyntheticScene | None" = None) -> list[np.ndarray]:
    """n camera-to-world poses on an arc around `target` (a robot circling a work area);
    the default arc views the default scene from inside the room. `scene` is accepted for
    callers that pass it; the default target is already that scene's work area."""
    if n < 1:
        raise ValueError(f"orbit_poses: n must be >= 1, got {n}")
    out = []
    for i in range(n):
        a = np.radians(start_deg + (arc_deg * i / max(n - 1, 1)))
        eye = np.array([target[0] + radius_m * np.cos(a), target[1] + radius_m * np.sin(a),
                        height_m + bob_m * np.sin(3 * a)])
        out.append(look_at(eye, target))
    return out


def corrupt_probabilities(labels: np.ndarray, rng: np.random.Generator, num_classes: int = len(MINC_CLASSES),
                          *, blob_fraction: float = 0.22, blob_sigma_px: float = 18.0,
                          edge_width_px: int = 6, edge_confusion: float = 0.5,
                          confusable_prob: float = 0.7, pixel_noise: float = 1.0,
                          signal: float = 3.0) -> np.ndarray:
    """Soft per-frame predictions float32 [C,H,W] from labels uint8 [H,W] (255 = none).

    - coherent wrong blobs: a smooth random field's top `blob_fraction` becomes regions whose
      prediction favours a wrong class (a confusable partner with `confusable_prob`, else any);
      the field is redrawn every call, so blobs move between frames as in a real segmenter;
    - edge confusion: within `edge_width_px` of a material boundary the neighbour's class gets
      up to `edge_confusion` of the evidence;
    - soft probabilities: logits = signal * evidence + Gaussian noise, softmax with a
      per-region random temperature (some regions over-, some under-confident).
    """
    h, w = labels.shape
    c = num_classes
    lab = labels.astype(np.int64)
    valid = lab != IGNORE_INDEX
    safe = np.where(valid, lab, 0)
    evidence = np.zeros((c, h, w), np.float32)
    rows, cols = np.mgrid[0:h, 0:w]
    evidence[safe, rows, cols] = 1.0
    # edge confusion: the other side of a boundary (max/min filters find the neighbour label)
    k = 2 * edge_width_px + 1
    kernel = np.ones((k, k), np.uint8)
    nb_hi = cv2.dilate(labels, kernel)
    nb_lo = cv2.erode(labels, kernel)
    nb = np.where(nb_hi != labels, nb_hi, nb_lo).astype(np.int64)
    edge = valid & (nb != lab) & (nb != IGNORE_INDEX)
    wgt = np.float32(edge_confusion * rng.uniform(0.3, 1.0))
    er, ec = np.nonzero(edge)
    evidence[nb[er, ec], er, ec] += wgt
    evidence[safe[er, ec], er, ec] -= wgt * 0.5
    # coherent wrong blobs that vary per frame
    field = _noise(rng, (h, w), blob_sigma_px)
    thr = np.quantile(field, 1.0 - blob_fraction)
    blobs = (field > thr).astype(np.uint8)
    n_comp, comp = cv2.connectedComponents(blobs)
    names = MINC_CLASSES if c == len(MINC_CLASSES) else None
    for j in range(1, n_comp):
        m = (comp == j) & valid
        if not m.any():
            continue
        true = int(np.bincount(lab[m], minlength=c).argmax())
        partners = CONFUSABLE.get(names[true], ()) if names else ()
        if partners and rng.random() < confusable_prob:
            wrong = class_index(partners[rng.integers(len(partners))])
        else:
            wrong = int((true + rng.integers(1, c)) % c)
        br, bc = np.nonzero(m)
        evidence[wrong, br, bc] += np.float32(rng.uniform(1.1, 1.8))
        evidence[lab[br, bc], br, bc] *= np.float32(rng.uniform(0.2, 0.6))
    noise = rng.standard_normal((c, h, w)).astype(np.float32)
    for j in range(c):  # mildly correlated pixel noise (real errors are not i.i.d. per pixel)
        noise[j] = cv2.GaussianBlur(noise[j], (0, 0), 1.0) * np.float32(2.0)
    logits = signal * evidence + pixel_noise * noise
    temp = np.exp(0.5 * _noise(rng, (h, w), 40.0)).astype(np.float32)  # ~[0.4, 2.7]
    logits /= temp
    logits -= logits.max(axis=0, keepdims=True)
    p = np.exp(logits)
    p /= p.sum(axis=0, keepdims=True)
    return p.astype(np.float32)
