"""SMDRA adapter on generated files in the real layout: masks, mapping, depth, split."""
import json

import cv2
import numpy as np
import pytest

from matmap.export.data.fakes import write_smdra
from matmap.export.data.labels import to_minc_index
from matmap.export.data.smdra import SmdraDataset, rasterise

TILE, PLASTIC = to_minc_index("floor"), to_minc_index("plastic")


def test_rasterise_floor_dish_and_sample_over_dish():
    # the dish polygon is listed after the sample and covers it: the sample must still win
    anns = [{"category": "wood", "polygons": [[10, 10, 20, 10, 20, 20, 10, 20]]},
            {"category": "plastic", "polygons": [[5, 5, 25, 5, 25, 25, 5, 25]]}]
    lab = rasterise(anns, 32, 32)
    assert lab[0, 0] == TILE and lab[31, 31] == TILE          # floor -> tile
    assert lab[7, 7] == PLASTIC                               # dish -> plastic
    assert lab[15, 15] == to_minc_index("wood")               # sample over the dish
    assert set(np.unique(lab)) == {TILE, PLASTIC, to_minc_index("wood")}


@pytest.mark.parametrize("source,minc", [("stainless_steel", "metal"), ("concrete", "stone"), ("sand", "stone"),
                                         ("grass", "foliage"), ("rubber", "other"), ("cardboard", "paper"),
                                         ("carpet", "carpet"), ("wood", "wood")])
def test_sample_classes_map_to_minc(source, minc):
    lab = rasterise([{"category": source, "polygons": [[2, 2, 12, 2, 12, 12, 2, 12]]}], 16, 16)
    assert lab[7, 7] == to_minc_index(minc)


def test_dataset_reads_rgb_labels_depth_and_holds_out_every_fifth(tmp_path):
    root = write_smdra(tmp_path / "smdra", n_images=10)
    all_ids = SmdraDataset(root, "all").ids
    hold, train = SmdraDataset(root, "holdout"), SmdraDataset(root, "train")
    assert hold.ids == [all_ids[0], all_ids[5]]
    assert set(hold.ids).isdisjoint(train.ids) and len(hold) + len(train) == 10
    s = train[0]
    assert s.rgb.shape == (96, 96, 3) and s.rgb.dtype == np.uint8
    assert s.labels.shape == (96, 96) and s.labels.dtype == np.uint8
    assert s.depth.dtype == np.uint16 and s.depth.max() == 5000
    meta = json.loads((root / "annotations.json").read_text())
    rec = next(r for r in meta["images"] if r["id"] == s.image_id)
    cat = rec["annotations"][1]["category"]
    sq = np.array(rec["annotations"][1]["polygons"][0]).reshape(-1, 2)
    cx, cy = sq.mean(0).astype(int)
    assert s.labels[cy, cx] == to_minc_index(cat)
    assert s.labels[0, 0] == TILE
    # the drawn sample colour sits where the label says the sample is
    inside = s.labels == to_minc_index(cat)
    assert inside.sum() == pytest.approx(28 * 28, rel=0.15)


def test_bad_root_and_split_raise_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="annotations.json"):
        SmdraDataset(tmp_path)
    root = write_smdra(tmp_path / "s", n_images=2)
    with pytest.raises(ValueError, match="split"):
        SmdraDataset(root, "test")


def test_real_smdra_split_sizes(shared_data):
    assert len(SmdraDataset(shared_data / "smdra", "holdout", read_depth=False)) == 31
    assert len(SmdraDataset(shared_data / "smdra", "train", read_depth=False)) == 124
