"""Server configuration: pydantic-settings with MATMAP_* environment variables, CLI on top.

Precedence (highest first): command-line flags of `matmap serve` > `MATMAP_<FIELD>`
environment variables (e.g. `MATMAP_PORT=50052`, `MATMAP_AUTH_TOKENS='{"tok": "robot-1"}'`, or MATMAP_AUTH_TOKENS_FILE=/secrets/tokens.json)
> the defaults below. `Settings.with_overrides(**flags)` applies the flags that were given
(None means "not given") on top of the environment.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

from pydantic import Field, PrivateAttr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from matmap.mapper.threads import usable_cpus  # noqa: F401 (service.config.usable_cpus: the one copy)

REPO_ROOT = Path(__file__).resolve().parent.parent
# The default model ships with the repository checkout (editable installs), not in the wheel: the
# image copies it to /opt/matmap/models/default and sets MATMAP_MODEL_DIR, clusters mount a newer
# one. A non-editable install has no default: `matmap serve` then asks for --model-dir or
# MATMAP_MODEL_DIR in one line and exits 2 (commands.serve; docs/service.md).
_CHECKOUT_MODEL_DIR = REPO_ROOT / "deploy" / "models" / "default"
DEFAULT_MODEL_DIR: Optional[Path] = _CHECKOUT_MODEL_DIR if _CHECKOUT_MODEL_DIR.is_dir() else None
MODEL_DIR_HELP = ("pass --model-dir or set MATMAP_MODEL_DIR to a folder with segmenter.onnx "
                  "(only a repository checkout has a default, deploy/models/default)")


class Settings(BaseSettings):
    """Every knob of the matmap server; units in the names."""

    model_config = SettingsConfigDict(env_prefix="MATMAP_", extra="ignore", validate_default=True)
    _file_tokens: dict = PrivateAttr(default_factory=dict)

    # Network (loopback by default: see allow_insecure_remote and docs/security.md)
    host: str = Field("127.0.0.1", description="gRPC bind address; a non-loopback one needs auth or "
                      "allow_insecure_remote")
    port: int = Field(50051, ge=0, le=65535, description="gRPC port; 0 picks a free one")
    metrics_port: int = Field(9100, ge=0, le=65535, description="Prometheus HTTP port; 0 disables")
    metrics_host: str = Field("127.0.0.1", description="/metrics bind address (never authenticated)")
    max_message_bytes: int = Field(64 * 1024 * 1024, gt=0,
                                   description="gRPC max send/receive message size (default 4 MiB is too small)")
    # Model
    model_dir: Optional[Path] = Field(DEFAULT_MODEL_DIR, description="folder with segmenter.onnx (+ fcn.onnx); "
                                      "None outside a repository checkout: then it must be given")
    working_width: int = Field(500, gt=0, le=4096)
    working_height: int = Field(500, gt=0, le=4096)
    max_pixels: int = Field(4096 * 4096, gt=0, description="largest accepted image, width*height")
    intra_op_threads: int = Field(0, ge=0, description="onnxruntime threads; 0 = CPUs this process may use")
    intra_op_spinning: bool = Field(False, description="let idle onnxruntime threads spin; off: they yield "
                                    "the CPU to the mapper and other requests (faster when they share cores)")
    stream_window: int = Field(0, ge=0, le=16,
                               description="frames of one stream (IntegrateFrames, StreamSegment) segmented at "
                               "once, each on its own onnxruntime thread(s); 0 = the CPUs this process may use, "
                               "at most 4")
    warmup: bool = True
    # Limits
    max_concurrent_requests: int = Field(4, gt=0, description="inference/integration calls running at once")
    max_queue: int = Field(8, ge=0, description="calls waiting for a slot; beyond it RESOURCE_EXHAUSTED")
    max_sessions: int = Field(64, gt=0)
    session_ttl_s: float = Field(3600.0, gt=0, description="idle sessions are snapshotted and evicted")
    default_max_voxels: int = Field(2_000_000, gt=0, description="per-session voxel cap when the config says 0")
    max_stream_frames: int = Field(100_000, gt=0, description="frames per IntegrateFrames call")
    # Storage
    snapshot_dir: Path = Path("./snapshots")
    max_snapshot_bytes: int = Field(256 * 1024 * 1024, gt=0,
                                    description="largest snapshot map file LoadSession reads (checked before "
                                    "reading); a map at the default 2 M voxel cap is ~62 MB")
    snapshot_on_evict: bool = True
    snapshot_on_shutdown: bool = True
    # Security
    auth_token: Optional[str] = Field(None, description="one shared token (client identity 'default')")
    auth_tokens: dict[str, str] = Field(default_factory=dict,
                                        description="token -> client name; sessions are isolated per client")
    auth_tokens_file: Optional[Path] = Field(None, description="JSON file {token: client}, e.g. a mounted Secret")
    tls_cert_file: Optional[Path] = None
    tls_key_file: Optional[Path] = None
    tls_client_ca_file: Optional[Path] = Field(None, description="set to require client certificates (mTLS)")
    allow_insecure_remote: bool = Field(False, description="listen on non-loopback addresses without bearer "
                                        "tokens or mTLS (any peer may then use and close any session); "
                                        "logged as a warning")
    # Budgets: every request is checked against these BEFORE the work (service.budgets, docs/security.md)
    max_working_pixels: int = Field(1024 * 1024, gt=0, description="largest working_width * working_height "
                                    "a request may ask for (segmenter memory grows with it)")
    inference_bytes_per_pixel: int = Field(400, gt=0, description="segmenter peak memory per working pixel "
                                           "(shipped model: 284 at 500x500, 331 at 1024x1024, ~380 at 4096x4096)")
    max_request_bytes: int = Field(1 << 30, gt=0, description="largest memory estimate of one call (frame, "
                                   "segmentation, query, export); larger ones get RESOURCE_EXHAUSTED")
    memory_budget_bytes: int = Field(0, ge=0, description="memory the process may use in all (model included): "
                                     "sessions reserve their maximum, calls their estimate; 0 = 80% of the "
                                     "cgroup memory limit, or of the machine's memory without one")
    max_query_voxels: int = Field(500_000, gt=0, description="QueryRegion return_voxels: most voxels one answer "
                                  "lists (counted before any is built); ExportMap for more")
    max_export_bytes: int = Field(1 << 30, gt=0, description="largest estimated ExportMap file")
    max_tsdf_blocks: int = Field(2048, gt=0, description="TSDF blocks (16^3 voxels, ~80 KiB) per enable_tsdf "
                                 "session; a frame that would exceed it is refused before any change")
    max_concurrent_map_requests: int = Field(2, gt=0, description="map calls (query, export, save, load, "
                                             "create, close) running at once")
    max_map_queue: int = Field(8, ge=0, description="map calls waiting for a slot; beyond it RESOURCE_EXHAUSTED")
    # Streams and connections (idle or slow peers must not hold threads)
    max_open_streams: int = Field(32, gt=0, description="IntegrateFrames + StreamSegment calls open at once")
    stream_read_timeout_s: float = Field(60.0, gt=0, description="a stream that sends no complete message "
                                         "for this long ends with DEADLINE_EXCEEDED")
    spare_threads: int = Field(16, gt=0, description="server threads beyond what admitted work can hold: "
                               "health, reflection, GetModelInfo, ListSessions and refusals always get one")
    max_connection_idle_s: float = Field(300.0, ge=0, description="close connections with no call for this "
                                         "long (0 = never)")
    max_connection_age_s: float = Field(7200.0, ge=0, description="ask clients to reconnect after this long "
                                        "(GOAWAY; 0 = never)")
    max_connection_age_grace_s: float = Field(600.0, ge=0, description="calls still open this long after "
                                              "max_connection_age are cancelled")
    keepalive_time_s: float = Field(60.0, gt=0, description="server pings an idle connection this often")
    keepalive_timeout_s: float = Field(20.0, gt=0, description="... and closes it when the ping is not "
                                       "answered within this")
    # Per-client quotas, keyed on the client identity (service.admission.client_key)
    max_sessions_per_client: int = Field(16, gt=0, description="open sessions of one client")
    max_calls_per_client: int = Field(8, gt=0, description="unary calls of one client in flight (its streams count "
                                      "against max_streams_per_client)")
    max_streams_per_client: int = Field(8, gt=0, description="open streams of one client")
    # Memory returned to the OS (service.heap): glibc keeps freed memory in up to 8 heaps per core
    malloc_arena_max: int = Field(1, ge=0, description="glibc malloc arenas for `matmap serve` (mallopt "
                                  "M_ARENA_MAX at start-up; 0 = glibc's default of 8 per core; an explicit "
                                  "MALLOC_ARENA_MAX environment variable wins)")
    # Fleet: replicas behind a consistent-hash balancer share snapshot_dir (service.handoff, docs/fleet.md)
    fleet: bool = Field(False, description="session leases with fencing epochs on snapshot_dir, write-behind, "
                        "and a call for a session this replica does not hold loads it from the shared folder")
    replica_id: str = Field("", description="this replica's name in lease records; '' = hostname-pid-random")
    lease_ttl_s: float = Field(10.0, gt=0, description="a lease not renewed for this long may be claimed by "
                               "another replica (its holder stops 25% earlier)")
    handoff_wait_s: float = Field(5.0, ge=0, description="a call for a session a live replica holds waits this "
                                  "long for it to be handed over, then UNAVAILABLE")
    fleet_poll_s: float = Field(0.25, gt=0, description="how often a replica renews leases, answers handoff "
                                "requests and writes sessions behind")
    write_behind_frames: int = Field(8, gt=0, description="save a session after this many unsaved frames (in "
                                     "the background; at twice as many the frame path saves inline)")
    write_behind_s: float = Field(2.0, gt=0, description="... or when its oldest unsaved frame is this old")
    readiness_port: int = Field(0, ge=0, le=65535, description="HTTP GET /readyz on metrics_host: 200 when "
                                "serving, 503 while loading or draining (balancer health checks); 0 = off")
    # Live view (service.live_view; needs the `view` extra, rerun-sdk)
    live_view: Optional[str] = Field(None, description="push every session's frames and map to rerun: a viewer's "
                                     "gRPC address (rerun+http://HOST:9876/proxy; run `rerun` there) or a folder "
                                     "for one SESSION.rrd per session; unset = off")
    live_view_map_every_s: float = Field(2.0, gt=0, description="how often a session's voxel map is sent to the "
                                         "live view (each send copies the map's arrays)")
    # Operations
    log_level: str = "INFO"
    log_json: bool = True
    drain_grace_s: float = Field(20.0, ge=0, description="SIGTERM: time given to in-flight calls")
    drain_notice_s: float = Field(1.0, ge=0, description="SIGTERM: NOT_SERVING but still serving, for balancers")

    @field_validator("log_level")
    @classmethod
    def _level(cls, value: str) -> str:
        value = value.upper()
        if value not in {"DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"}:
            raise ValueError(f"log_level must be DEBUG/INFO/WARNING/ERROR/CRITICAL, got {value!r}")
        return value

    @model_validator(mode="after")
    def _tls_pairs(self) -> "Settings":
        if (self.tls_cert_file is None) != (self.tls_key_file is None):
            raise ValueError("tls_cert_file and tls_key_file must be given together")
        if self.tls_client_ca_file is not None and self.tls_cert_file is None:
            raise ValueError("tls_client_ca_file (mTLS) needs tls_cert_file and tls_key_file")
        for name in ("tls_cert_file", "tls_key_file", "tls_client_ca_file"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise ValueError(f"{name}: no such file {path}")
        if self.auth_tokens_file is not None:
            try:
                table = json.loads(Path(self.auth_tokens_file).read_text())
            except (OSError, ValueError) as exc:
                raise ValueError(f"auth_tokens_file: cannot read a JSON object from {self.auth_tokens_file}: {exc}") from exc
            if not isinstance(table, dict) or not all(isinstance(k, str) and isinstance(v, str) and k and v
                                                      for k, v in table.items()):
                raise ValueError("auth_tokens_file: must hold a JSON object {token: client name} of non-empty strings")
            self._file_tokens = table
        if self.auth_token is not None and self.auth_token in self.auth_tokens:
            raise ValueError("auth_token is also a key of auth_tokens")
        if self.working_width * self.working_height > self.max_working_pixels:
            raise ValueError(f"working_width x working_height = {self.working_width * self.working_height} "
                             f"exceeds max_working_pixels {self.max_working_pixels}")
        if not self.authenticated and not self.allow_insecure_remote:
            for name in ("host", "metrics_host"):
                if not is_loopback(getattr(self, name)):
                    raise ValueError(
                        f"{name} {getattr(self, name)!r} is not a loopback address and no client authentication "
                        "is configured (auth_token / auth_tokens / auth_tokens_file, or tls_client_ca_file): "
                        "configure one, or set allow_insecure_remote (MATMAP_ALLOW_INSECURE_REMOTE=1, "
                        "--allow-insecure-remote) to accept calls from any peer")
        return self

    @classmethod
    def with_overrides(cls, **flags: object) -> "Settings":
        """Environment + defaults, with the given non-None flags on top (CLI > env > defaults)."""
        return cls(**{k: v for k, v in flags.items() if v is not None})

    @property
    def tokens(self) -> dict[str, str]:
        """token -> client identity; empty means authentication is off."""
        table = dict(self._file_tokens)
        table.update(self.auth_tokens)
        if self.auth_token:
            table[self.auth_token] = "default"
        return table

    def stream_frames_in_flight(self) -> int:
        """Frames of one stream segmented at once (stream_window, 0 = usable CPUs, at most 4)."""
        return self.stream_window or min(4, usable_cpus())

    def stream_inference_threads(self) -> int:
        """onnxruntime threads per stream frame: the CPUs shared by the frames in flight.

        Why: one onnxruntime thread per frame, several frames at once, gets more frames through
        than one frame at a time on all threads (500x500 on 2 cores: 2 frames in 169 ms on one
        thread each vs 98 ms per frame on two; docs/service.md)."""
        cpus = self.intra_op_threads or usable_cpus()
        return max(1, cpus // self.stream_frames_in_flight())

    @property
    def tls_enabled(self) -> bool:
        return self.tls_cert_file is not None

    @property
    def authenticated(self) -> bool:
        """Callers must prove who they are: bearer tokens, or client certificates (mTLS)."""
        return bool(self.tokens) or self.tls_client_ca_file is not None

    @property
    def insecure_remote(self) -> bool:
        """Listening beyond loopback with no client authentication (allowed only explicitly)."""
        return not self.authenticated and not (is_loopback(self.host) and
                                                (is_loopback(self.metrics_host) or not self.metrics_port))


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and 'localhost' (what only this machine can reach)."""
    import ipaddress
    name = host.strip().strip("[]")
    if name.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False  # a host name or 0.0.0.0 / :: (all interfaces)


