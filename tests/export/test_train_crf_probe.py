"""Pixel-level dense-CRF probe (export/train/crf_probe.py): refinement, scoring, config parsing."""
import numpy as np
import pytest

pytest.importorskip("pydensecrf")
torch = pytest.importorskip("torch")

from matmap.export.crf_reference import CrfParams  # noqa: E402
from matmap.export.train.crf_fit import View  # noqa: E402
from matmap.export.train.crf_probe import dense_refine, fold_miou, parse_config, view_probs  # noqa: E402


def _edge_scene(width=64, edge=32, fcn_edge=27):
    """Two classes split by a colour edge at column `edge`; the 'FCN' marginals put their soft
    boundary at `fcn_edge` (a blurred, misplaced boundary, as bilinear upsampling gives)."""
    x = np.arange(width, dtype=np.float32)
    p1 = np.broadcast_to(1 / (1 + np.exp(-(x - fcn_edge) / 3.0)), (width, width))
    probs = np.stack([1 - p1, p1]).astype(np.float32)
    image = np.full((width, width, 3), 60, np.uint8)
    image[:, edge:] = 200
    truth = np.zeros((width, width), np.uint8)
    truth[:, edge:] = 1
    return probs, image, truth


def test_zero_weights_leave_the_argmax_unchanged():
    probs, image, _ = _edge_scene()
    params = CrfParams(theta_alpha=5, theta_beta=20, theta_gamma=1, spatial_weight=0, bilateral_weight=0)
    assert np.array_equal(dense_refine(probs, image, params), probs.argmax(0))


@pytest.mark.parametrize("cell", [1, 2])
def test_bilateral_refinement_moves_a_misplaced_boundary_onto_the_colour_edge(cell):
    probs, image, truth = _edge_scene()
    before = (probs.argmax(0) != truth).mean()
    labels = dense_refine(probs, image, parse_config("5:20:5:1:0"), iterations=5, cell=cell)
    assert labels.shape == truth.shape and labels.dtype == np.uint8
    assert before > 0.05                                   # 5 of 64 columns wrong before
    assert (labels != truth).mean() < 0.25 * before        # the edge pulls the boundary over


def test_fold_miou_scores_at_the_truths_size():
    truth = np.zeros((20, 20), np.uint8)
    truth[:, 10:] = 3
    view = View(np.zeros((10, 10, 3), np.uint8), np.zeros((23, 2, 2), np.float16), truth[::2, ::2], truth)
    assert fold_miou([view], [truth[::2, ::2].copy()], 23) == 1.0
    wrong = np.zeros((10, 10), np.uint8)  # everything class 0: class 3 IoU 0, class 0 IoU 0.5
    assert fold_miou([view], [wrong], 23) == pytest.approx(0.25)


def test_parse_config_and_its_errors():
    p = parse_config("5:40:5:1:0")
    assert (p.theta_alpha, p.theta_beta, p.bilateral_weight, p.theta_gamma, p.spatial_weight) == (5, 40, 5, 1, 0)
    assert p.compatibility is None  # Potts
    for bad in ("5:40:5:1", "0:40:5:1:0", "5:40:-1:1:0"):
        with pytest.raises(ValueError, match="config"):
            parse_config(bad)
    with pytest.raises(ValueError, match="cell"):
        dense_refine(np.ones((2, 4, 4), np.float32) / 2, np.zeros((4, 4, 3), np.uint8), p, cell=0)


def test_view_probs_runs_the_crf_at_the_asked_t_and_restores_it():
    from matmap.export.models import build_segmenter
    from matmap.export.train.crf_fit import cache_views

    torch.manual_seed(0)
    model = build_segmenter(crf_iterations=3, backbone_weights=None, grid_stride=4, window=3).eval()
    with torch.no_grad():
        model.head.score8.weight.normal_(0, 0.05)
    rng = np.random.default_rng(0)
    view = cache_views(model, [(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8), np.zeros((64, 64), np.uint8))],
                       None)[0]
    fcn, crf = view_probs(model, view, 0), view_probs(model, view, 3)
    assert model.crf_iterations == 3
    assert fcn.shape == crf.shape == (23, 64, 64)
    assert np.allclose(fcn.sum(0), 1, atol=1e-4) and not np.allclose(fcn, crf)
