"""Server configuration: pydantic-settings with MATMAP_* environment variables, CLI on top.

Precedence (highest first): command-line flags of `matmap serve` > `MATMAP_<FIELD>`
environment variables (e.g. `MATMAP_PORT=50052`, `MATMAP_AUTH_TOKENS='{"tok": "robot-1"}'`, or MATMAP_AUTH_TOKENS_FILE=/secrets/tokens.json)
> the defaults below. `Settings.with_overrides(**flags)` applies the flags that were given
(None means "not given") on top of the environment.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Optional

from pydantic import Field, PrivateAttr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MODEL_DIR = REPO_ROOT / "deploy" / "models" / "default"


class Settings(BaseSettings):
    """Every knob of the matmap server; units in the names."""

    model_config = SettingsConfigDict(env_prefix="MATMAP_", extra="ignore", validate_default=True)
    _file_tokens: dict = PrivateAttr(default_factory=dict)

    # Network
    host: str = "0.0.0.0"
    port: int = Field(50051, ge=0, le=65535, description="gRPC port; 0 picks a free one")
    metrics_port: int = Field(9100, ge=0, le=65535, description="Prometheus HTTP port; 0 disables")
    metrics_host: str = "0.0.0.0"
    max_message_bytes: int = Field(64 * 1024 * 1024, gt=0,
                                   description="gRPC max send/receive message size (default 4 MiB is too small)")
    # Model
    model_dir: Path = DEFAULT_MODEL_DIR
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


def usable_cpus() -> int:
    """CPUs this process may really use: min(sched_getaffinity, cgroup v2/v1 CPU quota).

    onnxruntime sizes its pool from the host's cores and ignores container quotas, which
    oversubscribes a pod limited to 2 CPUs on a 64-core node.
    """
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    quota = _cgroup_quota_cpus()
    if quota is not None:
        cpus = min(cpus, max(1, math.ceil(quota)))
    return max(1, cpus)


def _cgroup_quota_cpus() -> float | None:
    try:  # cgroup v2: "max 100000" or "200000 100000"
        text = Path("/sys/fs/cgroup/cpu.max").read_text().split()
        if text and text[0] != "max":
            return int(text[0]) / int(text[1])
        return None
    except (OSError, ValueError, IndexError):
        pass
    try:  # cgroup v1
        quota = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_quota_us").read_text())
        period = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_period_us").read_text())
        return quota / period if quota > 0 and period > 0 else None
    except (OSError, ValueError):
        return None
