"""MINC adapter on generated files in MINC's formats: 500x500 resize, patch border rule,
segment merge with conflicts -> ignore."""
import numpy as np
import pytest

from matmap.export.data.fakes import write_minc
from matmap.export.data.minc import (PATCH_SIZES, MincPatches, MincSegments, load_photo, merge_segments, patch_box,
                              read_patch_list, read_categories)
from matmap.mapper.classes import IGNORE_INDEX, MINC_CLASSES


def test_patch_box_centred_and_never_crossing_the_border():
    assert patch_box(0.5, 0.5, 56) == (222, 222, 278, 278)
    assert patch_box(0.5, 0.5, 356) == (72, 72, 428, 428)
    assert patch_box(0.1, 0.1, 56) == (22, 22, 78, 78)
    assert patch_box(0.1, 0.1, 156) is None                   # would start at -28
    assert patch_box(0.9, 0.5, 256) is None                   # would end at 578
    assert patch_box(0.0, 0.0, 56) is None


def test_photos_are_resized_to_500(tmp_path):
    write_minc(tmp_path, photo_size=(640, 480))
    assert load_photo(tmp_path, "p0").shape == (500, 500, 3)


def test_patches_sizes_and_labels(tmp_path):
    truth = write_minc(tmp_path)
    got = [(label, size, patch.shape) for patch, label, size in MincPatches(tmp_path)]
    brick = [(s, sh) for l, s, sh in got if l == truth["brick"]]
    assert brick == [(56, (56, 56, 3))]                        # near the corner only the smallest fits
    glass = sorted(s for l, s, _ in got if l == truth["glass"])
    assert glass == list(PATCH_SIZES)                          # the centre point: all four sizes
    wood = sorted(s for l, s, _ in got if l == truth["wood"])
    assert wood == [56]                                        # x = 0.9: 156 would cross x = 500
    centre = next(p for p, l, s in MincPatches(tmp_path) if l == truth["glass"] and s == 56)
    assert np.abs(centre.astype(int) - (0, 255, 255)).max() < 40   # the patch shows the glass square


def test_merged_segments_conflicts_become_ignore(tmp_path):
    truth = write_minc(tmp_path, photo_size=(640, 480))
    rgb, labels = MincSegments(tmp_path)[0]
    assert rgb.shape == (500, 500, 3) and labels.shape == (500, 500)
    # brick covers x < 360/640, wood x >= 280/640 of the photo: overlap 280..360 -> 218..281 at 500 px
    assert (labels[:, :215] == truth["brick"]).all()
    assert (labels[:, 285:] == truth["wood"]).all()
    assert (labels[:, 222:278] == IGNORE_INDEX).all()


def test_merge_same_material_twice_is_not_a_conflict():
    a = np.zeros((4, 4), np.uint8)
    a[:, :3] = 1
    b = np.zeros((4, 4), np.uint8)
    b[:, 1:] = 1
    lab = merge_segments([(5, a), (5, b)], size=4)
    assert (lab == 5).all()
    lab = merge_segments([(5, a)], size=4)
    assert (lab[:, 3] == IGNORE_INDEX).all()                   # unclaimed pixels are ignored too


def test_bad_lines_name_file_and_line(tmp_path):
    (tmp_path / "categories.txt").write_text("\n".join(MINC_CLASSES))
    cats = read_categories(tmp_path / "categories.txt")
    (tmp_path / "bad.txt").write_text("0,p,0.5,0.5\n3,p,1.5,0.2\n")
    with pytest.raises(ValueError, match=r"bad.txt:2"):
        read_patch_list(tmp_path / "bad.txt", cats)
    (tmp_path / "bad2.txt").write_text("99,p,0.5,0.5\n")
    with pytest.raises(ValueError, match="label 99"):
        read_patch_list(tmp_path / "bad2.txt", cats)
