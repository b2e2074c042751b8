"""`matmap map DIR|BAG [--server ADDR] [--out DIR] [--voxel-size 0.02]`.

Streams a recorded RGB-D sequence (TUM RGB-D or Redwood/Open3D folder, read with
mapper.sequences, or a ROS 2 bag read with mapper.ros_bags) into one mapping session over gRPC (IntegrateFrames, client streaming) with
a progress bar, then writes `map.ply` (ExportMap POINTS_PLY), `map.png` (a rendered view
coloured by material, devkit/render.py) and `summary.json`. Without --server it starts a
loopback server in this process. Frames without a file pose use server-side odometry.
"""
from __future__ import annotations

import sys
import io
import json
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional

import numpy as np
from rich.console import Console
from rich.table import Table
from tqdm import tqdm

from matmap.mapper.geometry import metres_to_depth_units


@contextmanager
def loopback_server(model_dir: Optional[Path], snapshot_dir: Path, **overrides) -> Iterator[str]:
    """A matmap server on 127.0.0.1:<free port> in this process; yields its address."""
    from matmap.devkit.model_dir import model_dir_or_default
    from matmap.service.config import Settings
    from matmap.service.launch import start_local

    settings = Settings(host="127.0.0.1", port=0, metrics_port=0, model_dir=model_dir_or_default(model_dir),
                        snapshot_dir=snapshot_dir, **overrides)
    server, port = start_local(settings)  # the model loads in the background
    _wait_loading(server)
    if not server.state.ready.is_set():
        server.stop()
        from matmap.service.cli_errors import MODEL, CliError
        raise CliError(f"the model did not load: {server.state.load_error}", MODEL)
    try:
        yield f"127.0.0.1:{port}"
    finally:
        server.stop(grace_s=1.0)


def _wait_loading(server) -> None:
    """Say what the local server is doing from the first second (a cold mapper-kernel cache
    compiles for ~40 s once), with the elapsed time, until it is ready or failed."""
    import time
    from matmap.mapper import kernel_cache

    note = "" if kernel_cache.cached() else " (first run: compiling the mapper kernels, ~40 s once)"
    console = Console(stderr=True)
    console.print(f"starting a local matmap server: loading the model{note}")
    t0 = time.perf_counter()
    with console.status("", spinner="dots") as status:
        while not server.state.ready.wait(0.25) and not server.state.load_error:
            status.update(f"loading the model and mapper kernels{note}: {time.perf_counter() - t0:.0f} s")
    if server.state.ready.is_set():
        console.print(f"server ready in {time.perf_counter() - t0:.1f} s")


def open_input(folder: Path, *, intrinsics: Optional[Path], depth_scale: Optional[float],
               trajectory: Optional[Path], bag_options: Optional[dict]) -> tuple:
    """(sequence, inputs): the recording and what its camera, depth unit and poses came from
    (printed, and recorded in summary.json). Unusable input is one CliError line."""
    from matmap.devkit import depth_rules
    from matmap.mapper.geometry import Intrinsics
    from matmap.mapper.ros_bags import is_bag, open_recording  # a ROS 2 bag, or a TUM/Redwood folder
    from matmap.mapper.sequences import open_sequence
    from matmap.service.cli_errors import INPUT, USAGE, CliError

    try:
        if is_bag(folder):
            if intrinsics or depth_scale or trajectory:
                raise CliError("--intrinsics/--depth-scale/--trajectory are for image folders: a bag's CameraInfo, "
                               "depth encoding (REP 118) and /tf give them", USAGE)
            sequence = open_recording(folder, **(bag_options or {}))
            return sequence, {"depth_scale": None, "depth_scale_source": "bag depth encoding (16UC1 mm, 32FC1 m)",
                              "intrinsics_source": "bag CameraInfo", "trajectory": "bag /tf"}
        k = Intrinsics.from_json(intrinsics) if intrinsics else None
        scale, why = depth_rules.for_folder(Path(folder), depth_scale)
        sequence = open_sequence(folder, intrinsics=k, depth_scale=scale, trajectory=trajectory)
    except (ValueError, KeyError, OSError) as exc:
        raise CliError(str(exc), INPUT) from None
    inputs = {"depth_scale": scale, "depth_scale_source": why,
              "intrinsics_source": f"--intrinsics {intrinsics}" if intrinsics else "found beside the images or default",
              "trajectory": str(trajectory) if trajectory else ("from the folder" if sequence.has_poses else None)}
    return sequence, inputs


def run(folder: Path, *, server: Optional[str], token: Optional[str], out: Path, voxel_size_m: float,
        max_frames: int = 0, model_dir: Optional[Path] = None, odometry: bool = False,
        bag_options: Optional[dict] = None, intrinsics: Optional[Path] = None,
        depth_scale: Optional[float] = None, trajectory: Optional[Path] = None,
        rerun: Optional[str] = None, rerun_color: str = "material") -> dict:
    from matmap.devkit.depth_rules import sentence
    from matmap.service.cli_errors import INPUT, CliError, require_reachable

    console = Console(width=None if sys.stdout.isatty() else 110)
    sequence, inputs = open_input(folder, intrinsics=intrinsics, depth_scale=depth_scale, trajectory=trajectory,
                                  bag_options=bag_options)
    k = sequence.intrinsics
    inputs["intrinsics"] = {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}
    count = len(sequence) if not max_frames else min(max_frames, len(sequence))
    if count == 0:
        raise CliError(f"no frames in {folder}", INPUT)
    try:  # a first frame that does not fit the camera: say so now, not as a broken stream
        height, width = sequence[0].rgb.shape[:2]
    except ValueError as exc:
        raise CliError(f"{exc} ({inputs['intrinsics_source']}): pass --intrinsics", INPUT) from None
    if (width, height) != (k.width, k.height):  # the server would refuse every frame
        raise CliError(f"the images are {width}x{height} but the intrinsics are {k.width}x{k.height} "
                       f"({inputs['intrinsics_source']}): pass --intrinsics", INPUT)
    use_odometry = odometry or not sequence.has_poses
    if inputs["depth_scale"] is not None:
        console.print(sentence(inputs["depth_scale"], inputs["depth_scale_source"]) +
                      f"; intrinsics {k.width}x{k.height} fx={k.fx:g} ({inputs['intrinsics_source']})")
    out.mkdir(parents=True, exist_ok=True)
    if server:
        require_reachable(server)  # seconds, not the 120 s wait for a loading server
        return _map(console, server, token, sequence, count, out, voxel_size_m, use_odometry, inputs,
                    rerun=rerun, rerun_color=rerun_color)
    with loopback_server(model_dir, out / "snapshots") as address:
        return _map(console, address, token, sequence, count, out, voxel_size_m, use_odometry, inputs,
                    rerun=rerun, rerun_color=rerun_color)


def _map(console: Console, address: str, token: Optional[str], sequence, count: int, out: Path,
         voxel_size_m: float, use_odometry: bool, inputs: Optional[dict] = None, *,
         rerun: Optional[str] = None, rerun_color: str = "material") -> dict:
    from matmap.client import MatmapClient

    with MatmapClient(address, token=token, timeout_s=None) as client:
        client.wait_ready(120)
        info = client.model_info()
        sid = client.create_session(sequence.intrinsics, voxel_size_m=voxel_size_m,
                                    pose_source="odometry" if use_odometry else "client",
                                    name=f"matmap map {sequence.root.name}")
        progress = tqdm(total=count, unit="frame", desc=f"mapping {sequence.root.name}")
        view = None
        if rerun:  # the live view (devkit/live_view.py): frames with their labels, poses, then the map
            from matmap.devkit.live_view import MapView
            view = MapView(rerun, classes=list(info.classes), palette=[(c.r, c.g, c.b) for c in info.palette],
                           recording_name=f"matmap map {sequence.root.name}")

        def frames():
            for i in range(count):
                frame = sequence[i]
                if view is not None:
                    view.frame(i, frame.rgb, None if use_odometry else frame.camera_to_world, sequence.intrinsics,
                               labels=client.segment(frame.rgb).labels)
                depth_mm = metres_to_depth_units(frame.depth_m)
                yield frame.rgb, depth_mm, None if use_odometry else frame.camera_to_world
                progress.update(1)

        t0 = time.perf_counter()
        summary = client.integrate_frames(sid, frames(), depth_scale=1000.0)
        elapsed_s = time.perf_counter() - t0
        progress.close()
        ply = client.export_map(sid, "points_ply", path=out / "map.ply")
        voxels = np.load(io.BytesIO(client.export_map(sid, "voxels_npz")))
        everything = client.query_box(sid, [-1e4] * 3, [1e4] * 3)
        client.close_session(sid)
    if view is not None:
        view.semantic_map(voxels["centers"], voxels["labels"], voxels["confidence"], voxel_size_m,
                          color_by=rerun_color)
        view.close()

    palette = [(c.r, c.g, c.b) for c in info.palette]
    rendered = None
    if voxels["labels"].size:
        from matmap.devkit.render import render_points_png
        rendered = render_points_png(out / "map.png", voxels["centers"], voxels["labels"], class_names=list(info.classes),
                                     palette=palette, voxel_size_m=voxel_size_m,
                                     title=f"{sequence.root.name}: {voxels['labels'].size} voxels")
    lost = sum(1 for r in summary.responses if r.tracking == 2)
    report = {
        "sequence": str(sequence.root), "frames": int(summary.frames_received),
        "frames_integrated": int(summary.frames_integrated), "tracking_lost": lost,
        "pose_source": "odometry" if use_odometry else "file", "voxel_size_m": voxel_size_m, **(inputs or {}),
        "voxels": int(everything.voxel_count), "seconds": round(elapsed_s, 3),
        "frames_per_s": round(summary.frames_received / elapsed_s, 3) if elapsed_s > 0 else None,
        "ply": str(out / "map.ply"), "ply_bytes": len(ply), "png": str(rendered) if rendered else None,
        "rerun": rerun,
        "classes": [{"class": c.class_name, "voxels": int(c.voxel_count), "volume_m3": round(c.volume_m3, 6),
                     "mean_posterior": round(c.mean_posterior, 4)} for c in everything.classes],
    }
    (out / "summary.json").write_text(json.dumps(report, indent=2))
    table = Table(title=f"{report['frames_integrated']}/{report['frames']} frames integrated, "
                        f"{report['voxels']} voxels, {report['frames_per_s']} frames/s")
    for column in ("material", "voxels", "volume m3", "mean posterior"):
        table.add_column(column, justify="left" if column == "material" else "right")
    for row in report["classes"][:10]:
        table.add_row(row["class"], str(row["voxels"]), f"{row['volume_m3']:.4f}", f"{row['mean_posterior']:.3f}")
    console.print(table)
    console.print(f"wrote {report['ply']}" + (f", {report['png']}" if rendered else "") + f", {out / 'summary.json'}")
    return report
