"""A one-machine fleet: N `matmap serve` replicas (fleet mode, one shared snapshot folder)
behind HAProxy on loopback ports, started and stopped by the caller (tests/fleet, bench_fleet).

Why real processes: SIGTERM drains and SIGKILL crashes are what the fleet must survive, and
HAProxy's consistent hash + readiness checks are what moves sessions; an in-process fake of
either would test the fake. HAProxy is the Debian package (`make sysdeps` installs it);
`haproxy_binary()` is None without it.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from string import Template
from typing import Optional

REPO = Path(__file__).resolve().parent.parent
HAPROXY_TEMPLATE = REPO / "deploy" / "haproxy" / "haproxy.cfg"


def haproxy_binary() -> Optional[str]:
    return shutil.which("haproxy") or next((p for p in ("/usr/sbin/haproxy",) if os.access(p, os.X_OK)), None)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_port(port: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as sock:
            sock.settimeout(0.2)
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


def ready(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=1) as response:
            return response.status == 200
    except OSError:
        return False


@dataclass
class Replica:
    name: str
    port: int
    readiness_port: int
    proc: Optional[subprocess.Popen] = None
    log: list = field(default_factory=list)
    generation: int = 0

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


class Fleet:
    """Replicas r1..rN (+ spare slots for scale-up) behind one HAProxy."""

    def __init__(self, folder: Path, model_dir: Path, *, replicas: int = 3, slots: int = 4,
                 env: Optional[dict] = None, serve_args: Optional[list] = None, check_inter_ms: int = 200,
                 check_fall: int = 2) -> None:
        self.folder = Path(folder)
        self.snapshot_dir = self.folder / "snapshots"
        self.model_dir = Path(model_dir)
        self.env = dict(env or {})
        self.serve_args = list(serve_args or [])
        self.replicas = [Replica(f"r{i + 1}", free_port(), free_port()) for i in range(slots)]
        self.initial = replicas
        self.port = free_port()
        self.check_inter_ms, self.check_fall = check_inter_ms, check_fall
        self.haproxy: Optional[subprocess.Popen] = None
        self.haproxy_log: list[str] = []

    # ------------------------------------------------------------------ replicas
    def start_replica(self, replica: Replica, timeout_s: float = 240.0) -> None:
        replica.generation += 1
        cmd = [sys.executable, "-m", "matmap.service.cli", "serve", "--host", "127.0.0.1", "--port", str(replica.port),
               "--metrics-port", "0", "--model-dir", str(self.model_dir), "--snapshot-dir", str(self.snapshot_dir),
               "--log-json", *self.serve_args]
        env = {k: v for k, v in os.environ.items() if not k.startswith("MATMAP_")}
        env.update({"MATMAP_FLEET": "1", "MATMAP_REPLICA_ID": f"{replica.name}.{replica.generation}",
                    "MATMAP_READINESS_PORT": str(replica.readiness_port)}, **self.env)
        replica.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                        text=True)
        up = threading.Event()
        lines = replica.log

        def read(proc=replica.proc):
            for line in proc.stderr:
                try:
                    entry = json.loads(line)
                except ValueError:
                    entry = {"msg": line.rstrip()}
                entry["replica"] = f"{replica.name}.{replica.generation}"
                lines.append(entry)
                if entry.get("msg") == "model ready":
                    up.set()
        threading.Thread(target=read, daemon=True).start()
        deadline = time.monotonic() + timeout_s
        while not up.wait(0.2):
            if replica.proc.poll() is not None or time.monotonic() > deadline:
                replica.proc.kill()
                raise RuntimeError(f"{replica.name} not ready (exit {replica.proc.poll()}): {lines[-5:]}")

    def wait_in_pool(self, replica: Replica, timeout_s: float = 30.0) -> None:
        """Until HAProxy could see it: /readyz 200 plus two check intervals."""
        deadline = time.monotonic() + timeout_s
        while not ready(replica.readiness_port):
            if time.monotonic() > deadline or not replica.alive:
                raise RuntimeError(f"{replica.name} never ready: {replica.log[-3:]}")
            time.sleep(0.05)
        time.sleep(2 * self.check_inter_ms / 1000)

    def stop_replica(self, replica: Replica, sig: int = signal.SIGTERM, timeout_s: float = 60.0) -> int:
        assert replica.proc is not None
        replica.proc.send_signal(sig)
        code = replica.proc.wait(timeout_s)
        time.sleep(2 * self.check_inter_ms / 1000)  # HAProxy marks it down
        return code

    # ------------------------------------------------------------------ HAProxy
    def haproxy_config(self) -> str:
        servers = "\n".join(f"    server {r.name} 127.0.0.1:{r.port} port {r.readiness_port} check-proto h1" for r in self.replicas)
        return Template(HAPROXY_TEMPLATE.read_text()).substitute(
            BIND="127.0.0.1", PORT=self.port, SERVERS=servers, CHECK_INTER_MS=self.check_inter_ms,
            CHECK_FALL=self.check_fall)

    def start(self) -> "Fleet":
        binary = haproxy_binary()
        if binary is None:
            raise RuntimeError("haproxy is not installed (make sysdeps)")
        self.snapshot_dir.mkdir(parents=True, exist_ok=True)
        errors: list = []

        def start(replica: Replica) -> None:
            try:
                self.start_replica(replica)
            except Exception as exc:  # noqa: BLE001 - raised below, after the others finished
                errors.append(exc)
        threads = [threading.Thread(target=start, args=(r,)) for r in self.replicas[:self.initial]]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if errors:
            self.close()
            raise errors[0]
        config = self.folder / "haproxy.cfg"
        config.write_text(self.haproxy_config())
        check = subprocess.run([binary, "-c", "-f", str(config)], capture_output=True, text=True)
        if check.returncode != 0:
            raise RuntimeError(f"haproxy config refused: {check.stdout}{check.stderr}")
        self.haproxy = subprocess.Popen([binary, "-db", "-f", str(config)], stdout=subprocess.DEVNULL,
                                        stderr=subprocess.PIPE, text=True)
        threading.Thread(target=lambda: self.haproxy_log.extend(self.haproxy.stderr), daemon=True).start()
        if not wait_port(self.port, 10):
            raise RuntimeError(f"haproxy did not listen: {self.haproxy_log[-5:]}")
        for replica in self.replicas[:self.initial]:
            self.wait_in_pool(replica)
        return self

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def close(self) -> None:
        for replica in self.replicas:
            if replica.alive:
                replica.proc.send_signal(signal.SIGTERM)
        for replica in self.replicas:
            if replica.proc is not None:
                try:
                    replica.proc.wait(30)
                except subprocess.TimeoutExpired:
                    replica.proc.kill()
        if self.haproxy is not None and self.haproxy.poll() is None:
            self.haproxy.terminate()
            try:
                self.haproxy.wait(10)
            except subprocess.TimeoutExpired:
                self.haproxy.kill()

    def __enter__(self) -> "Fleet":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ evidence
    def snapshot_metas(self) -> list[dict]:
        metas = []
        for path in self.snapshot_dir.glob("*.json"):
            if path.name.startswith("shutdown-"):
                continue
            try:
                metas.append(json.loads(path.read_text()))
            except (OSError, ValueError):
                pass
        return metas

    def logged_writers(self) -> dict[tuple[str, int], set]:
        """(session id, epoch) -> replica processes that logged a recorded save under it: every
        save ever made (superseded write-behind files are deleted, the log lines stay)."""
        writers: dict[tuple[str, int], set] = {}
        for replica in self.replicas:
            for entry in list(replica.log):
                if entry.get("msg") == "session saved" and entry.get("epoch"):
                    writers.setdefault((entry["session"], entry["epoch"]), set()).add(entry["replica"])
        return writers

    def writers_per_epoch(self) -> dict[tuple[str, int], set]:
        """(session id, epoch) -> replicas that wrote a snapshot recorded under it. Superseded
        write-behind snapshots are deleted, so the lease records are read too."""
        writers: dict[tuple[str, int], set] = {}
        for meta in self.snapshot_metas():
            if "epoch" in meta:
                writers.setdefault((meta["session_id"], meta["epoch"]), set()).add(meta["writer"])
        for record in (self.snapshot_dir / "leases").glob("*/*/[0-9]*.json"):
            data = json.loads(record.read_text())
            if data.get("snapshot_id") and (self.snapshot_dir / f"{data['snapshot_id']}.json").is_file():
                meta = json.loads((self.snapshot_dir / f"{data['snapshot_id']}.json").read_text())
                if meta.get("epoch") == data["epoch"]:  # a claim inherits its predecessor's snapshot id
                    writers.setdefault((record.parent.name, data["epoch"]), set()).add(data["holder"])
        return writers
