"""CRF-RNN (Zheng et al. 2015) as mean-field on a downsampled grid with a local bilateral window.

Why this form: the reference CRF-RNN filters with a permutohedral lattice in custom C++/CUDA,
which no ONNX runtime has. Following ConvCRF (Teichmann & Cipolla 2018) we pass messages
exactly, but only inside a (2R+1)^2 window, on a grid `grid_stride` times coarser than the
image, with standard ONNX ops only (Pad, Slice, Reshape, Mul, Add, Exp, ReduceMax/ReduceSum,
Conv, AveragePool, Resize). docs/crf.md lists every approximation against the fully connected CRF
and measures it against pydensecrf2 (export/crf_reference.py).

Model (energy conventions of Kraehenbuehl & Koltun 2011, as in pydensecrf), all on the grid:
  Q_0 = softmax(U)                                   U: FCN logits resampled to the grid
  m_s = n_s G_gamma (n_s Q)                          spatial Gaussian, separable depthwise conv
  m_b = sum_o k~_o (.) shift_o(Q)                    bilateral, k~_o(p) = n_p k_o(p) n_{p+o},
        k_o(p) = exp(-|o s|^2 / 2 alpha^2 - |I_p - I_{p+o}|^2 / 2 beta^2)
  P   = mu @ (w_s (.) m_s + w_b (.) m_b)             mu: label compatibility, init Potts 1 - I
  Q_t = softmax(U - P(Q_{t-1}))                      t = 1..T
n = (K 1)^(-1/2) is pydensecrf's default NORMALIZE_SYMMETRIC; the self pair (o = 0) is
included, as in the lattice filter. `forward` returns the grid scores U - P(Q_{T-1}) (the
logits of Q_T); `upsample_probs` turns them into marginals at image size with one Resize, so
the only full-resolution work of the whole CRF is that Resize (and the caller's ArgMax).

Shapes: `forward(image [N,3,H,W] RGB 0..255 float, coarse_logits=[N,C,h',w'] | logits=[N,C,H,W])
-> grid scores [N,C,ceil(H/s),ceil(W/s)]`.
"""
from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F

from matmap.export.models.crf_band import BandLayout

# CRF-RNN reference defaults (Caffe / crfasrnn_pytorch / crfasrnn_keras), 0..255 RGB features.
DEFAULT_THETA_ALPHA = 160.0   # bilateral kernel, position (pixels)
DEFAULT_THETA_BETA = 3.0      # bilateral kernel, colour (0..255 levels)
DEFAULT_THETA_GAMMA = 3.0     # spatial kernel, position (pixels)
DEFAULT_SPATIAL_WEIGHT = 3.0
DEFAULT_BILATERAL_WEIGHT = 5.0
_OUT_OF_IMAGE = 1.0e4         # feature value padded outside the grid: its kernel weight is exp(-huge) = 0


def manual_softmax(x: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """softmax as Exp(x - ReduceMax) / ReduceSum: ORT's Softmax over axis 1 of NCHW is ~15x slower."""
    e = torch.exp(x - x.amax(dim=dim, keepdim=True))
    return e / e.sum(dim=dim, keepdim=True)


def _shifted(padded: torch.Tensor, r: int, dy: int, dx: int) -> torch.Tensor:
    """x[p + o] for every grid cell p of a tensor zero/inf-padded by r on each side.

    Negative constant ends keep the exported Slice free of shape arithmetic (dynamic H/W)."""
    y1 = dy - r if dy < r else None
    x1 = dx - r if dx < r else None
    return padded[:, :, r + dy:y1, r + dx:x1]


def _window_shifts(x: torch.Tensor, channels: int, r: int, outside: float) -> torch.Tensor:
    """x[p + o] for every offset o of the (2r+1)^2 window (dy outer, dx inner): [N,K,h,w] -> [N,K,O,h,w].

    One grouped Conv with one-hot filters over x padded with `outside` (exact: the filters are
    0/1, so each output is one input value). `channels` (K) is static: it shapes the filters."""
    n, k, h, w = x.shape[0], channels, x.shape[2], x.shape[3]
    size = 2 * r + 1
    one_hot = torch.eye(size * size, dtype=x.dtype, device=x.device).view(size * size, 1, size, size)
    shifted = F.conv2d(F.pad(x, (r, r, r, r), value=outside), one_hot.repeat(k, 1, 1, 1), groups=k)
    return shifted.view(n, k, size * size, h, w)


def upsample_probs(grid_scores: torch.Tensor, size, *, stride: int | None = None) -> torch.Tensor:
    """Marginals at image size: bilinear upsampling of softmax(grid scores) [N,C,h,w] -> [N,C,H,W].

    Interpolating probabilities (a convex combination, so they still sum to 1) rather than
    logits keeps the full-resolution work to one Resize: the softmax runs on the small grid.
    With `stride` (pixels per grid cell) the upsampling factor is exactly `stride` and the
    result is cropped to `size` (cells stay aligned when H, W are not multiples of it);
    without, the grid is stretched to `size`.
    """
    probs = manual_softmax(grid_scores)
    if stride is None:
        return F.interpolate(probs, size=size, mode="bilinear", align_corners=False)
    up = F.interpolate(probs, scale_factor=float(stride), mode="bilinear", align_corners=False)
    return up[..., :size[0], :size[1]]


class CrfRnn(nn.Module):
    """Mean-field CRF unrolled for `iterations` steps, trainable end to end.

    Learnable: log thetas (alpha, beta, gamma), per-class spatial and bilateral kernel weights
    [C], label compatibility [C,C] (init Potts). Fixed at construction (they shape the graph):
    `grid_stride` (pixels per grid cell), `window` (odd, bilateral window in grid cells) and
    `spatial_radius` (taps each side of the separable spatial Gaussian, in grid cells).
    """

    def __init__(self, num_classes: int, iterations: int = 5, *, grid_stride: int = 8, window: int = 5,
                 spatial_radius: int = 1, theta_alpha: float = DEFAULT_THETA_ALPHA,
                 theta_beta: float = DEFAULT_THETA_BETA, theta_gamma: float = DEFAULT_THETA_GAMMA,
                 spatial_weight: float = DEFAULT_SPATIAL_WEIGHT,
                 bilateral_weight: float = DEFAULT_BILATERAL_WEIGHT):
        super().__init__()
        if spatial_radius > window // 2:
            raise ValueError(f"spatial_radius ({spatial_radius}) must fit in the window ({window})")
        if num_classes < 2:
            raise ValueError(f"num_classes must be >= 2, got {num_classes}")
        if window < 1 or window % 2 == 0:
            raise ValueError(f"window must be a positive odd number of grid cells, got {window}")
        if grid_stride < 1 or spatial_radius < 0:
            raise ValueError(f"grid_stride must be >= 1 and spatial_radius >= 0, got {grid_stride}, {spatial_radius}")
        for name, value in (("theta_alpha", theta_alpha), ("theta_beta", theta_beta), ("theta_gamma", theta_gamma)):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        self.num_classes = num_classes
        self.grid_stride = int(grid_stride)
        self.window = int(window)
        self.spatial_radius = int(spatial_radius)
        self.iterations = 0
        self.set_iterations(iterations)
        self.log_theta_alpha = nn.Parameter(torch.tensor(math.log(theta_alpha)))
        self.log_theta_beta = nn.Parameter(torch.tensor(math.log(theta_beta)))
        self.log_theta_gamma = nn.Parameter(torch.tensor(math.log(theta_gamma)))
        self.spatial_weight = nn.Parameter(torch.full((num_classes,), float(spatial_weight)))
        self.bilateral_weight = nn.Parameter(torch.full((num_classes,), float(bilateral_weight)))
        self.compatibility = nn.Parameter(1.0 - torch.eye(num_classes))  # Potts

    def set_iterations(self, iterations: int) -> None:
        if int(iterations) != iterations or iterations < 0:
            raise ValueError(f"crf iterations must be an integer >= 0, got {iterations!r}")
        self.iterations = int(iterations)

    @property
    def theta_alpha(self) -> torch.Tensor:
        return self.log_theta_alpha.exp()

    @property
    def theta_beta(self) -> torch.Tensor:
        return self.log_theta_beta.exp()

    @property
    def theta_gamma(self) -> torch.Tensor:
        return self.log_theta_gamma.exp()

    def offsets(self) -> list[tuple[int, int]]:
        r = self.window // 2
        return [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1)]

    # ----------------------------------------------------------------------------- kernels
    def grid_features(self, image: torch.Tensor, *, tiled: bool = False) -> torch.Tensor:
        """RGB 0..255 [N,3,H,W] -> mean colour per grid cell [N,3,ceil(H/s),ceil(W/s)].

        `tiled`: H and W are multiples of s, so no cell is partial and a floor-mode pool gives the
        same values; its sizes are floor(H/s), which ORT's symbolic shape inference (int8
        quantization's pre-processing) can order, unlike ceil(H/s) products in the band slices."""
        s = self.grid_stride
        if s == 1:
            return image
        if tiled:
            if not torch.jit.is_tracing() and (image.shape[-2] % s or image.shape[-1] % s):
                raise ValueError(f"tiled grid features need H, W multiples of {s}, got {tuple(image.shape[-2:])}")
            return F.avg_pool2d(image, s, s)
        return F.avg_pool2d(image, s, s, ceil_mode=True, count_include_pad=False)

    def bilateral_kernels(self, features: torch.Tensor) -> list[torch.Tensor]:
        """Symmetrically normalised bilateral kernel n_p k_o(p) n_{p+o}, one [N,1,h,w] map per offset o.

        features: grid colours [N,3,h,w] (0..255). Neighbours outside the grid get weight 0.
        Computed once per image; the iterations only multiply and add.
        """
        r = self.window // 2
        padded = F.pad(features, (r, r, r, r), value=_OUT_OF_IMAGE)
        inv_two_beta2 = 0.5 / self.theta_beta ** 2
        inv_two_alpha2 = 0.5 * self.grid_stride ** 2 / self.theta_alpha ** 2
        raw = []
        for dy, dx in self.offsets():
            if dy == 0 and dx == 0:
                raw.append(torch.ones_like(features[:, :1]))
                continue
            neighbour = _shifted(padded, r, dy, dx)
            colour = (features - neighbour).square().sum(dim=1, keepdim=True)
            raw.append(torch.exp(-(colour * inv_two_beta2 + (dy * dy + dx * dx) * inv_two_alpha2)))
        norm = torch.stack(raw, 0).sum(0).rsqrt()  # n = (K 1)^(-1/2), [N,1,h,w]
        norm_padded = F.pad(norm, (r, r, r, r))
        return [k * norm * _shifted(norm_padded, r, dy, dx)
                for (dy, dx), k in zip(self.offsets(), raw)]

    def bilateral_kernel_stack(self, features: torch.Tensor) -> torch.Tensor:
        """`bilateral_kernels` as one [N,O,h,w] tensor (offsets in `offsets()` order), computed with
        a few whole-window ops instead of ~10 small ops per offset (in ORT each node has a fixed cost)."""
        r = self.window // 2
        neighbours = _window_shifts(features, 3, r, _OUT_OF_IMAGE)             # [N,3,O,h,w]
        colour = (features.unsqueeze(2) - neighbours).square().sum(dim=1)   # [N,O,h,w]
        dist2 = torch.tensor([float(dy * dy + dx * dx) for dy, dx in self.offsets()],
                             dtype=features.dtype, device=features.device).view(1, -1, 1, 1)
        inv_two_beta2 = 0.5 / self.theta_beta ** 2
        inv_two_alpha2 = 0.5 * self.grid_stride ** 2 / self.theta_alpha ** 2
        raw = torch.exp(-(colour * inv_two_beta2 + dist2 * inv_two_alpha2))  # 1 for the self pair
        norm = raw.sum(dim=1, keepdim=True).rsqrt()                          # n = (K 1)^(-1/2)
        return raw * norm * _window_shifts(norm, 1, r, 0.0)[:, 0]

    def spatial_taps(self) -> torch.Tensor:
        """1-D Gaussian taps [2r+1] over grid cells, sigma = theta_gamma / grid_stride."""
        d = torch.arange(-self.spatial_radius, self.spatial_radius + 1, dtype=self.log_theta_gamma.dtype,
                         device=self.log_theta_gamma.device)
        return torch.exp(-0.5 * (d * self.grid_stride / self.theta_gamma) ** 2)

    def _spatial_filter(self, x: torch.Tensor, taps: torch.Tensor, channels: int) -> torch.Tensor:
        """Separable depthwise Gaussian (zero padded) over the `channels` channels of x [N,K,h,w]."""
        r = self.spatial_radius
        if r == 0:
            return x
        ky = taps.view(1, 1, -1, 1).repeat(channels, 1, 1, 1)
        kx = taps.view(1, 1, 1, -1).repeat(channels, 1, 1, 1)
        x = F.conv2d(x, ky, padding=(r, 0), groups=channels)
        return F.conv2d(x, kx, padding=(0, r), groups=channels)

    def spatial_norm(self, features: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
        return self._spatial_filter(torch.ones_like(features[:, :1]), taps, 1).rsqrt()

    def messages(self, q: torch.Tensor, kernels: list[torch.Tensor], norm_s: torch.Tensor,
                 taps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(spatial, bilateral) normalised messages [N,C,h,w] of marginals q (self pair included)."""
        r = self.window // 2
        spatial = norm_s * self._spatial_filter(q * norm_s, taps, self.num_classes)
        padded = F.pad(q, (r, r, r, r))
        bilateral = None
        for (dy, dx), k in zip(self.offsets(), kernels):
            term = k * _shifted(padded, r, dy, dx)
            bilateral = term if bilateral is None else bilateral + term
        return spatial, bilateral

    # ----------------------------------------------------------------------------- inference
    def mean_field(self, unary: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """T mean-field steps on the grid: unary logits [N,C,h,w], colours [N,3,h,w] -> logits of Q_T.

        Runs in the band layout (export/models/crf_band.py: one contiguous Slice per window
        offset in ORT); `mean_field_reference` is the same mathematics on the 2-D grid."""
        if self.iterations == 0:
            return unary
        band = BandLayout(unary.shape[-2], unary.shape[-1], self.window // 2)
        taps = self.spatial_taps()
        norm_s = band.to_band(self.spatial_norm(features, taps))       # [N,1,L], 0 in pad columns
        stacked = band.to_band(self.bilateral_kernel_stack(features))       # [N,offsets,L]
        kernels = [stacked.narrow(1, i, 1) for i in range(stacked.shape[1])]   # sliced once, not per step
        w_s = self.spatial_weight.view(1, -1, 1)
        w_b = self.bilateral_weight.view(1, -1, 1)
        compat = self.compatibility.view(self.num_classes, self.num_classes, 1)
        unary_band = band.to_band(unary)
        scores = unary_band
        for _ in range(self.iterations):
            q = manual_softmax(scores)
            spatial = self._spatial_filter((q * norm_s).reshape(q.shape[0], q.shape[1], band.height, band.row),
                                           taps, self.num_classes).reshape(q.shape) * norm_s
            padded = band.pad(q)
            bilateral = None
            for (dy, dx), k in zip(self.offsets(), kernels):
                term = k * (q if dy == 0 and dx == 0 else band.shifted(padded, dy, dx))
                bilateral = term if bilateral is None else bilateral + term
            scores = unary_band - F.conv1d(w_s * spatial + w_b * bilateral, compat)
        return band.from_band(scores)

    def mean_field_reference(self, unary: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """`mean_field` on the 2-D grid with `messages` (the form gibbs_energy uses); tests compare both."""
        if self.iterations == 0:
            return unary
        kernels = self.bilateral_kernels(features)
        taps = self.spatial_taps()
        norm_s = self.spatial_norm(features, taps)
        w_s = self.spatial_weight.view(1, -1, 1, 1)
        w_b = self.bilateral_weight.view(1, -1, 1, 1)
        compat = self.compatibility.view(self.num_classes, self.num_classes, 1, 1)
        scores = unary
        for _ in range(self.iterations):
            spatial, bilateral = self.messages(manual_softmax(scores), kernels, norm_s, taps)
            scores = unary - F.conv2d(w_s * spatial + w_b * bilateral, compat)
        return scores

    def forward(self, image: torch.Tensor, *, coarse_logits: torch.Tensor | None = None,
                logits: torch.Tensor | None = None, tiled: bool = False) -> torch.Tensor:
        """Grid scores (logits of Q_T) [N,C,ceil(H/s),ceil(W/s)] for image [N,3,H,W] (0..255) and
        either the FCN's `coarse_logits` (any resolution; bilinearly resampled to the grid) or
        full-size `logits` [N,C,H,W] (averaged over each grid cell). `tiled`: see grid_features."""
        if (coarse_logits is None) == (logits is None):
            raise ValueError("pass exactly one of coarse_logits and logits")
        unary_src = coarse_logits if logits is None else logits
        if unary_src.dim() != 4 or unary_src.shape[1] != self.num_classes:
            raise ValueError(f"logits must be [N,{self.num_classes},h,w], got {tuple(unary_src.shape)}")
        if image.dim() != 4 or image.shape[1] != 3 or image.shape[0] != unary_src.shape[0]:
            raise ValueError(f"image must be [N,3,H,W] RGB 0..255 with N={unary_src.shape[0]}, got {tuple(image.shape)}")
        if logits is not None and logits.shape[-2:] != image.shape[-2:]:
            raise ValueError(f"logits {tuple(logits.shape)} must have the image's size {tuple(image.shape[-2:])}")
        features = self.grid_features(image, tiled=tiled)
        if logits is not None:
            unary = self.grid_features(logits, tiled=tiled)
        else:
            unary = F.interpolate(coarse_logits, size=features.shape[-2:], mode="bilinear", align_corners=False)
        return self.mean_field(unary, features)

    def extra_repr(self) -> str:
        return (f"num_classes={self.num_classes}, iterations={self.iterations}, grid_stride={self.grid_stride}, "
                f"window={self.window}, spatial_radius={self.spatial_radius}")


def gibbs_energy(labels: torch.Tensor, unary_energy: torch.Tensor, features: torch.Tensor, crf: CrfRnn) -> torch.Tensor:
    """Energy E(x) = sum_i psi_u(x_i) + 1/2 sum_{i != j} mu(x_i, x_j) sum_m w_m k~_m(i, j) of a hard
    labelling under the CRF's own (windowed, grid, normalised) pairwise model.

    labels: [N,h,w] int64 on the grid; unary_energy: [N,C,h,w] (-log p); features: [N,3,h,w] grid
    colours. Returns [N]. Tests use it to check that mean-field lowers the energy it approximates.
    """
    with torch.no_grad():
        onehot = F.one_hot(labels, crf.num_classes).permute(0, 3, 1, 2).float()
        unary = (unary_energy * onehot).sum(dim=(1, 2, 3))
        kernels = crf.bilateral_kernels(features)
        taps = crf.spatial_taps()
        norm_s = crf.spatial_norm(features, taps)
        spatial, bilateral = crf.messages(onehot, kernels, norm_s, taps)
        centre = crf.offsets().index((0, 0))
        spatial = spatial - norm_s ** 2 * onehot          # drop the self pair i == j
        bilateral = bilateral - kernels[centre] * onehot
        message = (crf.spatial_weight.view(1, -1, 1, 1) * spatial
                   + crf.bilateral_weight.view(1, -1, 1, 1) * bilateral)
        pair = F.conv2d(message, crf.compatibility.view(crf.num_classes, crf.num_classes, 1, 1))
        return unary + 0.5 * (pair * onehot).sum(dim=(1, 2, 3))
