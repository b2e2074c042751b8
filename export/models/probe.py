"""A linear probe: fit only the FCN score layers on frozen ImageNet features, in seconds.

For measurements that need a segmenter with real, confident predictions (int8 agreement,
CRF agreement with FCN unaries) when no trained checkpoint is at hand. It is not the training
recipe (export/train does that); it is a quick, honest stand-in: 1x1 score layers fitted by
cross-entropy on labelled real photos (e.g. SMDRA polygons), backbone untouched.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from matmap.export.models.segmenter import Segmenter


def fit_score_layers(model: Segmenter, images: list[np.ndarray], labels: list[np.ndarray], *,
                     steps: int = 150, lr: float = 0.05, ignore_index: int = 255, seed: int = 0) -> float:
    """Fit model.head's score layers to (RGB uint8 [H,W,3], labels uint8 [H,W]) pairs of one size.

    Returns the final training pixel accuracy at the head's output stride.
    """
    if not images or len(images) != len(labels):
        raise ValueError("fit_score_layers needs equally many images and label maps (at least one)")
    torch.manual_seed(seed)
    model.eval()
    x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float()
    with torch.no_grad():
        s8, s16, s32 = model.backbone.forward_features(model.normalize(x))
    head = model.head
    params = [p for layer in (head.score32, head.score16, head.score8) if layer is not None for p in layer.parameters()]
    optimiser = torch.optim.Adam(params, lr=lr)
    target_full = torch.from_numpy(np.stack(labels)).long()
    head.train()
    for _ in range(steps):
        coarse = head(s8, s16, s32)
        target = F.interpolate(target_full[:, None].float(), size=coarse.shape[-2:], mode="nearest")[:, 0].long()
        loss = F.cross_entropy(coarse, target, ignore_index=ignore_index)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    head.eval()
    with torch.no_grad():
        coarse = head(s8, s16, s32)
        keep = target != ignore_index
        return float((coarse.argmax(1) == target)[keep].float().mean())
