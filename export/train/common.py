"""Shared training plumbing: seeds, threads, run logs, resumable checkpoints, loss curves."""
from __future__ import annotations

import json
import logging
import os
import random
import time
from pathlib import Path

import numpy as np
import torch

DEFAULT_THREADS = 2  # the build machine's 2 cores are shared; never take more by default


def setup_torch(threads: int = DEFAULT_THREADS, seed: int = 0) -> np.random.Generator:
    """Set torch threads and every seed; returns the numpy Generator the data code draws from."""
    torch.set_num_threads(max(1, int(threads)))
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def get_logger(out_dir: Path, name: str = "matmap.train") -> logging.Logger:
    """Logger writing to out_dir/train_log.txt and stderr (one handler each, idempotent)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    log = logging.getLogger(name)
    log.setLevel(logging.INFO)
    path = str(out_dir / "train_log.txt")
    if not any(getattr(h, "baseFilename", None) == os.path.abspath(path) for h in log.handlers):
        fh = logging.FileHandler(path)
        fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        log.addHandler(fh)
    if not any(isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler) for h in log.handlers):
        sh = logging.StreamHandler()
        sh.setFormatter(logging.Formatter("%(asctime)s %(message)s", "%H:%M:%S"))
        log.addHandler(sh)
    log.propagate = False
    return log


def save_checkpoint(path: Path, **state) -> None:
    """Atomic torch.save (write tmp, rename) so an interrupted run never leaves a torn file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict | None:
    if not path.is_file():
        return None
    return torch.load(path, map_location="cpu", weights_only=False)


class History:
    """Per-stage loss/metric history kept in out_dir/history.json; draws loss_curves.png."""

    def __init__(self, out_dir: Path):
        self.path = out_dir / "history.json"
        self.png = out_dir / "loss_curves.png"
        self.data: dict[str, dict[str, list]] = json.loads(self.path.read_text()) if self.path.is_file() else {}

    def add(self, stage: str, key: str, value: float) -> None:
        self.data.setdefault(stage, {}).setdefault(key, []).append(float(value))

    def truncate(self, stage: str, key: str, length: int) -> None:
        """On resume, drop entries logged after the checkpoint being resumed."""
        if stage in self.data and key in self.data[stage]:
            del self.data[stage][key][length:]

    def save(self) -> None:
        self.path.write_text(json.dumps(self.data, indent=1))
        self.plot()

    def plot(self) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        stages = [s for s in self.data if self.data[s].get("loss")]
        if not stages:
            return
        fig, axes = plt.subplots(1, len(stages), figsize=(3.6 * len(stages), 3.2), squeeze=False)
        for ax, stage in zip(axes[0], stages):
            loss = np.asarray(self.data[stage]["loss"])
            ax.plot(loss, lw=0.6, alpha=0.4, label="batch")
            k = max(1, len(loss) // 20)
            if len(loss) >= k:
                ax.plot(np.arange(k - 1, len(loss)), np.convolve(loss, np.ones(k) / k, "valid"), lw=1.5,
                        label=f"mean of {k}")
            ax.set_title(stage)
            ax.set_xlabel("iteration")
            ax.set_ylabel("cross-entropy")
            ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(self.png, dpi=110)
        plt.close(fig)


def optimizer_step(opt: torch.optim.Optimizer, loss: torch.Tensor, *, running: list[float], history,
                   stage: str, bar) -> None:
    """One optimiser step on `loss`; records it in `running`, the loss history and the progress bar."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    running.append(loss.item())
    history.add(stage, "loss", running[-1])
    bar.set_postfix(loss=f"{np.mean(running[-20:]):.3f}")


def to_batch(images: list[np.ndarray]) -> torch.Tensor:
    """uint8 [H,W,3] RGB list -> float32 [N,3,H,W] 0..255 (what the models take)."""
    return torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float().contiguous()


class Timer:
    def __init__(self):
        self.t0 = time.perf_counter()

    @property
    def seconds(self) -> float:
        return time.perf_counter() - self.t0
