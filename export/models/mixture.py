"""A patch classifier made of two calibrated experts and a learned domain gate.

    p(y | x) = s g(x) * p_lab(y | x) + (1 - s g(x)) * p_real(y | x)

`general` is the real-context classifier (real rooms, close-ups, lab photos: the one that keeps
what ImageNet taught); `expert` is the lab recipe's classifier (single objects on a plain
board, SMDRA's dish: more accurate there, wrong in real rooms); g(x) = sigmoid(gate(f(x))) is the
probability that x is a lab photo, a logistic regression on the general net's pooled features
f(x) [N,1280]. s = `lab_share` (0.5 by default) caps the expert's weight: on a lab photo the
answer is the equal-weight ensemble of both experts (their errors differ; on TrashNet's calib
split the ensemble beat either alone, docs/training.md v8), in a real room the general expert
alone. Each expert's probabilities carry its own fitted temperature and known-class mask, so
the mixture of two calibrated answers stays a probability (a mixture of experts, Jacobs et
al. 1991, with the gate fitted on the domain labels of training photos only).

forward(x float32 [N,3,H,W] RGB 0..255) -> log p(y | x) [N,C]: logits whose softmax is the
mixture, so the export contract (softmax(calibration(predict(x)))) writes it unchanged; this
module's own `calibration` is temperature 1 with the union of the experts' known classes.
"""
from __future__ import annotations

import torch
from torch import nn

from matmap.export.models import efficientnet_lite as effnet
from matmap.export.models.segmenter import Classifier, OutputCalibration

ARCH = "effnet_lite0_mixture_classifier"
LAB_SHARE = 0.5    # the expert's weight on a photo the gate calls lab (chosen on calib, docs/training.md v8)
LOG_FLOOR = 1e-30   # log(0) guard for classes both experts mask out (they stay ~0 after the softmax)


class MixtureClassifier(nn.Module):
    def __init__(self, general: Classifier, expert: Classifier, lab_share: float = LAB_SHARE):
        super().__init__()
        if not 0.0 < lab_share <= 1.0:
            raise ValueError(f"lab_share must be in (0, 1], got {lab_share}")
        if general.num_classes != expert.num_classes:
            raise ValueError(f"experts disagree on the classes: {general.num_classes} vs {expert.num_classes}")
        if general.flip_average or expert.flip_average:
            raise ValueError("experts with flip_average are not supported: the mixture runs each expert once")
        self.num_classes = general.num_classes
        self.lab_share = float(lab_share)
        self.general = general
        self.expert = expert
        self.gate = nn.Linear(effnet.STRIDE32_CHANNELS, 1)
        nn.init.zeros_(self.gate.weight)
        nn.init.constant_(self.gate.bias, -20.0)   # unfitted: everything goes to the general expert
        self.calibration = OutputCalibration(self.num_classes)
        self.flip_average = False
        self.arch = ARCH
        self.sync_known_classes()

    def sync_known_classes(self) -> None:
        """Own calibration: temperature 1 (each expert is calibrated), known = union of theirs."""
        known = [c.known_classes for c in (self.general.calibration, self.expert.calibration)]
        union = None if any(k is None for k in known) else sorted(set(known[0]) | set(known[1]))
        self.calibration.set(1.0, union)

    def pooled(self, x: torch.Tensor) -> torch.Tensor:
        """[N,1280]: the general expert's globally pooled stride-32 features (the gate's input)."""
        return self.general.backbone.forward_features(effnet.normalize_rgb255(x))[2].mean(dim=(2, 3))

    def gate_probability(self, x: torch.Tensor) -> torch.Tensor:
        """g(x) [N]: the probability that x is a lab photo (routes to the expert)."""
        return torch.sigmoid(self.gate(self.pooled(x))).squeeze(1)

    def parts(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(g [N], p_real [N,C], p_lab [N,C]): the gate and each expert's calibrated probabilities."""
        pooled = self.pooled(x)
        general = self.general.calibration(self.general.fc(self.general.dropout(pooled)))
        expert = self.expert.calibration(self.expert(x))
        g = torch.sigmoid(self.gate(pooled))
        return g.squeeze(1), torch.softmax(general, dim=1), torch.softmax(expert, dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        g, p_real, p_lab = self.parts(x)
        g = self.lab_share * g.unsqueeze(1)
        return torch.log((g * p_lab + (1 - g) * p_real).clamp_min(LOG_FLOOR))

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        return self(x)

    def set_gate(self, weight, bias: float) -> None:
        """Load a fitted logistic regression (weight [1280], bias) into the gate."""
        w = torch.as_tensor(weight, dtype=torch.float32).reshape(1, -1)
        if w.shape[1] != self.gate.in_features:
            raise ValueError(f"gate weight has {w.shape[1]} features, the pooled features have {self.gate.in_features}")
        with torch.no_grad():
            self.gate.weight.copy_(w)
            self.gate.bias.fill_(float(bias))

    def config(self) -> dict:
        return {"kind": "mixture", "num_classes": self.num_classes, "lab_share": self.lab_share,
                "general_calibration": self.general.calibration.config(),
                "expert_calibration": self.expert.calibration.config()}

    def export_metadata(self) -> dict[str, str]:
        """metadata_props beyond the contract's: the experts' temperatures (`mixture`)."""
        import json

        def temps(c: OutputCalibration) -> dict:
            return {"temperature": round(c.temperature, 6), "class_temperatures": c.class_temperatures is not None}

        return {"mixture": json.dumps({"gate": "logistic regression on the general expert's pooled features",
                                       "lab_share": self.lab_share, "general": temps(self.general.calibration),
                                       "expert": temps(self.expert.calibration)})}


def build_mixture(config: dict, state_dict: dict | None = None) -> MixtureClassifier:
    """Rebuild from MixtureClassifier.config() (+ its state_dict): the checkpoint's path."""
    from matmap.export.models.builders import build_classifier

    general = build_classifier(num_classes=config["num_classes"], pretrained=False)
    expert = build_classifier(num_classes=config["num_classes"], pretrained=False)
    model = MixtureClassifier(general, expert, lab_share=config.get("lab_share", LAB_SHARE))
    if state_dict is not None:
        model.load_state_dict(state_dict, strict=True)
    for part, key in ((general, "general_calibration"), (expert, "expert_calibration")):
        if config.get(key):
            part.calibration.set(**config[key])
    model.sync_known_classes()
    return model.eval()
