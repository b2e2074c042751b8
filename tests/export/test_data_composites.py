"""Composite heaps: every pixel labelled, pasted objects keep their labels, textures present."""
import numpy as np
import pytest

from matmap.export.data.composites import ObjectBank, make_heap, paste, texture_background
from matmap.export.data.labels import IGNORE_INDEX, to_minc_index
from matmap.export.data.textures import TEXTURES, texture_label, texture_rgb

RED, BLUE = (250, 0, 0), (0, 0, 250)


def _object(colour, label, side=40):
    rgb = np.zeros((side, side, 3), np.uint8)
    lab = np.full((side, side), IGNORE_INDEX, np.uint8)
    rgb[5:-5, 5:-5] = colour
    lab[5:-5, 5:-5] = label
    return rgb, lab


def test_texture_backgrounds_are_the_skimage_photos_with_their_classes():
    assert {TEXTURES[k] for k in TEXTURES} == {"brick", "foliage", "stone"}
    assert texture_label("grass") == to_minc_index("grass") == to_minc_index("foliage")
    rng = np.random.default_rng(0)
    rgb = texture_rgb("brick", rng)
    assert rgb.shape == (512, 512, 3) and rgb.dtype == np.uint8 and rgb.std() > 10
    bg, lab = texture_background(128, rng)
    assert bg.shape == (128, 128, 3)
    assert set(np.unique(lab)) <= {texture_label(n) for n in TEXTURES}


def test_heap_is_fully_labelled_and_objects_keep_their_labels():
    bank = ObjectBank()
    paper, glass = to_minc_index("paper"), to_minc_index("glass")
    assert bank.add(*_object(RED, paper)) and bank.add(*_object(BLUE, glass))
    rng = np.random.default_rng(3)
    seen = set()
    for _ in range(10):
        rgb, lab = make_heap(bank, rng, size=96)
        assert rgb.shape == (96, 96, 3) and lab.shape == (96, 96)
        assert (lab != IGNORE_INDEX).all()                       # a fully labelled scene
        red = (rgb == RED).all(-1)
        blue = (rgb == BLUE).all(-1)
        assert (lab[red] == paper).all() and (lab[blue] == glass).all()
        seen |= set(np.unique(lab[red | blue]).tolist())
    assert seen == {paper, glass}


def test_paste_on_real_background_keeps_background_labels():
    rng = np.random.default_rng(1)
    scene = np.zeros((64, 64, 3), np.uint8)
    labels = np.full((64, 64), to_minc_index("floor"), np.uint8)
    paste(scene, labels, _object(RED, to_minc_index("metal"), 30), rng, size_range=(0.4, 0.4))
    red = (scene == RED).all(-1)
    assert red.any() and (labels[red] == to_minc_index("metal")).all()
    assert (labels[~red & (scene.sum(-1) == 0)] == to_minc_index("floor")).all()


def test_empty_bank_is_an_error():
    with pytest.raises(ValueError, match="empty"):
        make_heap(ObjectBank(), np.random.default_rng(0), size=32)
