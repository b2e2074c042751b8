"""Tool commands of the `matmap` CLI: `demo`, `segment`, `map`, `bench service|map|all`.

Registered by matmap.service.cli when the devkit extra is installed (`pip install
'matmap[devkit]'`); the runtime image has no devkit dependencies, so these commands are
absent there. Heavy imports happen inside the command bodies so `matmap --help` stays fast.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import matplotlib  # noqa: F401  (the devkit extra: without it the tool commands are not offered)
import typer


def _parse_levels(text: str) -> list[int]:
    try:
        levels = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise typer.BadParameter(f"--concurrency must be a comma list of integers, got {text!r}") from None
    if not levels or min(levels) < 1:
        raise typer.BadParameter("--concurrency levels must be >= 1")
    return levels


def demo(
    out: str = typer.Option("out/demo", help="Folder for overlay.png, map.ply, map_view.png, summary.json."),
    frames: int = typer.Option(24, min=2, help="Frames in the synthetic orbit."),
    width: int = typer.Option(640, min=64, help="Frame width in pixels."),
    height: int = typer.Option(480, min=48, help="Frame height in pixels."),
    voxel_size: float = typer.Option(0.02, min=0.005, help="Voxel edge in metres."),
    seed: int = typer.Option(0, help="Scene seed."),
    server: str = typer.Option(None, help="Use a running server (host:port) instead of starting one."),
    model_dir: str = typer.Option(None, help="Model folder (default: the embedded deploy/models/default)."),
    rerun: Optional[str] = typer.Option(None, help="live view in rerun (view extra): FILE.rrd to record, "
                                        "'spawn' (native viewer) or 'web'"),
    rerun_color: str = typer.Option("material", help="colour the map by 'material' or 'confidence'"),
) -> None:
    """The main job end to end: server, synthetic RGB-D sequence, mapping, region answers."""
    from matmap.devkit.demo import run_demo

    run_demo(Path(out), frames=frames, width=width, height=height, voxel_size_m=voxel_size, seed=seed,
             server=server, model_dir=Path(model_dir) if model_dir else None, rerun=rerun, rerun_color=rerun_color)


def segment(
    image: Path = typer.Argument(..., exists=True, dir_okay=False, help="colour image (PNG/JPEG/PPM)"),
    depth: Optional[Path] = typer.Option(None, exists=True, dir_okay=False, help="registered 16-bit depth PNG"),
    depth_scale: Optional[float] = typer.Option(None, help="depth units per metre; default: 5000 in a TUM folder "
                                                "(rgb.txt/depth.txt), else 1000 (16-bit mm); printed"),
    server: Optional[str] = typer.Option(None, help="host:port of a matmap server; local onnxruntime if absent"),
    token: Optional[str] = typer.Option(None, envvar="MATMAP_TOKEN", help="bearer token for --server"),
    model_dir: Optional[Path] = typer.Option(None, help="model folder for local runs"),
    out: Optional[Path] = typer.Option(None, help="write a label overlay PNG with a legend here"),
    no_crf: bool = typer.Option(False, "--no-crf", help="use fcn.onnx (the network without the CRF-RNN)"),
) -> None:
    """Label every pixel of IMAGE with a MINC material; prints the class table."""
    from matmap.devkit import segment_cli
    segment_cli.run(image, depth=depth, depth_scale=depth_scale, server=server, token=token,
                    model_dir=model_dir, out=out, with_crf=not no_crf)


def map_sequence(
    folder: Path = typer.Argument(..., exists=True, help="TUM RGB-D or Redwood/Open3D folder, or a ROS 2 bag "
                                  "(.mcap, .db3 or rosbag2 folder)"),
    server: Optional[str] = typer.Option(None, help="host:port; a loopback server is started if absent"),
    token: Optional[str] = typer.Option(None, envvar="MATMAP_TOKEN"),
    out: Path = typer.Option(Path("out/map"), help="output folder (map.ply, map.png, summary.json)"),
    voxel_size: float = typer.Option(0.02, help="voxel edge in metres"),
    max_frames: int = typer.Option(0, help="stop after this many frames (0 = all)"),
    model_dir: Optional[Path] = typer.Option(None, help="model folder for the loopback server"),
    odometry: bool = typer.Option(False, help="let the server track the camera (ignore file poses)"),
    color_topic: Optional[str] = typer.Option(None, help="bag: colour Image topic (default: the only colour one)"),
    depth_topic: Optional[str] = typer.Option(None, help="bag: depth Image topic (default: the only 16UC1/32FC1 one)"),
    camera_info_topic: Optional[str] = typer.Option(None, help="bag: CameraInfo topic (default: beside the depth)"),
    world_frame: Optional[str] = typer.Option(None, help="bag: TF world frame (default: the camera tree's root)"),
    camera_frame: Optional[str] = typer.Option(None, help="bag: camera optical frame (default: depth frame_id)"),
    sync_tolerance: float = typer.Option(0.02, help="bag: max colour/depth/TF stamp gap in seconds"),
    intrinsics: Optional[Path] = typer.Option(None, help="camera intrinsics JSON (Open3D PinholeCameraIntrinsic); "
                                              "default: a JSON beside the images, else TUM/Kinect defaults"),
    depth_scale: Optional[float] = typer.Option(None, help="depth units per metre; default: 5000 for TUM folders "
                                                "(rgb.txt), else 1000 (16-bit mm)"),
    trajectory: Optional[Path] = typer.Option(None, help="camera poses file (Redwood .log, or TUM "
                                              "'t tx ty tz qx qy qz qw'); default: the folder's own"),
    rerun: Optional[str] = typer.Option(None, help="live view in rerun (view extra): FILE.rrd to record, "
                                        "'spawn' (native viewer) or 'web'; frames are also labelled for it"),
    rerun_color: str = typer.Option("material", help="colour the map by 'material' or 'confidence'"),
) -> None:
    """Stream a recorded RGB-D sequence or ROS 2 bag into a mapping session; write the PLY and a PNG view."""
    from matmap.devkit import map_cli
    map_cli.run(folder, server=server, token=token, out=out, voxel_size_m=voxel_size, max_frames=max_frames,
                model_dir=model_dir, odometry=odometry, intrinsics=intrinsics, depth_scale=depth_scale,
                trajectory=trajectory, rerun=rerun, rerun_color=rerun_color,
                bag_options=dict(color_topic=color_topic, depth_topic=depth_topic, camera_info_topic=camera_info_topic,
                                 world_frame=world_frame, camera_frame=camera_frame, tolerance_s=sync_tolerance))


def bench_service(
    concurrency: str = typer.Option("1,2,4,8", help="comma list of client concurrency levels"),
    server: Optional[str] = typer.Option(None, help="host:port; a loopback server is started if absent"),
    token: Optional[str] = typer.Option(None, envvar="MATMAP_TOKEN"),
    model_dir: Optional[Path] = typer.Option(None, help="model folder for the loopback server"),
    requests: int = typer.Option(20, help="requests per concurrency level"),
    stream_frames: int = typer.Option(20, help="540x960 RGB-D frames for the streaming test"),
    json_out: bool = typer.Option(False, "--json", help="print the report as JSON"),
    out: Optional[Path] = typer.Option(None, help="also write the JSON report to this file/folder"),
    quick: bool = typer.Option(False, help="smoke run: 5 requests per level, 5 stream frames"),
) -> None:
    """perf_analyzer-style sweep + the issue's service targets (ratios from this run)."""
    from matmap.devkit import bench_service as bench
    if quick:
        requests, stream_frames = min(requests, 5), min(stream_frames, 5)
    report = bench.run(levels=_parse_levels(concurrency), server=server, token=token, model_dir=model_dir,
                       requests_per_level=requests, stream_frames=stream_frames)
    text = json.dumps(report, indent=2)
    if out is not None:
        path = out / "service.json" if out.suffix != ".json" else out
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    if json_out:
        sys.stdout.write(text + "\n")
    else:
        bench.print_table(report)


def bench_map(
    json_out: bool = typer.Option(False, "--json", help="Print the results as JSON."),
    out: Path = typer.Option(None, "--out", help="Write the JSON here (a file, or a folder -> bench_map.json); "
                                                 "fusion_map_view.png goes beside it."),
    quick: bool = typer.Option(False, "--quick", help="Fewer repeats and frames (a smoke run)."),
) -> None:
    """Mapper targets: integrate vs Open3D TSDF, 1M-voxel queries, bytes/voxel, fusion gain, odometry drift."""
    from matmap.devkit.bench_map import run
    path = None
    if out is not None:
        path = out / "bench_map.json" if (out.is_dir() or str(out).endswith("/")) else out
        path.parent.mkdir(parents=True, exist_ok=True)
    result = run(progress=not json_out, quick=quick, artifacts_dir=None if path is None else path.parent)
    text = json.dumps(result, indent=2)
    if path is not None:
        path.write_text(text + "\n")
    if json_out:
        print(text)
    else:
        _print_summary(result)


def bench_startup(
    json_out: bool = typer.Option(False, "--json", help="Print the results as JSON."),
    out: Path = typer.Option(None, "--out", help="Write the JSON here (a file, or a folder -> bench_startup.json)."),
    quick: bool = typer.Option(False, "--quick", help="One run of each kind."),
    model_dir: Path = typer.Option(None, help="Model folder (default: the checkout's deploy/models/default)."),
) -> None:
    """Cold start to SERVING with a fresh numba cache dir: compiling vs the shipped kernel cache (target <= 10 s)."""
    from matmap.devkit.bench_startup import run
    from matmap.service.config import DEFAULT_MODEL_DIR
    if model_dir is None and DEFAULT_MODEL_DIR is None:
        raise typer.BadParameter("no default model outside a checkout: pass --model-dir", param_hint="--model-dir")
    result = run(model_dir or DEFAULT_MODEL_DIR, repeats=1 if quick else 3, cold_repeats=1)
    text = json.dumps(result, indent=2)
    if out is not None:
        path = out / "bench_startup.json" if (out.is_dir() or str(out).endswith("/")) else out
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
    if json_out:
        print(text)
    else:
        med = result["median_s"]
        print(f"to SERVING: shipped kernel cache {med['shipped']:.2f} s, cold compile {med['cold']:.2f} s "
              f"(ratio {result['shipped_over_cold']}; target <= {result['target_s']} s: "
              f"{'met' if result['target_met'] else 'NOT met'}; load {result['load_avg_1m']})")


def bench_fleet(
    json_out: bool = typer.Option(False, "--json", help="Print the results as JSON."),
    out: Path = typer.Option(None, "--out", help="Folder for fleet.json."),
    quick: bool = typer.Option(False, "--quick", help="Fewer frames (a smoke run)."),
) -> None:
    """IntegrateFrame through HAProxy (3 fleet replicas) vs direct to one replica, same run (needs haproxy)."""
    from matmap.devkit import bench_fleet as fleet_bench
    args = ["--frames", "30" if quick else "150"] + (["--json"] if json_out else [])
    raise typer.Exit(fleet_bench.main(args + (["--out", str(out)] if out is not None else [])))


def view(
    recording: Optional[Path] = typer.Argument(None, help="a .rrd written by `matmap map --rerun FILE.rrd`"),
    web: bool = typer.Option(False, "--web", help="open rerun's web viewer instead of the native one"),
    server: Optional[str] = typer.Option(None, help="follow a session live on this server (host:port)"),
    session: Optional[str] = typer.Option(None, help="the session id to follow (with --server)"),
    token: Optional[str] = typer.Option(None, envvar="MATMAP_TOKEN", help="bearer token for --server"),
    rerun: str = typer.Option("spawn", help="with --server: 'spawn', 'web' or FILE.rrd"),
    every: float = typer.Option(2.0, help="with --server: seconds between map fetches"),
    updates: int = typer.Option(0, help="with --server: stop after this many fetches (0 = until it closes)"),
    rerun_color: str = typer.Option("material", help="colour the map by 'material' or 'confidence'"),
) -> None:
    """Open a recorded mapping run in rerun, or follow a live session's map on a server."""
    from matmap.devkit import live_view
    from matmap.service.cli_errors import USAGE, CliError
    if server:
        if not session:
            raise CliError("--server needs --session ID (the session to follow)", USAGE)
        live_view.follow(server, session, rerun, token=token, every_s=every, updates=updates, color_by=rerun_color)
        return
    if recording is None:
        raise CliError("give a recording (.rrd) or --server ADDR --session ID", USAGE)
    live_view.open_recording(recording, web=web)


BENCHES = ("model", "map", "service", "startup", "fleet")


def bench_all(
    json_output: bool = typer.Option(True, "--json/--no-json", help="Print the combined JSON."),
    out: str = typer.Option("out/bench", help="Folder for one JSON file per benchmark."),
    quick: bool = typer.Option(False, help="Fewer repeats (smoke run)."),
) -> None:
    """Run every benchmark in turn (`bench model`, `bench map`, `bench service`).

    Each runs in its own process so that one's threads and memory do not disturb the next;
    each prints ratios against the baseline it measured in the same run.
    """
    import subprocess

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    combined: dict[str, object] = {}
    failed = []
    for name in BENCHES:
        cmd = [sys.executable, "-m", "matmap.service.cli", "bench", name, "--json"]
        if quick:
            cmd.append("--quick")
        typer.echo(f"== matmap bench {name}", err=True)
        result = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
        text = result.stdout.strip()
        try:
            combined[name] = json.loads(text[text.index("{"):]) if "{" in text else {}
        except json.JSONDecodeError:
            combined[name] = {"error": "output was not JSON", "stdout_tail": text[-2000:]}
        if result.returncode != 0:
            failed.append(name)
            combined[name] = {"error": f"exit code {result.returncode}", "result": combined[name]}
        (out_dir / f"{name}.json").write_text(json.dumps(combined[name], indent=2) + "\n")
    (out_dir / "all.json").write_text(json.dumps(combined, indent=2) + "\n")
    if json_output:
        typer.echo(json.dumps(combined, indent=2))
    if failed:
        raise typer.Exit(code=1)


def _print_summary(r: dict) -> None:
    from rich.console import Console
    from rich.table import Table
    t = Table(title="matmap bench map")
    for col in ("measure", "value", "target"):
        t.add_column(col)
    i, q, m, f = r["integrate"], r["query"], r["memory"], r["fusion"]
    t.add_row("integrate 640x480x23 @2cm (median ms)", f"{i['ours_update_existing']['median_ms']:.1f}", "")
    t.add_row("Open3D VBG TSDF+colour (median ms)", f"{i['open3d_vbg_tsdf_color']['median_ms']:.1f}", "")
    t.add_row("ratio", f"{i['ratio_median']:.2f}", "<= 1.0")
    t.add_row("ratio at stride 2", f"{i['ratio_stride2_median']:.2f}", "")
    t.add_row("ratio into an empty map", f"{i['ratio_into_empty_map_median']:.2f}", "<= 1.0")
    t.add_row("ratio with 1 mapper thread", f"{i['ratio_1_thread_median']:.2f}", "")
    t.add_row("numpy reference path (median ms)", f"{i['numpy_reference_update_existing']['median_ms']:.1f}", "")
    sv = i["service_540x960_probs500"]
    t.add_row("540x960 depth, 500x500 probs: stride 1 / 2 (median ms)",
              f"{sv['stride1']['median_ms']:.1f} / {sv['stride2']['median_ms']:.1f}", "")
    t.add_row("AABB 1 m query on 1M voxels (median ms)", f"{q['aabb_1m']['median_ms']:.2f}", "<= 5")
    t.add_row("bytes / voxel", f"{m['bytes_per_voxel']:.2f}", "<= 32")
    t.add_row("argmax agreement uint8 vs float32", f"{100 * m['argmax_agreement_uint8_vs_float32']:.3f}%", ">= 99.9%")
    t.add_row("single-frame pixel accuracy", f"{100 * f['single_frame_pixel_accuracy']:.1f}%", "")
    t.add_row("fused voxel accuracy", f"{100 * f['fused_voxel_accuracy']:.1f}%", "")
    t.add_row("fusion gain (points)", f"{f['gain_points']:.1f}", ">= 8")
    o = r["odometry"]
    if "skipped" not in o:
        t.add_row("odometry ATE final (m) / rot (deg)", f"{o['ate_final_m']:.4f} / {o['rot_final_deg']:.3f}", "report")
    s = r.get("odometry_synthetic")
    if s:
        t.add_row("synthetic-orbit odometry ATE final (m) / rot (deg)",
                  f"{s['ate_final_m']:.4f} / {s['rot_final_deg']:.3f}", "report")
    Console().print(t)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("demo")(demo)
    app.command("segment")(segment)
    app.command("map")(map_sequence)
    app.command("view")(view)
    from matmap.devkit import bag_export  # ROS 2 bag out (issue 15)
    app.command("export-bag")(bag_export.command)
    bench_app.command("service")(bench_service)
    bench_app.command("map")(bench_map)
    bench_app.command("startup")(bench_startup)
    bench_app.command("fleet")(bench_fleet)
    bench_app.command("all")(bench_all)
