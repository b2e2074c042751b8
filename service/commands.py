"""The runtime's CLI command: `matmap serve` (the tools' commands live in matmap.devkit.commands).

Registered by service/cli.py through `register(app, bench_app)`. Heavy imports happen inside
the command bodies so `matmap --help` stays fast; nothing here imports torch.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def serve(
    host: Optional[str] = typer.Option(None, help="bind address [env MATMAP_HOST; default 127.0.0.1: a non-loopback "
                                       "address needs auth tokens / mTLS or --allow-insecure-remote]"),
    port: Optional[int] = typer.Option(None, help="gRPC port, 0 = any free [MATMAP_PORT; 50051]"),
    metrics_port: Optional[int] = typer.Option(None, help="Prometheus /metrics port, 0 disables [MATMAP_METRICS_PORT; 9100]"),
    model_dir: Optional[Path] = typer.Option(None, help="folder with segmenter.onnx (+ fcn.onnx) [MATMAP_MODEL_DIR; in a checkout deploy/models/default, else required]"),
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
    live_view: Optional[str] = typer.Option(None, help="push every session's frames and map to rerun (view extra): "
                                            "rerun+http://HOST:9876/proxy or a folder of SESSION.rrd [MATMAP_LIVE_VIEW; off]"),
) -> None:
    """Run the gRPC server (flags > MATMAP_* environment > defaults)."""
    from pydantic import ValidationError

    from matmap.service.cli_errors import MODEL, USAGE, CliError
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
            log_json=log_json, drain_grace_s=drain_grace_s, drain_notice_s=drain_notice_s,
            live_view=live_view)
    except ValidationError as exc:  # one line: each field and what is wrong with it
        wrong = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'settings'}: {e['msg']} (got {e.get('input')!r})"
                          for e in exc.errors())
        raise CliError(f"invalid configuration: {wrong}", USAGE) from None
    problem = model_dir_problem(settings.model_dir)
    if problem:  # a server without its model would stay NOT_SERVING forever: say so and stop
        raise CliError(problem, MODEL)
    raise typer.Exit(run_server(settings))


def model_dir_problem(model_dir: Optional[Path]) -> Optional[str]:
    """Why `model_dir` cannot be served (one line), or None. Loading errors of a model that is
    there (a corrupt file) end `matmap serve` with exit 1 after the load (server.serve)."""
    from matmap.service.config import MODEL_DIR_HELP

    if model_dir is None:
        return f"no model folder: {MODEL_DIR_HELP}"
    path = Path(model_dir)
    segmenter = path / "segmenter.onnx" if path.is_dir() else path
    if not segmenter.is_file():
        return f"no model at {path} (no {segmenter.name} there): {MODEL_DIR_HELP}"
    return None


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("serve")(serve)
