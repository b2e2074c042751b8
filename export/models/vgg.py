"""VGG-16 (Simonyan & Zisserman 2014) as the FCN backbone of the paper, fc6/fc7 as convolutions.

Parameter names follow torchvision's `vgg16` (`features.0.weight` ... `features.28.bias`,
`classifier.0/3.*`), so a torchvision-format state dict loads from a path; nothing is
downloaded. fc6 (`classifier.0`, [4096, 25088]) becomes a 7x7 convolution and fc7
(`classifier.3`) a 1x1 convolution, as in Long et al. 2015. Differences from the Caffe FCN:
no 100-pixel input padding and crop (fc6 uses 'same' padding 3 instead, so any H,W >= 32 works
and the output aligns with the input without Crop layers), and torchvision's input
normalisation ((x/255 - mean) / std on RGB) instead of Caffe's BGR mean subtraction, because
the weights we load are torchvision's.

`forward_features(x normalised)` -> (pool3 [N,256,H/8,W/8], pool4 [N,512,H/16,W/16],
fc7 [N,4096,H/32,W/32]).
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

_CFG = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M")
_POOL3_INDEX, _POOL4_INDEX = 16, 23  # positions of the 3rd and 4th MaxPool in `features`
STRIDE8_CHANNELS, STRIDE16_CHANNELS, STRIDE32_CHANNELS = 256, 512, 4096
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class VGG16Backbone(nn.Module):
    def __init__(self, dropout: float = 0.5):
        super().__init__()
        layers: list[nn.Module] = []
        channels = 3
        for v in _CFG:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(channels, v, 3, padding=1), nn.ReLU(inplace=True)]
                channels = v
        self.features = nn.Sequential(*layers)
        self.fc6 = nn.Conv2d(512, 4096, 7, padding=3)
        self.fc7 = nn.Conv2d(4096, 4096, 1)
        self.relu = nn.ReLU(inplace=True)
        self.drop6 = nn.Dropout2d(dropout)
        self.drop7 = nn.Dropout2d(dropout)
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1) * 255.0, persistent=False)
        self.register_buffer("inv_std", 1.0 / (torch.tensor(_STD).view(1, 3, 1, 1) * 255.0), persistent=False)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """RGB 0..255 -> torchvision's ImageNet normalisation."""
        return (x - self.mean) * self.inv_std

    def forward_features(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        pool3 = pool4 = x
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i == _POOL3_INDEX:
                pool3 = x
            elif i == _POOL4_INDEX:
                pool4 = x
        x = self.drop6(self.relu(self.fc6(x)))
        x = self.drop7(self.relu(self.fc7(x)))
        return pool3, pool4, x

    def load_torchvision(self, path: str | Path) -> None:
        """Load a torchvision `vgg16` state dict (.pth) from `path`; fc6/fc7 are reshaped to convs."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"backbone_weights: no VGG-16 state dict at {path}")
        state = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
            state = state["state_dict"]
        self.load_torchvision_state(state, source=str(path))

    def load_torchvision_state(self, state: dict[str, torch.Tensor], *, source: str = "state dict") -> None:
        ours = {k: v for k, v in state.items() if k.startswith("features.")}
        try:
            ours["fc6.weight"] = state["classifier.0.weight"].reshape(4096, 512, 7, 7)
            ours["fc6.bias"] = state["classifier.0.bias"]
            ours["fc7.weight"] = state["classifier.3.weight"].reshape(4096, 4096, 1, 1)
            ours["fc7.bias"] = state["classifier.3.bias"]
        except (KeyError, RuntimeError) as exc:
            raise ValueError(f"backbone_weights: {source} is not a torchvision VGG-16 state dict ({exc})") from exc
        try:
            missing, unexpected = self.load_state_dict(ours, strict=False)
        except RuntimeError as exc:  # shape mismatch
            raise ValueError(f"backbone_weights: {source} does not match VGG-16 ({exc})") from exc
        if missing or unexpected:
            raise ValueError(f"backbone_weights: {source} does not match VGG-16 (missing {missing[:4]}, "
                             f"unexpected {unexpected[:4]})")

    def torchvision_state(self) -> dict[str, torch.Tensor]:
        """The inverse of load_torchvision_state (fc6/fc7 flattened back to Linear weights)."""
        state = {k: v for k, v in self.state_dict().items() if k.startswith("features.")}
        state["classifier.0.weight"] = self.fc6.weight.detach().reshape(4096, -1)
        state["classifier.0.bias"] = self.fc6.bias.detach()
        state["classifier.3.weight"] = self.fc7.weight.detach().reshape(4096, 4096)
        state["classifier.3.bias"] = self.fc7.bias.detach()
        return state
