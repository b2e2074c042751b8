"""The mapper's typed errors (mapper/errors.py): bad geometry, out of range, corrupt snapshots.

Each is raised before any state changes, names the argument, and is still a ValueError for
callers that caught ValueError before the tree existed."""
import hashlib
import json
import os
import struct

import numpy as np
import pytest

from matmap.mapper import persistence
from matmap.mapper.io import read_bounded
from matmap.mapper.persistence import load_map, map_from_bytes, map_to_bytes, save_map
from matmap.mapper.errors import BadGeometryError, MapperError, OutOfRangeError, SnapshotError
from matmap.mapper.geometry import ROTATION_TOLERANCE, Intrinsics, check_pose, check_rotation, max_ray_norm, ray_table
from matmap.mapper.voxel_map import SemanticVoxelMap
from matmap.mapper.keys import EXTENT_VOXELS

NAMES = ["wood", "metal", "glass"]
K = Intrinsics(40, 30, 30.0, 30.0, 19.5, 14.5)


def wall(depth_m: float = 1.0):
    depth = np.full((30, 40), depth_m, np.float32)
    probs = np.zeros((3, 30, 40), np.float32)
    probs[0] = 1.0
    return depth, probs


def pose_at(x=0.0, y=0.0, z=0.0, rotation=None):
    pose = np.eye(4)
    if rotation is not None:
        pose[:3, :3] = rotation
    pose[:3, 3] = (x, y, z)
    return pose


def rotation_with_error(error: float) -> np.ndarray:
    """A near-rotation whose max |R^T R - I| entry is ~error (a scaled x axis)."""
    r = np.eye(3)
    r[0, 0] = np.sqrt(1.0 + error)
    return r


def test_every_typed_error_is_a_mapper_error_and_the_old_value_errors_stay_value_errors():
    for cls in (OutOfRangeError, BadGeometryError, SnapshotError):
        assert issubclass(cls, MapperError) and issubclass(cls, ValueError)
    err = BadGeometryError("focal length must be > 0", "config.intrinsics.fx")
    assert str(err) == "config.intrinsics.fx: focal length must be > 0"
    assert err.field == "config.intrinsics.fx" and err.problem == "focal length must be > 0"
    assert persistence.SnapshotError is SnapshotError


@pytest.mark.parametrize("kwargs,field", [
    (dict(fx=1e-300), "intrinsics.fx"),          # accepted before: every ray overflowed the map
    (dict(fy=1e300), "intrinsics.fy"),
    (dict(fx=float("nan")), "intrinsics.fx"),
    (dict(skew=31.0), "intrinsics.skew"),        # |skew| > fx
    (dict(cx=1e6), "intrinsics.cx"),
    (dict(width=0), "intrinsics.width"),
])
def test_absurd_intrinsics_are_bad_geometry_naming_the_field(kwargs, field):
    values = dict(width=40, height=30, fx=30.0, fy=30.0, cx=19.5, cy=14.5, skew=0.0)
    values.update(kwargs)
    with pytest.raises(BadGeometryError) as err:
        Intrinsics(**values)
    assert err.value.field == field


def test_max_ray_norm_is_the_corner_ray_of_the_table():
    k = Intrinsics(64, 48, 60.0, 62.0, 31.5, 23.5, skew=0.7)
    x_n, y_n = ray_table(k)
    table = float(np.sqrt(1 + x_n.astype(np.float64) ** 2 + y_n.astype(np.float64) ** 2).max())
    assert max_ray_norm(k) == pytest.approx(table, rel=1e-6)


def test_one_rotation_tolerance_for_poses_and_oriented_boxes():
    """The tolerance the service uses is the mapper's: a rotation just inside passes both the
    pose check and the oriented-box query, one just outside fails both (the box query used
    1e-4 before, so a rotation the service accepted crashed the query)."""
    inside, outside = rotation_with_error(ROTATION_TOLERANCE / 2), rotation_with_error(ROTATION_TOLERANCE * 2)
    m = SemanticVoxelMap(NAMES, 0.05)
    m.integrate_frame(*wall(), K, np.eye(4))
    check_rotation(inside)
    check_pose(pose_at(rotation=inside))
    assert m.query_obb([0, 0, 1], [2, 2, 0.2], inside).voxel_count == len(m)
    for check in (lambda: check_rotation(outside), lambda: check_pose(pose_at(rotation=outside)),
                  lambda: m.query_obb([0, 0, 1], [2, 2, 0.2], outside)):
        with pytest.raises(BadGeometryError, match="not rigid"):
            check()
    with pytest.raises(BadGeometryError, match="reflection"):
        check_rotation(np.diag([1.0, 1.0, -1.0]))


def test_a_pose_beyond_the_extent_is_out_of_range_before_any_change():
    m = SemanticVoxelMap(NAMES, 0.02)
    m.integrate_frame(*wall(), K, np.eye(4))
    before = (m.store.logp.copy(), m.store.count.copy(), m.frames)
    extent_y = EXTENT_VOXELS[1] * 0.02          # 655.34 m at 2 cm
    reach = m.camera_reach_m(K, 4.0)
    assert np.allclose(m.extent_m, np.asarray(EXTENT_VOXELS) * 0.02)
    with pytest.raises(OutOfRangeError, match="translation y = 1000 m") as err:
        m.integrate_frame(*wall(), K, pose_at(y=1000.0))
    assert err.value.field == "camera_to_world"
    with pytest.raises(OutOfRangeError, match="translation y"):  # just past the bound
        m.integrate_frame(*wall(), K, pose_at(y=extent_y - reach + 0.01))
    assert np.array_equal(m.store.logp, before[0]) and np.array_equal(m.store.count, before[1])
    assert m.frames == before[2]
    # just inside the bound: integrates, every point lands in the map
    stats = m.integrate_frame(*wall(), K, pose_at(y=extent_y - reach - 0.01))
    assert stats.points == 30 * 40 and m.frames == 2


def test_a_point_beyond_the_key_range_is_out_of_range():
    m = SemanticVoxelMap(NAMES, 0.02)
    with pytest.raises(OutOfRangeError, match="too far"):
        m.integrate_points(np.array([[0.0, 1e4, 0.0]]), np.full((1, 3), 1 / 3, np.float32))
    assert len(m) == 0


def test_regions_of_absurd_size_clamp_to_the_extent_without_overflow():
    m = SemanticVoxelMap(NAMES, 0.05)
    m.integrate_frame(*wall(), K, np.eye(4))
    n = len(m)
    assert n > 0
    with np.errstate(all="raise"):  # no overflow warning anywhere on the way
        assert m.query_aabb([-1e18] * 3, [1e18] * 3).voxel_count == n
        assert m.query_sphere([0, 0, 0], 1e300).voxel_count == n
        assert m.query_obb([0, 0, 0], [1e300] * 3, np.eye(3)).voxel_count == n
        assert m.query_aabb([1e18, 0, 0], [2e18, 1, 1]).voxel_count == 0      # wholly outside
        assert m.query_point([1e18, 0.0, 1.0]).voxel_count == 0             # used to wrap onto a voxel
        assert m.query_point([0.0, 0.0, 1.0]).voxel_count == 1
    assert (m.lookup(np.array([[1e18, 0, 1], [np.nan, 0, 1], [0, 0, 1.0]])) >= 0).tolist() == [False, False, True]


# ---------------------------------------------------------------------------------- snapshots
def small_map() -> SemanticVoxelMap:
    m = SemanticVoxelMap(NAMES, 0.05, max_voxels=5000)
    m.integrate_frame(*wall(), K, np.eye(4))
    m.integrate_frame(*wall(1.2), K, pose_at(x=0.1))
    return m


def rewrite(data: bytes, edit_header=None, edit_payload=None) -> bytes:
    """The snapshot with its header / payload edited and a VALID checksum (an attacker who can
    write the file can also recompute the SHA-256: the checks below must not rely on it)."""
    start = len(persistence.MAGIC) + 8
    version, hdr_len = struct.unpack_from("<II", data, len(persistence.MAGIC))
    header = json.loads(data[start:start + hdr_len])
    payload = bytearray(data[start + hdr_len:-32])
    if edit_header:
        edit_header(header)
    if edit_payload:
        edit_payload(header, payload)
    hdr = json.dumps(header).encode()
    body = persistence.MAGIC + struct.pack("<II", version, len(hdr)) + hdr + bytes(payload)
    return body + hashlib.sha256(body).digest()


def spec(header, name):
    return next(s for s in header["arrays"] if s["name"] == name)


def swap_first_two_yz(header, payload):
    s = spec(header, "yz")
    a = np.frombuffer(payload, np.uint32, count=2, offset=s["offset"]).copy()
    payload[s["offset"]:s["offset"] + 8] = a[::-1].tobytes()


def zero_first_count(header, payload):
    payload[spec(header, "count")["offset"]] = 0


@pytest.mark.parametrize("name,header_edit,payload_edit,message", [
    ("nbytes lies", lambda h: spec(h, "yz").update(nbytes=spec(h, "yz")["nbytes"] + 4), None, "nbytes/offset"),
    ("shape lies", lambda h: spec(h, "logp").update(shape=[10 ** 12, 3], nbytes=3 * 10 ** 12), None, "nbytes/offset|ends at"),
    ("unknown array", lambda h: spec(h, "count").update(name="evil"), None, "unexpected or repeated"),
    ("wrong dtype", lambda h: spec(h, "slab_x").update(dtype="<i8", nbytes=spec(h, "slab_x")["nbytes"] * 2), None,
     "dtype"),
    ("max_voxels below the voxels", lambda h: h.update(max_voxels=3), None, "more than its own max_voxels"),
    ("max_voxels not an int", lambda h: h.update(max_voxels="lots"), None, "max_voxels"),
    ("voxel size NaN", lambda h: h.update(voxel_size_m=float("nan")), None, "voxel_size_m"),
    ("one class", lambda h: h.update(class_names=["x"]), None, "class_names"),
    ("classes not strings", lambda h: h.update(class_names=[1, 2, 3]), None, "class_names"),
    ("frames negative", lambda h: h.update(frames=-1), None, "frames"),
    ("header not an object", lambda h: h.clear() or h.update({"arrays": 5}), None, "class_names|header"),
    ("unsorted keys", None, swap_first_two_yz, "not strictly increasing"),
    ("zero observations", None, zero_first_count, "0 observations"),
])
def test_every_header_field_is_checked_against_the_data(name, header_edit, payload_edit, message):
    data = rewrite(map_to_bytes(small_map()), header_edit, payload_edit)
    with pytest.raises(SnapshotError, match=message):
        map_from_bytes(data)


def test_a_header_nested_past_the_parsers_stack_is_a_snapshot_error():
    hdr = ("[" * 5000 + "]" * 5000).encode()   # was a RecursionError (INTERNAL at the service)
    body = persistence.MAGIC + struct.pack("<II", 1, len(hdr)) + hdr
    with pytest.raises(SnapshotError, match="RecursionError"):
        map_from_bytes(body + hashlib.sha256(body).digest())


def test_the_readers_voxel_limit_and_a_round_trip_of_the_rewrite_helper():
    m = small_map()
    assert map_to_bytes(map_from_bytes(rewrite(map_to_bytes(m)))) == map_to_bytes(m)  # helper is faithful
    with pytest.raises(SnapshotError, match="this reader's limit"):
        persistence.map_from_bytes(map_to_bytes(m), max_voxels=len(m) - 1)
    assert len(persistence.map_from_bytes(map_to_bytes(m), max_voxels=len(m))) == len(m)


def test_sizes_are_checked_before_reading_and_symlinks_refused(tmp_path):
    m = small_map()
    path = tmp_path / "a.map"
    save_map(m, path)
    size = path.stat().st_size
    with pytest.raises(SnapshotError, match=f"is {size} bytes, over the {size - 1}-byte limit; not read"):
        persistence.load_map(path, max_bytes=size - 1)
    assert len(persistence.load_map(path, max_bytes=size)) == len(m)
    huge = tmp_path / "huge.map"
    with huge.open("wb") as handle:  # sparse: 1.5 GiB of apparent size, no disk
        handle.truncate(3 << 29)
    with pytest.raises(SnapshotError, match="not read"):
        read_bounded(huge, 1 << 20)
    link = tmp_path / "link.map"
    os.symlink(path, link)
    with pytest.raises(SnapshotError, match="symbolic link"):
        persistence.load_map(link)
