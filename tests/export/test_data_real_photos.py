"""MINC-2500 and KTH-TIPS adapters and their training samples, on generated data in the real layouts."""
from collections import Counter

import numpy as np
import pytest

from matmap.export.data.fakes import KTH_COLOURS, MINC2500_COLOURS, write_kth_tips, write_minc2500
from matmap.export.data.image_folders import KTH_TO_MINC, KthTips, Minc2500Patches, kth_split_of, minc2500_split_of
from matmap.export.data.labels import IGNORE_INDEX, to_minc_index
from matmap.export.data.real_samples import (centre_labels, dense_segmentation_sample, minc_classification_sample,
                                      minc_segmentation_sample)


@pytest.fixture(scope="module")
def minc_root(tmp_path_factory):
    return write_minc2500(tmp_path_factory.mktemp("minc2500"), per_class=14)


@pytest.fixture(scope="module")
def kth_root(tmp_path_factory):
    return write_kth_tips(tmp_path_factory.mktemp("kth"))


def test_minc2500_split_is_fixed_by_position_in_name_order(minc_root):
    splits = {s: Minc2500Patches(minc_root, s) for s in ("train", "val", "calib", "all")}
    assert len(splits["all"]) == 4 * 14
    # positions 0 and 7 -> val, 3 and 10 -> calib, per class
    assert Counter(it.source_class for it in splits["val"].items) == {c: 2 for c in MINC2500_COLOURS}
    assert len(splits["calib"]) == 8 and len(splits["train"]) == 4 * 14 - 16
    names = {s: {it.path.name for it in ds.items} for s, ds in splits.items()}
    assert not names["train"] & names["val"] and not names["train"] & names["calib"] and not names["val"] & names["calib"]
    assert "brick_001000.jpg" in names["val"] and "brick_001021.jpg" in names["calib"]
    assert [minc2500_split_of(k) for k in range(8)] == ["val", "train", "train", "calib", "train", "train", "train", "val"]


def test_minc2500_labels_are_minc_indices_and_images_read(minc_root):
    ds = Minc2500Patches(minc_root, "val")
    assert {it.label for it in ds.items} == {to_minc_index(c) for c in MINC2500_COLOURS}
    rgb = ds.read(0)
    assert rgb.dtype == np.uint8 and rgb.shape == (64, 64, 3)
    # the centre holds the class colour (the label), the border another class's
    assert np.abs(rgb[32, 32].astype(int) - MINC2500_COLOURS[ds.items[0].source_class]).max() < 30


def test_minc2500_errors_name_the_path(tmp_path, minc_root):
    with pytest.raises(FileNotFoundError, match="not a folder"):
        Minc2500Patches(tmp_path / "absent")
    bad = tmp_path / "bad" / "images" / "marble"
    bad.mkdir(parents=True)
    with pytest.raises(ValueError, match="'marble' is not a MINC class"):
        Minc2500Patches(tmp_path / "bad")
    wrong = tmp_path / "wrong" / "images" / "brick"
    wrong.mkdir(parents=True)
    (wrong / "carpet_000001.jpg").write_bytes(b"x")
    with pytest.raises(ValueError, match="expected brick_NNNNNN.jpg"):
        Minc2500Patches(tmp_path / "wrong")
    with pytest.raises(ValueError, match="split must be one of"):
        Minc2500Patches(minc_root, "test")


def test_kth_split_by_scale_and_mapping(kth_root):
    val, calib, train = (KthTips(kth_root, s) for s in ("val", "calib", "train"))
    per_class = 9 * 2
    assert len(val) == len(KTH_COLOURS) * 2 * 2 and len(calib) == len(KTH_COLOURS) * 2
    assert len(train) == len(KTH_COLOURS) * per_class - len(val) - len(calib)
    assert all("scale_3_" in it.path.name or "scale_7_" in it.path.name for it in val.items)
    assert all("scale_5_" in it.path.name for it in calib.items)
    assert [kth_split_of(s) for s in range(1, 10)] == ["train", "train", "val", "train", "calib", "train", "val",
                                                      "train", "train"]
    for it in val.items:
        assert it.label == to_minc_index(KTH_TO_MINC[it.source_class])


def test_kth_errors(tmp_path):
    (tmp_path / "bad" / "granite").mkdir(parents=True)
    with pytest.raises(ValueError, match="no MINC mapping for class 'granite'"):
        KthTips(tmp_path / "bad")
    (tmp_path / "name" / "cotton").mkdir(parents=True)
    (tmp_path / "name" / "cotton" / "photo.jpg").write_bytes(b"x")
    with pytest.raises(ValueError, match="scale_<s>_im_<i>_col.jpg"):
        KthTips(tmp_path / "name")


def test_minc_segmentation_sample_supervises_only_the_centre_third():
    rng = np.random.default_rng(0)
    rgb = np.full((224, 224, 3), 90, np.uint8)
    for _ in range(10):
        img, labels = minc_segmentation_sample(rgb, 7, rng, crop=128)
        assert img.shape == (128, 128, 3) and labels.shape == (128, 128)
        assert set(np.unique(labels)) <= {7, IGNORE_INDEX}
        n = int((labels == 7).sum())
        side = 128 / 3  # the centre third of a patch scaled to ~crop, at scales 0.75..1.3
        assert (0.75 * side) ** 2 * 0.5 < n < (1.3 * side) ** 2 * 1.1
    lab = centre_labels(9, 2)
    assert (lab == 2).sum() == 9 and lab[3:6, 3:6].min() == 2 and lab[0, 0] == IGNORE_INDEX


def test_dense_and_classification_samples():
    rng = np.random.default_rng(1)
    rgb = np.random.default_rng(2).integers(0, 255, (200, 200, 3), np.uint8)
    img, labels = dense_segmentation_sample(rgb, 5, rng, crop=96)
    assert img.shape == (96, 96, 3) and (labels == 5).all()
    patch = minc_classification_sample(rgb, rng, size=64)
    assert patch.shape == (64, 64, 3) and patch.dtype == np.uint8
