"""TrashNet adapter on generated photos in the real layout (portrait photos, landscape XML)."""
import zipfile

import cv2
import numpy as np
import pytest

from matmap.export.data.fakes import TRASHNET_H, TRASHNET_W, trashnet_box, write_trashnet
from matmap.export.data.labels import to_minc_index
from matmap.export.data.trashnet import TrashnetDataset, VocBox, object_mask, parse_voc, resolve_box


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_trashnet(tmp_path_factory.mktemp("tn") / "trashnet", per_class=2)


def test_labels_are_weak_and_mapped_to_minc(root):
    train, val = TrashnetDataset(root, "train"), TrashnetDataset(root, "val")
    assert len(train) == 12 and len(val) == 10          # no trash in val, as in the real split
    by_class = {it.source_class: it.label for it in train.items}
    assert by_class["cardboard"] == by_class["paper"] == to_minc_index("paper")
    assert by_class["trash"] == to_minc_index("other")
    assert by_class["glass"] == to_minc_index("glass")
    assert train.read(0).shape == (TRASHNET_H, TRASHNET_W, 3)


def test_calib_split_is_every_seventh_train_photo_and_never_trained_on(tmp_path):
    root = write_trashnet(tmp_path / "trashnet", per_class=8)
    whole, fit, calib = (TrashnetDataset(root, s) for s in ("train", "train-calib", "calib"))
    # per class, name order: position 3 of 0..7 is calib
    assert len(whole) == 48 and len(calib) == 6 and len(fit) == 42
    assert {it.path for it in fit.items}.isdisjoint({it.path for it in calib.items})
    assert {it.path for it in fit.items} | {it.path for it in calib.items} == {it.path for it in whole.items}
    assert sorted(it.source_class for it in calib.items) == sorted(["cardboard", "glass", "metal", "paper",
                                                                     "plastic", "trash"])
    assert all(it.path.parent.parent.name == "train" for it in calib.items)
    with pytest.raises(ValueError, match="split must be one of"):
        TrashnetDataset(root, "test")


def test_box_orientation_is_resolved_against_the_photo(root):
    ds = TrashnetDataset(root, "train")
    for i in range(len(ds)):
        (box,) = ds.boxes(i)
        assert (box.frame_width, box.frame_height) == (TRASHNET_H, TRASHNET_W)   # XML frame is landscape
        xyxy, orientation, iou = resolve_box(box, ds.read(i))
        assert orientation == "cw"
        assert xyxy.tolist() == list(trashnet_box(i))
        assert iou > 0.5


def test_object_mask_matches_the_drawn_object(root):
    ds = TrashnetDataset(root, "train")
    for i in range(len(ds)):
        rgb = ds.read(i)
        x0, y0, x1, y1 = trashnet_box(i)
        truth = np.zeros(rgb.shape[:2], np.uint8)
        cv2.ellipse(truth, ((x0 + x1) // 2, (y0 + y1) // 2), ((x1 - x0) // 2, (y1 - y0) // 2), 0, 0, 360, 1, -1)
        m = ds.mask(i, rgb)
        iou = (m & (truth > 0)).sum() / (m | (truth > 0)).sum()
        assert iou > 0.9, (i, iou)


def test_mask_without_box_uses_the_whole_photo():
    rgb = np.full((60, 40, 3), 245, np.uint8)
    rgb[10:30, 5:25] = (200, 30, 30)
    m = object_mask(rgb)
    assert m[20, 15] and not m[50, 35]
    assert m.sum() == pytest.approx(400, rel=0.05)   # the 7 px opening rounds the corners


def test_voc_parse_errors_name_the_field():
    with pytest.raises(ValueError, match="filename"):
        parse_voc("<annotation><size><width>1</width><height>1</height></size></annotation>")
    fname, boxes = parse_voc("<annotation><filename>a.jpg</filename><size><width>512</width><height>384</height>"
                             "</size><object><bndbox><xmin>1</xmin><ymin>2</ymin><xmax>3</xmax><ymax>4</ymax>"
                             "</bndbox></object></annotation>")
    assert fname == "a.jpg" and boxes == [VocBox(512, 384, 1, 2, 3, 4)]


def test_missing_split_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="val/"):
        TrashnetDataset(tmp_path, "val")


def test_real_trashnet_counts(shared_data):
    train = TrashnetDataset(shared_data / "trashnet", "train")
    val = TrashnetDataset(shared_data / "trashnet", "val")
    assert len(train) == 287 + 354 + 286 + 403 + 347 + 115
    assert len(val) == 46 + 65 + 56 + 83 + 61
    calib = TrashnetDataset(shared_data / "trashnet", "calib")
    assert len(calib) == 257 and len(TrashnetDataset(shared_data / "trashnet", "train-calib")) == 1792 - 257
    assert zipfile.is_zipfile(shared_data / "trashnet" / "box_annotations_voc.zip")
