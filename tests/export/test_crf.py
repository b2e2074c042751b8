"""CRF-RNN layer: mean-field behaviour, gradients, and agreement with the fully connected CRF."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from matmap.export.crf_reference import (dense_crf, fcn_like_logits, log_softmax, mean_iou, params_from_crf_rnn,
                                  pixel_agreement, smdra_samples)
from matmap.export.models import build_segmenter
from matmap.export.models.crf_rnn import CrfRnn, gibbs_energy, manual_softmax, upsample_probs


def _three_region_image(height=48, width=64):
    """Grid-resolution colours [1,3,h,w] with three flat regions and their labels [h,w]."""
    labels = np.zeros((height, width), np.int64)
    labels[:, width // 3:] = 1
    labels[height // 2:, 2 * width // 3:] = 2
    colours = np.array([[200, 40, 40], [40, 180, 60], [50, 60, 210]], np.float32)
    image = torch.from_numpy(colours[labels]).permute(2, 0, 1)[None]
    return image, torch.from_numpy(labels)


def test_mean_field_lowers_gibbs_energy_of_noisy_labelling():
    torch.manual_seed(0)
    features, truth = _three_region_image()
    crf = CrfRnn(3, iterations=5, grid_stride=1, window=5, spatial_radius=1, theta_alpha=4.0,
                 theta_beta=20.0, theta_gamma=1.0, spatial_weight=1.0, bilateral_weight=3.0)
    unary = 1.5 * F.one_hot(truth, 3).permute(2, 0, 1)[None].float() + 1.2 * torch.randn(1, 3, *truth.shape)
    noisy = unary.argmax(1)
    assert 0.15 < (noisy[0] != truth).float().mean() < 0.5
    with torch.no_grad():
        refined = crf.mean_field(unary, features).argmax(1)
    energy = lambda labels: gibbs_energy(labels, -torch.log_softmax(unary, 1), features, crf).item()
    assert energy(refined) < energy(noisy) - 0.1 * abs(energy(noisy))
    assert (refined[0] != truth).float().mean() < 0.5 * (noisy[0] != truth).float().mean()
    # the energy is a real functional: the truth is lower than the noisy labelling too
    assert energy(truth[None]) < energy(noisy)


def _transition_width(p: np.ndarray, lo=0.1, hi=0.9) -> float:
    """Pixels over which a decreasing profile p(x) goes from hi to lo."""
    return float(np.argmax(p < lo) - np.argmax(p < hi))


def test_crf_sharpens_a_blurred_edge():
    """Sharp colour edge at x = 64, FCN-like unary blurred over ~26 px: the CRF's P(left) profile
    becomes as steep as its 8-pixel grid allows and its 0.5 crossing sits on the edge."""
    height, width, edge = 32, 128, 64
    image = torch.zeros(1, 3, height, width)
    image[:, :, :, :edge] = torch.tensor([190.0, 60.0, 40.0]).view(1, 3, 1, 1)
    image[:, :, :, edge:] = torch.tensor([40.0, 90.0, 200.0]).view(1, 3, 1, 1)
    x = torch.arange(width, dtype=torch.float32) + 0.5
    ramp = ((edge - x) / 12.0).clamp(-2, 2)  # +-2 logits, linear over 48 px
    logits = torch.stack([ramp, -ramp]).view(1, 2, 1, width).expand(1, 2, height, width).contiguous()
    crf = CrfRnn(2, iterations=5)  # the shipped geometry: 8-pixel grid, 5x5 window
    with torch.no_grad():
        before = manual_softmax(logits)[0, 0, height // 2].numpy()
        after = upsample_probs(crf(image, logits=logits), (height, width))[0, 0, height // 2].numpy()
    assert _transition_width(before) >= 24
    assert _transition_width(after) <= 0.35 * _transition_width(before)
    assert abs(int(np.argmax(after < 0.5)) - edge) <= 4
    assert after[: edge - 8].min() > 0.9 and after[edge + 8:].max() < 0.1


def test_gradients_reach_fcn_and_crf_parameters():
    torch.manual_seed(0)
    model = build_segmenter(crf_iterations=3, backbone_weights=None).train()
    torch.nn.init.normal_(model.head.score8.weight, std=0.01)
    torch.nn.init.normal_(model.head.score16.weight, std=0.01)
    out = model(torch.rand(2, 3, 64, 64) * 255)
    target = torch.randint(0, 23, (2, 64, 64))
    F.cross_entropy(out["scores"], target).backward()
    named = dict(model.named_parameters())
    for name in ("backbone._conv_stem.weight", "backbone._blocks.4._project_conv.weight", "head.score8.weight",
                 "head.score16.weight", "head.score32.weight", "crf.log_theta_alpha", "crf.log_theta_beta",
                 "crf.log_theta_gamma", "crf.spatial_weight", "crf.bilateral_weight", "crf.compatibility"):
        grad = named[name].grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0, name


def test_crf_rejects_bad_arguments():
    with pytest.raises(ValueError, match="window"):
        CrfRnn(23, window=4)
    with pytest.raises(ValueError, match="theta_beta"):
        CrfRnn(23, theta_beta=0.0)
    crf = CrfRnn(4)
    image = torch.rand(1, 3, 32, 32) * 255
    with pytest.raises(ValueError, match="exactly one"):
        crf(image)
    with pytest.raises(ValueError, match="logits must be"):
        crf(image, coarse_logits=torch.zeros(1, 5, 4, 4))
    with pytest.raises(ValueError, match="size"):
        crf(image, logits=torch.zeros(1, 4, 16, 16))


def test_reference_zero_iterations_is_softmax_and_checks_params():
    rng = np.random.default_rng(0)
    logits = rng.normal(0, 2, (5, 20, 30)).astype(np.float32)
    image = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    params = params_from_crf_rnn(CrfRnn(5))
    q = dense_crf(logits, image, params, iterations=0)
    assert np.allclose(q, np.exp(log_softmax(logits)), atol=1e-5)
    crf = CrfRnn(5)
    with torch.no_grad():
        crf.bilateral_weight[0] = 7.0
    with pytest.raises(ValueError, match="per-class"):
        params_from_crf_rnn(crf)
    with pytest.raises(ValueError, match="image"):
        dense_crf(logits, image[:10], params)


@pytest.mark.shared_data
@pytest.mark.parametrize("settings", ["crf_rnn_defaults", "densecrf_defaults"])
def test_agreement_with_fully_connected_crf_on_real_images(shared_data, settings):
    """Windowed grid CRF vs pydensecrf2 (same parameters, T=5) on real SMDRA photos with FCN-like
    unaries: >= 95% pixel agreement, and the CRF does not lose mIoU against the unary."""
    options = {} if settings == "crf_rnn_defaults" else dict(theta_alpha=80.0, theta_beta=13.0, bilateral_weight=10.0)
    crf = CrfRnn(23, 5, **options)
    params = params_from_crf_rnn(crf)
    rows = []
    for image, truth, name in itertools.islice(smdra_samples(shared_data / "smdra"), 0, 60, 20):
        coarse, full = fcn_like_logits(truth, 23, noise=2.0, seed=int(name))
        with torch.no_grad():
            ours = upsample_probs(crf(torch.from_numpy(image).permute(2, 0, 1)[None].float(),
                                      coarse_logits=torch.from_numpy(coarse)[None]), truth.shape)[0].argmax(0).numpy()
        dense = dense_crf(full, image, params, 5).argmax(0)
        unary = full.argmax(0)
        rows.append((pixel_agreement(ours, dense), mean_iou(ours, truth, 23), mean_iou(unary, truth, 23)))
    agreement, ours_miou, unary_miou = np.mean(rows, axis=0)
    assert agreement >= 0.95, rows
    assert ours_miou >= unary_miou, rows


@pytest.mark.parametrize("size", [(63, 63), (28, 37), (5, 7), (1, 9), (2, 1)])
@pytest.mark.parametrize("window,spatial_radius", [(5, 1), (3, 0), (7, 2), (1, 0)])
def test_band_mean_field_equals_grid_reference(size, window, spatial_radius):
    """The band-layout mean-field (what ONNX runs) is the 2-D grid mathematics, borders included."""
    torch.manual_seed(sum(size) + window)
    crf = CrfRnn(6, iterations=3, grid_stride=4, window=window, spatial_radius=spatial_radius, theta_alpha=20.0,
                 theta_beta=25.0, theta_gamma=6.0)
    with torch.no_grad():  # non-uniform trainable parameters, as after training
        crf.spatial_weight.uniform_(1.0, 4.0)
        crf.bilateral_weight.uniform_(2.0, 6.0)
        crf.compatibility.add_(0.3 * torch.rand(6, 6))
    unary = 3.0 * torch.randn(2, 6, *size)
    features = torch.rand(2, 3, *size) * 255
    with torch.no_grad():
        fast, reference = crf.mean_field(unary, features), crf.mean_field_reference(unary, features)
    assert fast.shape == reference.shape == unary.shape
    assert (fast - reference).abs().max() <= 1e-4
    assert (manual_softmax(fast) - manual_softmax(reference)).abs().max() <= 1e-5
    assert (fast - unary).abs().max() > 0.1  # the messages did something


def test_band_mean_field_has_the_reference_gradients():
    torch.manual_seed(1)
    crf = CrfRnn(5, iterations=2)
    unary = torch.randn(1, 5, 9, 11, requires_grad=True)
    features = torch.rand(1, 3, 9, 11) * 255
    weights = torch.randn(1, 5, 9, 11)
    grads = []
    for run in (crf.mean_field, crf.mean_field_reference):
        crf.zero_grad()
        unary.grad = None
        (run(unary, features) * weights).sum().backward()
        grads.append([unary.grad.clone()] + [p.grad.clone() for p in crf.parameters()])
    for fast, reference in zip(*grads):
        assert torch.allclose(fast, reference, rtol=1e-4, atol=1e-5)


def test_band_layout_round_trip_and_shifts():
    from matmap.export.models.crf_band import BandLayout

    x = torch.arange(2 * 3 * 4 * 5, dtype=torch.float32).view(2, 3, 4, 5)
    band = BandLayout(4, 5, 2)
    flat = band.to_band(x)
    assert flat.shape == (2, 3, 4 * 7) and torch.equal(band.from_band(flat), x)
    assert (flat.view(2, 3, 4, 7)[..., 5:] == 0).all()  # r zero columns after every row
    padded = band.pad(flat)
    reference = torch.nn.functional.pad(x, (2, 2, 2, 2))
    for dy, dx in itertools.product(range(-2, 3), repeat=2):
        shifted = band.from_band(band.shifted(padded, dy, dx))
        assert torch.equal(shifted, reference[..., 2 + dy:6 + dy, 2 + dx:7 + dx]), (dy, dx)


def test_tiled_grid_features_equal_ceil_mode_and_reject_partial_cells():
    crf = CrfRnn(3, grid_stride=8)
    image = torch.rand(2, 3, 24, 40) * 255
    assert torch.equal(crf.grid_features(image, tiled=True), crf.grid_features(image))
    assert crf.grid_features(image[..., :20, :], tiled=False).shape[-2:] == (3, 5)  # partial cells: ceil mode
    with pytest.raises(ValueError, match="multiples of 8"):
        crf.grid_features(image[..., :20, :], tiled=True)
