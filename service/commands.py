"""CLI commands of the service package: `serve`, `segment`, `map`, `bench service`.

Registered by service/cli.py through `register(app, bench_app)`. Heavy imports happen inside
the command bodies so `matmap --help` stays fast; nothing here imports torch.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer


def _parse_levels(text: str) -> list[int]:
    try:
        levels = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise typer.BadParameter(f"--concurrency must be a comma list of integers, got {text!r}") from None
    if not levels or min(levels) < 1:
        raise typer.BadParameter("--concurrency levels must be >= 1")
    return levels


def serve(
    host: Optional[str] = typer.Option(None, help="bind address [env MATMAP_HOST; default 127.0.0.1: a non-loopback "
                                       "address needs auth tokens / mTLS or --allow-insecure-remote]"),
    port: Optional[int] = typer.Option(None, help="gRPC port, 0 = any free [MATMAP_PORT; 50051]"),
    metrics_port: Optional[int] = typer.Option(None, help="Prometheus /metrics port, 0 disables [MATMAP_METRICS_PORT; 9100]"),
    model_dir: Optional[Path] = typer.Option(None, help="folder with segmenter.onnx (+ fcn.onnx) [MATMAP_MODEL_DIR; deploy/models/default]"),
    snapshot_dir: Optional[Path] = typer.Option(None, help="where session snapshots go [MATMAP_SNAPSHOT_DIR; ./snapshots]"),
    working_width: Optional[int] = typer.Option(None, help="model working width [MATMAP_WORKING_WIDTH; 500]"),
    working_height: Optional[int] = typer.Option(None, help="model working height [MATMAP_WORKING_HEIGHT; 500]"),
    max_pixels: Optional[int] = typer.Option(None, help="largest accepted image in pixels [MATMAP_MAX_PIXELS]"),
    max_message_bytes: Optional[int] = typer.Option(None, help="gRPC message limit [MATMAP_MAX_MESSAGE_BYTES; 64 MiB]"),
    max_concurrent_requests: Optional[int] = typer.Option(None, help="inference calls at once [MATMAP_MAX_CONCURRENT_REQUESTS; 4]"),
    max_queue: Optional[int] = typer.Option(None, help="calls waiting for a slot [MATMAP_MAX_QUEUE; 8]"),
    max_sessions: Optional[int] = typer.Option(None, help="[MATMAP_MAX_SESSIONS; 64]"),
    session_ttl_s: Optional[float] = typer.Option(None, help="idle session eviction [MATMAP_SESSION_TTL_S; 3600]"),
    default_max_voxels: Optional[int] = typer.Option(None, help="per-session voxel cap [MATMAP_DEFAULT_MAX_VOXELS]"),
    intra_op_threads: Optional[int] = typer.Option(None, help="onnxruntime threads, 0 = usable CPUs [MATMAP_INTRA_OP_THREADS]"),
    intra_op_spinning: Optional[bool] = typer.Option(None, "--intra-op-spinning/--no-intra-op-spinning",
                                                     help="idle onnxruntime threads spin [MATMAP_INTRA_OP_SPINNING; off]"),
    stream_window: Optional[int] = typer.Option(None, help="frames of one stream segmented at once, 0 = usable CPUs "
                                                "(at most 4) [MATMAP_STREAM_WINDOW; 0]"),
    auth_token: Optional[str] = typer.Option(None, help="shared bearer token [MATMAP_AUTH_TOKEN]; per-client: MATMAP_AUTH_TOKENS JSON"),
    tls_cert: Optional[Path] = typer.Option(None, help="server certificate PEM [MATMAP_TLS_CERT_FILE]"),
    tls_key: Optional[Path] = typer.Option(None, help="server key PEM [MATMAP_TLS_KEY_FILE]"),
    tls_client_ca: Optional[Path] = typer.Option(None, help="client CA PEM: requires client certs (mTLS) [MATMAP_TLS_CLIENT_CA_FILE]"),
    allow_insecure_remote: Optional[bool] = typer.Option(
        None, "--allow-insecure-remote/--no-allow-insecure-remote",
        help="listen beyond loopback with no client authentication (logged as a warning) "
             "[MATMAP_ALLOW_INSECURE_REMOTE; off]"),
    max_working_pixels: Optional[int] = typer.Option(None, help="largest working width*height [MATMAP_MAX_WORKING_PIXELS; 1048576]"),
    max_request_bytes: Optional[int] = typer.Option(None, help="largest memory estimate of one call [MATMAP_MAX_REQUEST_BYTES; 1 GiB]"),
    memory_budget_bytes: Optional[int] = typer.Option(None, help="memory of the whole process, 0 = 80%% of the "
                                                      "cgroup limit or machine [MATMAP_MEMORY_BUDGET_BYTES; 0]"),
    max_open_streams: Optional[int] = typer.Option(None, help="streams open at once [MATMAP_MAX_OPEN_STREAMS; 32]"),
    stream_read_timeout_s: Optional[float] = typer.Option(None, help="idle stream timeout [MATMAP_STREAM_READ_TIMEOUT_S; 60]"),
    log_level: Optional[str] = typer.Option(None, help="[MATMAP_LOG_LEVEL; INFO]"),
    log_json: Optional[bool] = typer.Option(None, "--log-json/--log-text", help="[MATMAP_LOG_JSON; json]"),
    drain_grace_s: Optional[float] = typer.Option(None, help="SIGTERM grace for in-flight calls [MATMAP_DRAIN_GRACE_S; 20]"),
    drain_notice_s: Optional[float] = typer.Option(None, help="SIGTERM: NOT_SERVING but serving this long first [MATMAP_DRAIN_NOTICE_S; 1]"),
) -> None:
    """Run the gRPC server (flags > MATMAP_* environment > defaults)."""
    from pydantic import ValidationError

    from matmap.service.config import Settings
    from matmap.service.server import serve as run_server

    try:
        settings = Settings.with_overrides(
            host=host, port=port, metrics_port=metrics_port, model_dir=model_dir, snapshot_dir=snapshot_dir,
            working_width=working_width, working_height=working_height, max_pixels=max_pixels,
            max_message_bytes=max_message_bytes, max_concurrent_requests=max_concurrent_requests,
            max_queue=max_queue, max_sessions=max_sessions, session_ttl_s=session_ttl_s,
            default_max_voxels=default_max_voxels, intra_op_threads=intra_op_threads,
            intra_op_spinning=intra_op_spinning, stream_window=stream_window, auth_token=auth_token,
            tls_cert_file=tls_cert, tls_key_file=tls_key, tls_client_ca_file=tls_client_ca,
            allow_insecure_remote=allow_insecure_remote, max_working_pixels=max_working_pixels,
            max_request_bytes=max_request_bytes, memory_budget_bytes=memory_budget_bytes,
            max_open_streams=max_open_streams, stream_read_timeout_s=stream_read_timeout_s, log_level=log_level,
            log_json=log_json, drain_grace_s=drain_grace_s, drain_notice_s=drain_notice_s)
    except ValidationError as exc:
        typer.echo(f"invalid configuration:\n{exc}", err=True)
        raise typer.Exit(2)
    raise typer.Exit(run_server(settings))


def segment(
    image: Path = typer.Argument(..., exists=True, dir_okay=False, help="colour image (PNG/JPEG/PPM)"),
    depth: Optional[Path] = typer.Option(None, exists=True, dir_okay=False, help="registered 16-bit depth PNG"),
    depth_scale: float = typer.Option(1000.0, help="depth units per metre (1000 = mm, 5000 = TUM)"),
    server: Optional[str] = typer.Option(None, help="host:port of a matmap server; local onnxruntime if absent"),
    token: Optional[str] = typer.Option(None, envvar="MATMAP_TOKEN", help="bearer token for --server"),
    model_dir: Optional[Path] = typer.Option(None, help="model folder for local runs"),
    out: Optional[Path] = typer.Option(None, help="write a label overlay PNG with a legend here"),
    no_crf: bool = typer.Option(False, "--no-crf", help="use fcn.onnx (the network without the CRF-RNN)"),
) -> None:
    """Label every pixel of IMAGE with a MINC material; prints the class table."""
    from matmap.service import segment_cli
    segment_cli.run(image, depth=depth, depth_scale=depth_scale, server=server, token=token,
                    model_dir=model_dir, out=out, with_crf=not no_crf)


def map_sequence(
    folder: Path = typer.Argument(..., exists=True, file_okay=False, help="TUM RGB-D or Redwood/Open3D folder"),
    server: Optional[str] = typer.Option(None, help="host:port; a loopback server is started if absent"),
    token: Optional[str] = typer.Option(None, envvar="MATMAP_TOKEN"),
    out: Path = typer.Option(Path("out/map"), help="output folder (map.ply, map.png, summary.json)"),
    voxel_size: float = typer.Option(0.02, help="voxel edge in metres"),
    max_frames: int = typer.Option(0, help="stop after this many frames (0 = all)"),
    model_dir: Optional[Path] = typer.Option(None, help="model folder for the loopback server"),
    odometry: bool = typer.Option(False, help="let the server track the camera (ignore file poses)"),
) -> None:
    """Stream a recorded RGB-D sequence into a mapping session; write the PLY and a PNG view."""
    from matmap.service import map_cli
    map_cli.run(folder, server=server, token=token, out=out, voxel_size_m=voxel_size, max_frames=max_frames,
                model_dir=model_dir, odometry=odometry)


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
    from matmap.service import bench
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


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("serve")(serve)
    app.command("segment")(segment)
    app.command("map")(map_sequence)
    bench_app.command("service")(bench_service)
