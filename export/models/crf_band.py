"""Row-padded flat ("band") layout for the CRF's window message passing.

Why: in ONNX Runtime a Slice of a [N,C,h,w] grid tensor with short rows (w ~ 64 floats) is
copied row by row, and the exporter emits one Slice per axis (two copies per window offset).
In the band layout a grid tensor [N,K,h,w] is stored as [N,K,h*(w+r)]: each row is followed
by r zero columns. A window offset (dy, dx), |dy|, |dx| <= r, is then one contiguous range of
the zero-padded flat tensor (start S + dy*(w+r) + dx, S = r*(w+r) + r), so each shifted copy
is one memcpy per channel. r pad columns suffice: a neighbour left of column 0 falls into the
previous row's pad columns, one right of column w-1 into its own. Pad positions of a shifted
copy hold zeros or other pad values; callers multiply them by kernels that are exactly 0
wherever the neighbour p + o lies outside the grid (see CrfRnn.mean_field), so they never count.

Shapes: `to_band([N,K,h,w]) -> [N,K,h*(w+r)]`, `from_band(band)` inverts it.
Every size is traced from tensor shapes, so the exported graph keeps dynamic H and W.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


class BandLayout:
    """Geometry of the band layout for a grid of h x w cells and window radius r."""

    def __init__(self, height, width, radius: int):
        self.height = height                  # grid rows (a traced int under ONNX export)
        self.width = width                    # grid columns
        self.radius = int(radius)
        self.row = width + self.radius        # band row length, r pad columns included
        self.length = height * self.row       # band length per channel
        self.margin = self.radius * self.row + self.radius  # zeros before/after for the shifts

    def to_band(self, x: torch.Tensor) -> torch.Tensor:
        """[N,K,h,w] -> [N,K,h*(w+r)], r zero columns after each row."""
        padded = F.pad(x, (0, self.radius)) if self.radius else x
        return padded.reshape(x.shape[0], x.shape[1], -1)

    def from_band(self, band: torch.Tensor) -> torch.Tensor:
        """[N,K,h*(w+r)] -> [N,K,h,w] (drops the pad columns)."""
        grid = band.reshape(band.shape[0], band.shape[1], self.height, self.row)
        return grid[..., :self.width] if self.radius else grid

    def pad(self, band: torch.Tensor) -> torch.Tensor:
        """Zero margins so every window offset of every band position is in range."""
        return F.pad(band, (self.margin, self.margin)) if self.radius else band

    def shifted(self, padded: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
        """x[p + (dy, dx)] for every band position p, from `pad(x)` [N,K,L+2*margin] -> [N,K,L]."""
        start = self.margin + dy * self.row + dx
        return padded.narrow(2, start, self.length)
