"""Starting a matmap server for tools and tests: in this process, or as a `matmap serve` subprocess.

Why one module: the demo, the benchmarks, `matmap map` and the test fixtures each had their
own way to start a server, pick a port and wait for the model. Both helpers here bind port 0
(the OS picks a free port: no race between choosing and binding) and return once the model
is loaded (SERVING), or raise with what the server said.

    with local_server(settings) as (server, address): ...            # in process
    with serve_subprocess(model_dir, stream_window=1) as (address, pid): ...   # `matmap serve`
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional

REPO_ROOT = Path(__file__).resolve().parent.parent


def start_local(settings, **kw):
    """create_server + start (the model loads in the background); returns (server, port)."""
    from matmap.service.server import create_server
    server, port = create_server(settings, **kw)
    server.start()
    return server, port


@contextmanager
def local_server(settings, *, ready_timeout_s: Optional[float] = 180.0, grace_s: float = 1.0, **kw
                 ) -> Iterator[tuple[object, str]]:
    """A server in this process on settings.host:<port> (port 0: a free one); yields
    (server, "host:port") once the model is loaded (ready_timeout_s=None: at once). Raises
    RuntimeError naming the load error when the model does not load."""
    server, port = start_local(settings, **kw)
    try:
        if ready_timeout_s is not None:
            deadline = time.monotonic() + ready_timeout_s
            while not server.state.ready.wait(0.2):
                if server.state.load_error or time.monotonic() > deadline:
                    raise RuntimeError(f"the model did not load: {server.state.load_error or 'timed out'}")
        yield server, f"{settings.host}:{port}"
    finally:
        server.stop(grace_s=grace_s)


@contextmanager
def serve_subprocess(model_dir: Optional[Path], snapshot_dir: Optional[Path] = None, *, ready_timeout_s: float = 180.0,
                     keep_matmap_env: bool = False, log_path: Optional[Path] = None,
                     **flags) -> Iterator[tuple[str, int]]:
    """`matmap serve` on 127.0.0.1:<free port> as a subprocess (JSON logs on stderr, read for the
    port and for "model ready"); yields ("127.0.0.1:port", pid). flags become --flag-name value;
    model_dir None: the server's own default. Every log line also goes to log_path when given.
    MATMAP_* variables of this process are not passed on unless keep_matmap_env."""
    snapshot_dir = Path(snapshot_dir or tempfile.mkdtemp(prefix="matmap-serve-"))
    cmd = [sys.executable, "-m", "matmap.service.cli", "serve", "--host", "127.0.0.1", "--port", "0",
           "--metrics-port", "0", "--snapshot-dir", str(snapshot_dir), "--log-json"]
    if model_dir is not None:
        cmd += ["--model-dir", str(model_dir)]
    for key, value in flags.items():
        cmd += [f"--{key.replace('_', '-')}", str(value)]
    env = dict(os.environ) if keep_matmap_env else {k: v for k, v in os.environ.items() if not k.startswith("MATMAP_")}
    proc = subprocess.Popen(cmd, cwd=REPO_ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    port: list[int] = []
    ready = threading.Event()
    tail: list[str] = []

    log = None
    if log_path is not None:
        Path(log_path).parent.mkdir(parents=True, exist_ok=True)
        log = open(log_path, "w")

    def read() -> None:
        for line in proc.stderr:
            if log is not None:
                log.write(line)
                log.flush()
            tail.append(line)
            del tail[:-20]
            try:
                entry = json.loads(line)
            except ValueError:
                continue
            if entry.get("msg") == "listening":
                port.append(int(entry["port"]))
            elif entry.get("msg") == "model ready":
                ready.set()
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + ready_timeout_s
        while not ready.wait(0.2):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("matmap serve did not start:\n" + "".join(tail))
        yield f"127.0.0.1:{port[0]}", proc.pid
    finally:
        stop_process(proc)
        if log is not None:
            reader.join(5)
            log.close()


def stop_process(proc: subprocess.Popen, grace_s: float = 30.0) -> None:
    """SIGTERM (the server drains and snapshots), then SIGKILL if it is still there after grace_s."""
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)
