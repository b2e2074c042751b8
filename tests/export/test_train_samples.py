"""Training-sample helpers: patch points, the border rule, class-balanced mixing, augmentation."""
import numpy as np
import pytest

from matmap.export.data.augment import augment_segmentation, color_jitter, random_crop
from matmap.export.data.labels import IGNORE_INDEX
from matmap.export.train.samples import balanced_weights, centred_patch, mixed_weights, smdra_points


def test_points_lie_inside_their_class_and_away_from_the_border():
    labels = np.full((120, 120), 19, np.uint8)
    labels[40:80, 40:80] = 22
    pts = smdra_points(labels, np.random.default_rng(0), per_class=20)
    assert {c for _, _, c in pts} == {19, 22}
    for y, x, c in pts:
        assert labels[y, x] == c
        assert 28 <= y < 92 and 28 <= x < 92
        if c == 22:
            assert 46 <= y < 74 and 46 <= x < 74      # eroded: 6 px inside the region


def test_centred_patch_refuses_to_cross_the_border():
    img = np.arange(100 * 100 * 3, dtype=np.uint32).reshape(100, 100, 3)
    p = centred_patch(img, 50, 50, 56)
    assert p.shape == (56, 56, 3) and (p[28, 28] == img[50, 50]).all()
    assert centred_patch(img, 20, 50, 56) is None
    assert centred_patch(img, 50, 72, 56) is not None and centred_patch(img, 50, 73, 56) is None


def test_balanced_and_mixed_weights():
    labels = np.array([0, 0, 0, 1])
    w = balanced_weights(labels)
    assert w.sum() == pytest.approx(1) and w[3] == pytest.approx(0.5) and w[0] == pytest.approx(1 / 6)
    sources = np.array(["a", "a", "b", "b"])
    m = mixed_weights(np.array([0, 1, 0, 0]), sources, {"a": 0.75, "b": 0.25})
    assert m.tolist() == pytest.approx([0.375, 0.375, 0.125, 0.125])
    with pytest.raises(ValueError, match="no share"):
        mixed_weights(labels, np.array(["x"] * 4), {"a": 1.0})


def test_segmentation_augmentation_keeps_labels_aligned():
    rng = np.random.default_rng(0)
    rgb = np.zeros((100, 100, 3), np.uint8)
    labels = np.zeros((100, 100), np.uint8)
    rgb[:, 50:] = 200
    labels[:, 50:] = 1
    for _ in range(5):
        r, l = augment_segmentation(rgb, labels, rng, crop=64, scale_range=(0.7, 1.0))
        assert r.shape == (64, 64, 3) and l.shape == (64, 64)
        # jitter changes colours but bright pixels stay the labelled ones
        bright = r.mean(-1) > 100
        assert (l[bright] == 1).mean() > 0.9 and (l[~bright] == 0).mean() > 0.9  # resized edges blend


def test_crop_pads_small_images_with_ignore():
    rgb, lab = random_crop(np.ones((10, 10, 3), np.uint8), np.zeros((10, 10), np.uint8), 16,
                           np.random.default_rng(0))
    assert rgb.shape == (16, 16, 3) and (lab[10:] == IGNORE_INDEX).all()


def test_color_jitter_is_seeded():
    img = np.random.default_rng(1).integers(0, 255, (8, 8, 3), dtype=np.uint8)
    a = color_jitter(img, np.random.default_rng(5))
    b = color_jitter(img, np.random.default_rng(5))
    assert (a == b).all() and a.dtype == np.uint8


def test_segmentation_samples_exclude_a_fold_from_photos_and_heap_bank(tmp_path):
    """A validation fold (`exclude`) appears neither as a photo nor as a pasted heap sample."""
    from matmap.export.data.fakes import write_smdra, write_trashnet
    from matmap.export.data.smdra import SmdraDataset
    from matmap.export.train.samples import SegmentationSamples

    write_smdra(tmp_path / "smdra", n_images=10)
    write_trashnet(tmp_path / "trashnet", per_class=2)
    train = SmdraDataset(tmp_path / "smdra", "train", read_depth=False)
    every = SegmentationSamples.build(tmp_path, np.random.default_rng(0), crop=64, trashnet_per_class=0)
    fold = SegmentationSamples.build(tmp_path, np.random.default_rng(0), crop=64, trashnet_per_class=0,
                                     exclude=frozenset({1, 3}))
    kept = [k for k in range(len(train)) if k not in (1, 3)]
    assert len(every.smdra) == len(train) and len(fold.smdra) == len(kept)
    for (rgb, labels), k in zip(fold.smdra, kept):
        assert np.array_equal(rgb, train[k].rgb) and np.array_equal(labels, train[k].labels)
    assert len(fold.bank) == len(every.bank) - 2  # each fake photo puts one sample (its dish) in the bank
