"""CRF stage on a frozen FCN (export/train/crf_fit.py, segment.py crf_mode="frozen")."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from matmap.export.data.fakes import write_smdra, write_trashnet  # noqa: E402
from matmap.export.train.crf_fit import (FCN_STRIDE, View, cache_views, crf_step_loss, draw_crop, fixed_unary,  # noqa: E402
                                  predict_labels, views_miou)


def _segmenter(t=5, **crf):
    from matmap.export.models import build_segmenter

    torch.manual_seed(0)
    model = build_segmenter(crf_iterations=t, backbone_weights=None, **crf).eval()
    with torch.no_grad():  # a non-zero FCN head, so the unaries differ between pixels
        for layer in (model.head.score8, model.head.score16):
            layer.weight.normal_(0, 0.05)
    return model


def _photo(rng, side=96):
    rgb = rng.integers(0, 256, (side, side, 3), dtype=np.uint8)
    labels = np.full((side, side), 19, np.uint8)
    labels[20:60, 30:70] = 22
    return rgb, labels


def test_fixed_unary_reproduces_the_models_own_forward():
    """Injecting the FCN's own coarse logits gives exactly the model's forward (pad, grid, CRF, upsample)."""
    model = _segmenter(grid_stride=4, window=5)
    rgb, labels = _photo(np.random.default_rng(0), side=100)  # not a multiple of 8: the model pads
    view = cache_views(model, [(rgb, labels)], None)[0]
    assert view.coarse.dtype == np.float16 and view.coarse.shape == (23, 13, 13)
    x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float()
    with torch.no_grad():
        reference = model.forward_probs(x)
        with fixed_unary(model, torch.from_numpy(view.coarse)[None].float()):
            injected = model.forward_probs(x)
    assert "coarse_logits" not in vars(model)  # the patch is gone after the block
    assert injected.shape == reference.shape == (1, 23, 100, 100)
    assert (injected - reference).abs().max().item() < 2e-3  # float16 cache
    assert (predict_labels(model, view) == reference[0].argmax(0).numpy()).mean() > 0.99


def test_cache_views_resizes_to_the_working_size_and_keeps_the_truth():
    model = _segmenter()
    rgb, labels = _photo(np.random.default_rng(1), side=120)
    view = cache_views(model, [(rgb, labels)], 64)[0]
    assert view.image.shape == (64, 64, 3) and view.labels.shape == (64, 64)
    assert view.truth is labels and view.coarse.shape == (23, 8, 8)
    assert set(np.unique(view.labels)) == {19, 22}


def test_draw_crop_is_aligned_to_the_fcn_cells_and_flips_everything_together():
    h = w = 96
    ys, xs = np.mgrid[0:h, 0:w]
    image = np.stack([ys, xs, np.zeros_like(ys)], -1).astype(np.uint8)
    coarse = np.stack([ys[::8, ::8], xs[::8, ::8]] + [np.zeros((12, 12))] * 21).astype(np.float16)
    labels = (xs % 7).astype(np.uint8)
    view = View(image, coarse, labels, labels)
    rng = np.random.default_rng(0)
    flips = 0
    for _ in range(40):
        img, c, lab = draw_crop(view, 64, rng)
        assert img.shape == (64, 64, 3) and c.shape == (23, 8, 8) and lab.shape == (64, 64)
        assert c.dtype == np.float32 and lab.dtype == np.int64
        flipped = img[0, 0, 1] > img[0, -1, 1]
        flips += bool(flipped)
        col = -1 if flipped else 0
        oy, ox = int(img[0, col, 0]), int(img[0, col, 1])
        assert oy % FCN_STRIDE == 0 and ox % FCN_STRIDE == 0
        assert c[0, 0, 0 if not flipped else -1] == oy and c[1, 0, 0 if not flipped else -1] == ox
        assert (lab == img[..., 1] % 7).all()  # labels follow the pixels through the flip
    assert 5 < flips < 35
    small = View(image[:40, :40], coarse[:, :5, :5], labels[:40, :40], labels[:40, :40])
    assert draw_crop(small, 64, rng)[0].shape == (32, 32, 3)  # largest multiple of 32 that fits
    with pytest.raises(ValueError, match="multiple of 32"):
        draw_crop(view, 60, rng)


def test_crf_step_trains_the_crf_and_nothing_else():
    model = _segmenter(grid_stride=4, window=3)
    rng = np.random.default_rng(2)
    views = cache_views(model, [_photo(rng, 64) for _ in range(2)], None)
    batch = [draw_crop(v, 64, rng) for v in views]
    fcn_before = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith("crf.")}
    for p in model.parameters():
        p.requires_grad_(False)
    for p in model.crf.parameters():
        p.requires_grad_(True)
    opt = torch.optim.Adam(model.crf.parameters(), lr=0.05)
    with torch.no_grad():
        before = crf_step_loss(model, batch).item()
    for _ in range(15):
        opt.zero_grad()
        crf_step_loss(model, batch).backward()
        opt.step()
    with torch.no_grad():
        after = crf_step_loss(model, batch).item()
    assert after < before
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in fcn_before.items())


def test_views_miou_switches_the_crf_off_and_restores_it():
    model = _segmenter(grid_stride=4, window=3)
    rng = np.random.default_rng(3)
    views = cache_views(model, [_photo(rng, 64) for _ in range(2)], None)
    fcn = views_miou(model, views, 0)
    assert model.crf_iterations == 5
    model.set_crf_iterations(0)
    assert views_miou(model, views) == fcn
    model.set_crf_iterations(5)
    assert 0.0 <= views_miou(model, views) <= 1.0


def test_frozen_crf_stage_keeps_the_fcn_and_saves_its_grid(tmp_path):
    """train_stage('crf') in frozen mode on generated data: FCN weights unchanged, CRF fitted,
    the stage checkpoint and final.ckpt rebuild the stride-4 CRF."""
    from matmap.export.models import load_checkpoint, save_checkpoint
    from matmap.export.train.segment import SegmenterConfig, StageSchedule, default_schedules, load_segmenter, train_stage

    data = tmp_path / "data"
    write_smdra(data / "smdra", n_images=10)
    write_trashnet(data / "trashnet", per_class=2)
    fcn = _segmenter(t=0)
    sched = default_schedules() | {"crf": StageSchedule(2, 3, 1e-3)}
    cfg = SegmenterConfig(data_root=data, out_dir=tmp_path / "run", threads=1, batch_size=2, trashnet_per_class=2,
                          crf_working_size=96, crf_crop=64, crf_heaps=2, crf_heap_size=64,
                          crf_validation_every=4, schedules=sched)
    model, ckpt, _ = train_stage("crf", cfg, fcn)
    crf0 = _segmenter(t=3, grid_stride=4, window=3, theta_beta=10.0).crf  # the recipe's CRF before fitting
    assert model.crf.grid_stride == 4 and model.crf.window == 3 and model.crf_iterations == 3
    fcn_state = fcn.state_dict()
    for k, v in model.state_dict().items():
        if k.startswith("crf."):
            continue
        assert torch.equal(v, fcn_state[k]), k
    assert not torch.allclose(model.crf.bilateral_weight, crf0.bilateral_weight)
    log = (cfg.out_dir / "train_log.txt").read_text()
    assert "2 validation views" in log and "validation mIoU FCN" in log  # 8 of 10 photos are training photos
    reloaded = load_segmenter(ckpt)
    assert (reloaded.crf.grid_stride, reloaded.crf.window, reloaded.crf_iterations) == (4, 3, 3)
    assert torch.equal(reloaded.crf.compatibility, model.crf.compatibility)
    final = save_checkpoint(tmp_path / "final.ckpt", segmenter=reloaded)
    assert load_checkpoint(final).segmenter.config() == model.config()
    again, _, _ = train_stage("crf", cfg, fcn)  # finished: skipped, same weights
    assert torch.equal(again.crf.bilateral_weight, model.crf.bilateral_weight)
    assert "already trained" in (cfg.out_dir / "train_log.txt").read_text()


def test_crf_mode_must_be_known(tmp_path):
    from matmap.export.train.segment import SegmenterConfig, train_stage

    with pytest.raises(ValueError, match="crf_mode"):
        train_stage("crf", SegmenterConfig(data_root=tmp_path, out_dir=tmp_path, crf_mode="both"), None)


def test_boundary_error_profile_puts_a_shifted_edge_next_to_the_boundary():
    """A prediction that is the truth shifted by 2 px errs only within 2 px of the boundary."""
    from matmap.export.train.crf_fit import boundary_error_profile

    truth = np.full((64, 64), 19, np.uint8)
    truth[:, 32:] = 22
    shifted = np.full((64, 64), 19, np.uint8)
    shifted[:, 34:] = 22

    class Stub:  # predict_labels needs only forward_probs
        num_classes = 23

        def forward_probs(self, x):
            return torch.nn.functional.one_hot(torch.from_numpy(shifted).long(), 23).permute(2, 0, 1)[None].float()

    view = View(np.zeros((64, 64, 3), np.uint8), np.zeros((23, 8, 8), np.float16), truth, truth)
    profile = boundary_error_profile(Stub(), [view], bins_px=(0, 2, 4))
    assert [p["from_px"] for p in profile] == [0, 2, 4]
    assert profile[0]["error_share"] + profile[1]["error_share"] == pytest.approx(1.0)
    assert profile[2]["error_share"] == 0.0 and profile[2]["error_rate"] == 0.0
    assert sum(p["pixel_share"] for p in profile) == pytest.approx(1.0)
    assert profile[0]["error_rate"] > 0.3  # 2 wrong columns among the ~4 columns nearest the edge


def test_validation_positions_pick_one_fold_of_the_training_photos():
    from matmap.export.train.segment import validation_positions

    assert validation_positions(12, 5) == [2, 7]            # the recipe's fold: from k // 2
    assert validation_positions(12, 5, 4) == [4, 9]         # a second, disjoint fold
    assert validation_positions(124, 5, 4)[-1] == 119 and len(validation_positions(124, 5)) == 25
    assert validation_positions(12, 0) == []
    with pytest.raises(ValueError, match="offset"):
        validation_positions(12, 5, 5)
