"""`matmap export-bag INPUT OUT`: map a bag (or a TUM/Redwood folder) and write the labelled
result as a ROS 2 bag that RViz or Foxglove can play.

Why: a robot team wants the answer in its own format, next to its input. Per frame (at the
depth image's stamp, in the camera's optical frame): /matmap/labels (sensor_msgs/Image mono8,
class index per pixel), /matmap/overlay (rgb8, label colours over the photo),
/matmap/camera_info (the rectified camera), /tf (world -> camera, the pose the server used).
At the end: /matmap/map, the semantic PointCloud2 of every voxel (x, y, z, rgb, confidence,
label; mapper.ros_bag_writer), in the world frame. The class names (label index -> name) are
in the bag's metadata.yaml (custom_data `matmap.classes`, a JSON list).
Frames go one by one through IntegrateFrame (labels returned with each answer).
"""
from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from matmap.mapper.geometry import metres_to_depth_units


def _stamp_ns(sequence, i: int, frame) -> int:
    if hasattr(sequence, "stamp_ns"):
        return int(sequence.stamp_ns(i))
    if sequence.kind == "tum":
        return int(round(frame.timestamp * 1e9))
    return int(i * 33_333_333)  # Redwood: frame index at 30 Hz


def export_bag(source: Path, out: Path, *, server: Optional[str] = None, token: Optional[str] = None,
               voxel_size_m: float = 0.02, model_dir: Optional[Path] = None, storage: str = "mcap",
               max_frames: int = 0, odometry: bool = False, bag_options: Optional[dict] = None,
               server_overrides: Optional[dict] = None) -> dict:
    """Map `source` and write `out` (a new rosbag2 folder); returns a summary with the voxel
    arrays the cloud was made of (key "voxels", from ExportMap VOXELS_NPZ)."""
    from matmap.mapper.ros_bags import open_recording

    if out.exists():
        raise SystemExit(f"error: {out} exists; export-bag writes a new bag")
    try:
        sequence = open_recording(source, **(bag_options or {}))
    except (ValueError, OSError) as exc:  # mapper.ros_bags.BagError / a bad folder: one line, exit 3
        from matmap.service.cli_errors import INPUT, CliError
        raise CliError(str(exc), INPUT) from None
    try:
        count = len(sequence) if not max_frames else min(max_frames, len(sequence))
        if count == 0:
            raise SystemExit(f"error: no frames in {source}")
        if server:
            return _run(server, token, sequence, count, out, voxel_size_m, storage, odometry)
        from matmap.devkit.map_cli import loopback_server
        with loopback_server(model_dir, out.parent / f".{out.name}-snapshots", **(server_overrides or {})) as address:
            return _run(address, token, sequence, count, out, voxel_size_m, storage, odometry)
    finally:
        if hasattr(sequence, "close"):
            sequence.close()


def _run(address, token, sequence, count, out, voxel_size_m, storage, odometry) -> dict:
    from matmap.devkit.overlay import blend
    from matmap.mapper.ros_bag_writer import BagWriter
    from matmap.client import MatmapClient, decode_labels

    world = getattr(sequence, "world_frame", None) or "map"
    camera = getattr(sequence, "camera_frame", None) or "camera_optical_frame"
    use_odometry = odometry or not sequence.has_poses
    with MatmapClient(address, token=token, timeout_s=None) as client, BagWriter(out, storage=storage) as bag:
        client.wait_ready(120)
        info = client.model_info()
        palette = [(c.r, c.g, c.b) for c in info.palette]
        sid = client.create_session(sequence.intrinsics, voxel_size_m=voxel_size_m,
                                    pose_source="odometry" if use_odometry else "client",
                                    name=f"matmap export-bag {Path(sequence.root).name}")
        integrated, last = 0, 0
        for i in range(count):
            frame = sequence[i]
            t = _stamp_ns(sequence, i, frame)
            last = max(last, t)
            depth_mm = metres_to_depth_units(frame.depth_m)
            answer = client.integrate_frame(sid, frame.rgb, depth_mm, depth_scale=1000.0, return_labels=True,
                                            camera_to_world=None if use_odometry else frame.camera_to_world,
                                            timestamp_ns=t)
            integrated += int(answer.integrated)
            labels = decode_labels(answer.labels)
            bag.image("/matmap/labels", t, camera, labels, "mono8")
            bag.image("/matmap/overlay", t, camera, blend(frame.rgb, labels, palette), "rgb8")
            bag.camera_info("/matmap/camera_info", t, camera, sequence.intrinsics)
            if len(answer.camera_to_world.matrix) == 16:
                bag.transform(t, world, camera, np.asarray(answer.camera_to_world.matrix, np.float64).reshape(4, 4))
        voxels = dict(np.load(io.BytesIO(client.export_map(sid, "voxels_npz"))))
        client.close_session(sid)
        bag.custom_data("matmap.classes", json.dumps(list(info.classes)))
        bag.cloud("/matmap/map", last, world, voxels["centers"], voxels["colors"], voxels["labels"],
                  voxels["confidence"])
    return {"bag": str(out), "frames": count, "frames_integrated": integrated, "voxels": int(voxels["labels"].size),
            "world_frame": world, "camera_frame": camera, "voxels_arrays": voxels}


def command(
    source: Path = typer.Argument(..., exists=True, help="ROS 2 bag (.mcap, .db3 or rosbag2 folder) or a TUM/Redwood folder"),
    out: Path = typer.Argument(..., help="the new bag (a folder)"),
    server: Optional[str] = typer.Option(None, help="host:port; a loopback server is started if absent"),
    token: Optional[str] = typer.Option(None, envvar="MATMAP_TOKEN"),
    voxel_size: float = typer.Option(0.02, help="voxel edge in metres"),
    storage: str = typer.Option("mcap", help="mcap or sqlite3"),
    max_frames: int = typer.Option(0, help="stop after this many frames (0 = all)"),
    model_dir: Optional[Path] = typer.Option(None, help="model folder for the loopback server"),
    odometry: bool = typer.Option(False, help="let the server track the camera (ignore TF/file poses)"),
    color_topic: Optional[str] = typer.Option(None, help="colour Image topic (default: the only colour one)"),
    depth_topic: Optional[str] = typer.Option(None, help="depth Image topic (default: the only 16UC1/32FC1 one)"),
    camera_info_topic: Optional[str] = typer.Option(None, help="CameraInfo topic (default: beside the depth topic)"),
    world_frame: Optional[str] = typer.Option(None, help="TF world frame (default: the root of the camera's tree)"),
    camera_frame: Optional[str] = typer.Option(None, help="TF camera optical frame (default: the depth header's frame_id)"),
    sync_tolerance: float = typer.Option(0.02, help="max colour/depth/TF stamp gap in seconds"),
) -> None:
    """Map a bag and write labels, overlays, CameraInfo, TF and the semantic cloud as a new bag."""
    report = export_bag(source, out, server=server, token=token, voxel_size_m=voxel_size, model_dir=model_dir,
                        storage=storage, max_frames=max_frames, odometry=odometry,
                        bag_options=dict(color_topic=color_topic, depth_topic=depth_topic,
                                         camera_info_topic=camera_info_topic, world_frame=world_frame,
                                         camera_frame=camera_frame, tolerance_s=sync_tolerance))
    report.pop("voxels_arrays")
    typer.echo(json.dumps(report, indent=2))
