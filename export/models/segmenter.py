"""FCN-32s/16s/8s heads (Long et al. 2015) on EfficientNet-Lite0 or VGG-16, followed by CRF-RNN.

`Segmenter.forward(x float32 [N,3,H,W] RGB 0..255)` -> dict:
  `logits` [N,C,H,W]  FCN log-marginals at the input size,
  `scores` [N,C,H,W]  log-marginals after T mean-field iterations (== logits when T == 0),
  `probs`  [N,C,H,W]  softmax(scores) == exp(scores).
Marginals are computed on the coarse grid and upsampled bilinearly (probabilities, not
logits, are interpolated), so no softmax runs at full resolution; see docs/crf.md.

FCN details (and where we differ from the Caffe FCN): skips are 1x1 score convolutions at
strides 8/16/32, fused by addition after *fixed bilinear* upsampling to the skip's size (Caffe
learns 2x deconvolutions initialised bilinear and crops); new score layers start at zero so a
finer net starts equal to the coarser one it is initialised from (`init_from`), which is the
paper's staged FCN-32s -> 16s -> 8s training. (They start equal up to bilinear re-sampling:
upsampling 32 -> 16 -> 8 -> 1 is not exactly one 32 -> 1 bilinear step.)
"""
from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F

from matmap.export.models import efficientnet_lite as effnet
from matmap.export.models import vgg
from matmap.export.models.crf_rnn import CrfRnn, upsample_probs

FCN_VARIANTS = {"fcn32s": 32, "fcn16s": 16, "fcn8s": 8}
# Alignment at any input size. Coarser score maps are upsampled by exactly 2 (the stride ratio)
# and cropped to the finer map, and the grid marginals by exactly the grid stride and cropped
# to the image (`upsample_probs(..., stride=)`), so every score cell keeps its place in the
# image. (Resizing to the finer map's *size* instead, e.g. 16 -> 63 cells at 500 px, stretches
# the coarse maps and puts a wrong band along the right/bottom border: -9.4 mIoU points.)
# Inputs are padded (edge-replicated, right and bottom) to a multiple of `pad_multiple` and
# the output is cropped back. VGG-16's floor max-pools need PAD_MULTIPLE = 32 for the crops to
# cover the finer maps. EfficientNet-Lite0's stride-2 convs (k//2 padding) give ceil(H/s)
# cells at every stride, so it needs only EFFNET_PAD_MULTIPLE = 8: the inputs of its first three
# stride-2 convs stay even-sized, as in training (held-out SMDRA mIoU at 500 px: 91.49 padded
# to 504, 91.38 padded to 512, 90.95 unpadded, where the stride-4 map is 125 cells), for 1.6%
# extra pixels instead of 4.9%.
PAD_MULTIPLE = 32
EFFNET_PAD_MULTIPLE = 8
BACKBONES = ("effnet_lite0", "vgg16")
ARCHS = tuple(f"{b}_{v}" for b in BACKBONES for v in FCN_VARIANTS)
# Backbones a Segmenter can be built on directly (not through build_segmenter, the training
# recipe or checkpoints) for the backbone comparison of export/bench_backbones.py.
COMPARISON_BACKBONES = ("effnet_lite1", "effnet_lite2")
_TINY = 1e-30  # floor before log: softmax can underflow to 0 for very confident nets
UNKNOWN_LOGIT = -1e4  # added to the logits of classes the model never learned: softmax gives them 0


class OutputCalibration(nn.Module):
    """logits / temperature + (0 for known classes, UNKNOWN_LOGIT for the others).

    Fitted after training (export/train/calibrate.py) and baked into the exported graph, so
    `probs` are calibrated and a class the model never saw gets probability 0 (never a
    confident answer). Identity (temperature 1, every class known) until `set` is called.
    Works on [N,C] and [N,C,h,w] logits.

    `class_temperatures` (one per class, optional): each position's logits are divided by the
    temperature of the class it predicts (its argmax among the known classes) instead of the one
    scalar: how far to trust an answer depends on which answer it is (class-based temperature
    scaling, Frenkel & Goldberger 2021). One divisor per position keeps every argmax, so labels
    and accuracy do not change.
    """

    def __init__(self, num_classes: int):
        super().__init__()
        self.num_classes = num_classes
        self.temperature = 1.0
        self.known_classes: tuple[int, ...] | None = None   # None: all
        self.class_temperatures: tuple[float, ...] | None = None   # None: the scalar for every class
        self.register_buffer("bias", torch.zeros(num_classes), persistent=False)
        self.register_buffer("inverse_temperatures", torch.ones(num_classes), persistent=False)

    def set(self, temperature: float = 1.0, known_classes=None, class_temperatures=None) -> None:
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        bias = torch.zeros(self.num_classes)
        if known_classes is not None:
            known = sorted({int(c) for c in known_classes})
            if not known or known[0] < 0 or known[-1] >= self.num_classes:
                raise ValueError(f"known_classes must be indices in 0..{self.num_classes - 1}, got {known_classes}")
            bias.fill_(UNKNOWN_LOGIT)
            bias[known] = 0.0
            self.known_classes = tuple(known)
        else:
            self.known_classes = None
        if class_temperatures is not None:
            temps = [float(t) for t in class_temperatures]
            if len(temps) != self.num_classes or not all(t > 0 and math.isfinite(t) for t in temps):
                raise ValueError(f"class_temperatures must be {self.num_classes} finite values > 0, "
                                 f"got {class_temperatures}")
            self.class_temperatures = tuple(temps)
            self.inverse_temperatures.copy_(1.0 / torch.tensor(temps))
        else:
            self.class_temperatures = None
            self.inverse_temperatures.fill_(1.0)
        self.temperature = float(temperature)
        self.bias.copy_(bias)

    @property
    def active(self) -> bool:
        return self.temperature != 1.0 or self.known_classes is not None or self.class_temperatures is not None

    def config(self) -> dict:
        config = {"temperature": self.temperature,
                  "known_classes": None if self.known_classes is None else list(self.known_classes)}
        if self.class_temperatures is not None:
            config["class_temperatures"] = list(self.class_temperatures)
        return config

    def forward(self, logits: torch.Tensor) -> torch.Tensor:
        if not self.active:
            return logits
        shape = (1, -1) + (1,) * (logits.dim() - 2)
        bias = self.bias.view(shape)
        if self.class_temperatures is None:
            return logits * (1.0 / self.temperature) + bias
        predicted = torch.argmax(logits + bias, dim=1, keepdim=True)        # [N,1,...]
        inverse = self.inverse_temperatures[predicted]                      # [N,1,...]
        return logits * inverse + bias


def parse_arch(arch: str, backbones: tuple[str, ...] = BACKBONES) -> tuple[str, int]:
    """'effnet_lite0_fcn8s' -> ('effnet_lite0', 8); raises ValueError naming the valid archs."""
    for backbone in backbones:
        for variant, stride in FCN_VARIANTS.items():
            if arch == f"{backbone}_{variant}":
                return backbone, stride
    raise ValueError(f"arch must be one of {', '.join(ARCHS)}; got {arch!r}")


class FCNHead(nn.Module):
    """Score layers at strides 32 (always), 16 (FCN-16s, 8s) and 8 (FCN-8s)."""

    def __init__(self, num_classes: int, channels: tuple[int, int, int], output_stride: int, dropout: float):
        super().__init__()
        c8, c16, c32 = channels
        self.output_stride = output_stride
        self.dropout = nn.Dropout2d(dropout) if dropout > 0 else nn.Identity()
        self.score32 = nn.Conv2d(c32, num_classes, 1)
        self.score16 = nn.Conv2d(c16, num_classes, 1) if output_stride <= 16 else None
        self.score8 = nn.Conv2d(c8, num_classes, 1) if output_stride <= 8 else None
        for layer in (self.score16, self.score8):
            if layer is not None:  # zero: a finer head starts as its coarser parent
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)

    def forward(self, s8: torch.Tensor, s16: torch.Tensor, s32: torch.Tensor) -> torch.Tensor:
        score = self.score32(self.dropout(s32))
        if self.score16 is not None:
            score = _upsample2_to(score, s16) + self.score16(s16)
        if self.score8 is not None:
            score = _upsample2_to(score, s8) + self.score8(s8)
        return score


def _upsample2_to(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Bilinear x2 (the stride ratio, so cells stay aligned) cropped to `like`'s [h,w] <= 2x's."""
    return _upsample_crop(x, 2, like.shape[-2], like.shape[-1])


def _upsample_crop(x: torch.Tensor, factor: int, height, width) -> torch.Tensor:
    """Bilinear upsampling of x [N,K,h,w] by exactly `factor`, cropped to [N,K,height,width].

    The final reshape changes nothing but tells ORT's symbolic shape inference (int8
    pre-processing, no dimension merging) the crop's size and batch, which it cannot prove
    (ceil(H/8) <= 2 ceil(H/16); a Resize's batch becomes floor(1.0*N)); without it the
    inference fails at the next Add or Mul with a tensor of the true size."""
    up = F.interpolate(x, scale_factor=float(factor), mode="bilinear", align_corners=False)
    return up[..., :height, :width].reshape(x.shape[0], x.shape[1], height, width)


class Segmenter(nn.Module):
    def __init__(self, arch: str, num_classes: int, backbone: nn.Module, crf: CrfRnn, dropout: float = 0.2):
        super().__init__()
        self.arch = arch
        self.backbone_name, output_stride = parse_arch(arch, BACKBONES + COMPARISON_BACKBONES)
        self.num_classes = num_classes
        self.backbone = backbone
        if self.backbone_name == "effnet_lite0":
            channels = (effnet.STRIDE8_CHANNELS, effnet.STRIDE16_CHANNELS, effnet.STRIDE32_CHANNELS)
        elif self.backbone_name in COMPARISON_BACKBONES:  # Lite1/Lite2: their own skip channels
            variant = self.backbone_name.removeprefix("effnet_")
            if getattr(backbone, "variant", None) != variant:
                raise TypeError(f"{arch} needs an EfficientNetLite({variant!r}) backbone, got {type(backbone).__name__}")
            channels = backbone.skip_channels
        else:
            channels = (vgg.STRIDE8_CHANNELS, vgg.STRIDE16_CHANNELS, vgg.STRIDE32_CHANNELS)
        self.head = FCNHead(num_classes, channels, output_stride, dropout)
        self.crf = crf
        self.calibration = OutputCalibration(num_classes)
        # the calibration of the same net run without its CRF (T=0: fcn.onnx), fitted separately
        self.fcn_calibration: dict | None = None
        # see PAD_MULTIPLE; also a multiple of the CRF grid, so no grid cell is partial (`tiled`)
        base = EFFNET_PAD_MULTIPLE if self.backbone_name.startswith("effnet_") else PAD_MULTIPLE
        self.pad_multiple = math.lcm(base, crf.grid_stride)

    def config(self) -> dict:
        """Constructor arguments of build_segmenter that rebuild this net (weights aside)."""
        config = {"arch": self.arch, "num_classes": self.num_classes, "crf_iterations": self.crf.iterations,
                  "grid_stride": self.crf.grid_stride, "window": self.crf.window,
                  "spatial_radius": self.crf.spatial_radius}
        if self.calibration.active:
            config["calibration"] = self.calibration.config()
        if self.fcn_calibration:
            config["fcn_calibration"] = dict(self.fcn_calibration)
        return config

    @property
    def crf_iterations(self) -> int:
        return self.crf.iterations

    def set_crf_iterations(self, iterations: int) -> None:
        """Change T after construction (train the FCN with T=0, then fine-tune end to end with T=5)."""
        self.crf.set_iterations(iterations)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        if self.backbone_name.startswith("effnet_"):
            return effnet.normalize_rgb255(x)
        return self.backbone.normalize(x)

    def coarse_logits(self, x: torch.Tensor) -> torch.Tensor:
        """FCN scores at the head's output stride, [N,C,~H/s,~W/s]."""
        return self.head(*self.backbone.forward_features(self.normalize(x)))

    def grid_scores(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(coarse FCN logits, scores after the CRF on its grid); equal when T == 0.

        `x` must be padded to a multiple of `self.pad_multiple` (see `pad_input`)."""
        _check_image(x)
        coarse = self.coarse_logits(x)
        if self.crf.iterations == 0:
            return coarse, coarse
        # x is padded to a multiple of the grid stride: no partial grid cells
        return coarse, self.crf(x, coarse_logits=self._coarse_on_grid(coarse, x), tiled=True)

    def score_stride(self) -> int:
        """Pixels per cell of grid_scores()[1]: the CRF grid, or the head's stride when T == 0."""
        return self.crf.grid_stride if self.crf.iterations else self.head.output_stride

    def _coarse_on_grid(self, coarse: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Coarse logits upsampled by the exact stride ratio onto the CRF grid (ceil(H/s) cells),
        so they stay aligned at any size; the CRF itself resamples any other ratio by size."""
        ratio, rest = divmod(self.head.output_stride, self.crf.grid_stride)
        if ratio <= 1 or rest:
            return coarse
        s = self.crf.grid_stride
        return _upsample_crop(coarse, ratio, (x.shape[-2] + s - 1) // s, (x.shape[-1] + s - 1) // s)

    def forward_probs(self, x: torch.Tensor) -> torch.Tensor:
        """Marginals [N,C,H,W] at input size (what the ONNX export computes)."""
        padded = pad_input(x, self.pad_multiple)
        grid = self.calibration(self.grid_scores(padded)[1])
        return upsample_probs(grid, x.shape[-2:], stride=self.score_stride())

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """logits/scores are log-marginals at input size (log of the bilinearly upsampled softmax
        of the coarse FCN / CRF scores), so softmax(scores) == probs and F.cross_entropy applies."""
        size = x.shape[-2:]
        coarse, grid = self.grid_scores(pad_input(x, self.pad_multiple))
        if self.calibration.active:
            grid = self.calibration(grid)
        probs = upsample_probs(grid, size, stride=self.score_stride())
        scores = probs.clamp_min(_TINY).log()
        if grid is coarse:
            logits = scores
        else:
            logits = upsample_probs(coarse, size, stride=self.head.output_stride).clamp_min(_TINY).log()
        return {"logits": logits, "scores": scores, "probs": probs}

    # ----------------------------------------------------------------------------- staged training
    def load_backbone_from_classifier(self, classifier: nn.Module) -> None:
        """Copy the backbone of an `export.models.Classifier` (MINC patch classifier stage)."""
        source = getattr(classifier, "backbone", None)
        if self.backbone_name != "effnet_lite0" or not isinstance(source, effnet.EfficientNetLite0):
            raise TypeError(f"load_backbone_from_classifier needs an EfficientNet-Lite0 classifier and segmenter; "
                            f"got segmenter {self.arch} and {type(classifier).__name__}")
        self.backbone.load_state_dict(source.state_dict(), strict=True)

    def init_from(self, coarser: "Segmenter") -> None:
        """FCN-32s -> 16s -> 8s: copy backbone, shared score layers and CRF from a coarser net.

        Score layers the coarser net lacks keep their zero init, so the outputs start equal.
        """
        if not isinstance(coarser, Segmenter) or coarser.backbone_name != self.backbone_name:
            raise TypeError(f"init_from needs a {self.backbone_name} Segmenter, got "
                            f"{getattr(coarser, 'arch', type(coarser).__name__)}")
        if coarser.num_classes != self.num_classes:
            raise ValueError(f"init_from: num_classes differ ({coarser.num_classes} vs {self.num_classes})")
        if coarser.head.output_stride < self.head.output_stride:
            raise ValueError(f"init_from: {coarser.arch} is finer than {self.arch}")
        missing, unexpected = self.load_state_dict(coarser.state_dict(), strict=False)
        if unexpected or any(not k.startswith(("head.score16.", "head.score8.")) for k in missing):
            raise ValueError(f"init_from: unexpected state mismatch (missing {missing}, unexpected {unexpected})")


def pad_input(x: torch.Tensor, multiple: int = PAD_MULTIPLE) -> torch.Tensor:
    """[N,3,H,W] -> [N,3,H',W'] with H', W' the next multiples of `multiple` (edge replicated
    on the right and bottom; a no-op when already aligned). Traces to ONNX Shape/Mod/Pad, so
    the exported graph keeps dynamic H and W; `multiple == 1` adds no op at all."""
    if multiple == 1:
        return x
    height, width = x.shape[-2], x.shape[-1]
    pad_h = (multiple - height % multiple) % multiple
    pad_w = (multiple - width % multiple) % multiple
    return F.pad(x, (0, pad_w, 0, pad_h), mode="replicate")


def _check_image(x: torch.Tensor) -> None:
    if x.dim() != 4 or x.shape[1] != 3:
        raise ValueError(f"image must be float [N,3,H,W] RGB 0..255, got shape {tuple(x.shape)}")


class Classifier(nn.Module):
    """Material patch classifier (the paper's first stage): EfficientNet-Lite0 + global pool + linear.

    forward(x float32 [N,3,H,W] RGB 0..255) -> logits [N,C].
    """

    def __init__(self, num_classes: int, backbone: effnet.EfficientNetLite0, dropout: float = 0.2):
        super().__init__()
        self.num_classes = num_classes
        self.backbone = backbone
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.fc = nn.Linear(effnet.STRIDE32_CHANNELS, num_classes)
        self.calibration = OutputCalibration(num_classes)  # applied by the export contract, not in forward
        # test-time flip: the shipped graph averages the logits of the image and its mirror image
        # (set by the real-context recipe, kept in checkpoints, `test_time_flip` in the metadata)
        self.flip_average = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw logits [N,C] (training loss); calibrated logits: self.calibration(forward(x))."""
        _check_image(x)
        features = self.backbone.forward_features(effnet.normalize_rgb255(x))[2]
        return self.fc(self.dropout(features.mean(dim=(2, 3))))

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """The logits the exported graph uses [N,C]: forward(x), or with flip_average the mean of
        the logits of x and of x mirrored left-right (one batch of 2N, so the graph holds each
        weight once)."""
        if not self.flip_average:
            return self(x)
        z = self(torch.cat([x, x.flip(-1)], dim=0))
        return z.reshape(2, -1, z.shape[1]).mean(dim=0)
