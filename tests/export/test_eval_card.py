"""Model-card tables are rendered from `matmap eval` results, digit for digit."""
import json

import numpy as np

from matmap.export.evaluate import plot_confusion
from matmap.export.metrics import segmentation_metrics
from matmap.export.train.card import classification_table, main, segmentation_table


def _seg(t, cm):
    return segmentation_metrics(np.array(cm), ("tile", "wood")) | {"kind": "segmenter", "crf_iterations": t,
                                                                  "images": 3}


def test_segmentation_table_rows_and_per_class():
    table = segmentation_table({"segmenter": _seg("5", [[9, 1], [0, 10]]), "fcn": _seg("0", [[8, 2], [2, 8]])})
    assert "| segmenter | 5 | 95.00 | 95.00 |" in table
    assert "| fcn | 0 | 80.00 | 80.00 |" in table
    assert "| wood | 90.91 / 100.00 | 66.67 / 80.00 |" in table


def test_classification_table_with_patch_sizes(tmp_path, capsys):
    r = {"kind": "classifier", "dataset": "smdra", "accuracy": 0.5, "mean_acc": 0.5, "samples": 4,
         "per_class": {"wood": {"accuracy": 0.5, "samples": 4}},
         "accuracy_by_patch_size": {"56": 0.25, "356": 0.75}, "patches_by_size": {"56": 2, "356": 2}}
    table = classification_table({"classifier": r})
    assert "| classifier | smdra | 50.00 | 50.00 | 4 |" in table and "| 356 | 75.00 | 2 |" in table
    (tmp_path / "classifier").mkdir()
    (tmp_path / "classifier" / "metrics.json").write_text(json.dumps(r))
    main([str(tmp_path / "classifier")])
    assert "| 56 | 25.00 | 2 |" in capsys.readouterr().out


def test_confusion_png(tmp_path):
    cm = np.zeros((23, 23), np.int64)
    cm[19, 19], cm[19, 14], cm[14, 14] = 90, 10, 50
    path = plot_confusion(cm, [str(i) for i in range(23)], tmp_path / "c.png", title="t")
    assert path.stat().st_size > 2000


def test_real_photo_table_rows_and_per_class():
    from matmap.export.train.card import real_photo_table

    r = {"dataset": "minc2500", "split": "val", "accuracy": 0.875, "mean_acc": 0.8, "ece": 0.0312,
         "mean_confidence": 0.861, "samples": 8, "per_class": {"brick": {"accuracy": 1.0, "samples": 4},
                                                              "carpet": {"accuracy": 0.75, "samples": 4}}}
    table = real_photo_table({"segmenter_minc2500": r})
    assert "| segmenter_minc2500 | minc2500 | val | 87.50 | 80.00 | 0.0312 | 0.861 | 8 |" in table
    assert "| carpet | 75.00 (4) |" in table
