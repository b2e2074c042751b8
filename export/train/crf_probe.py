"""Probe: does a pixel-level fully connected CRF (pydensecrf2) on the segmenter's marginals buy
mIoU on a validation fold of training photos? (Not part of the recipe: it answers whether
boundary placement at pixel level is worth building into the ONNX graph; docs/training.md.)

The marginals are the Segmenter's own `forward_probs` at the working size (the FCN alone with
T=0, or FCN + CRF-RNN with the checkpoint's T), from cached views (export/train/crf_fit.py);
pydensecrf2 then runs on -log(marginals) and the photo's colours, on the image's pixels
(`cell` 1) or on a grid of `cell` px (area-averaged marginals and colours, Q upsampled
bilinearly). Labels are scored as `matmap eval` scores them: argmax at the working size,
nearest to the truth's size, one confusion matrix over the fold, classes present.

`python -m export.train.crf_probe --checkpoint runs/crf_val_s4w3t3/crf.pt --offset 2
    --configs "5:40:5:1:0;10:10:3:1:0"`  (configs: theta_alpha:theta_beta:w_bilateral:theta_gamma:
w_gaussian, thetas in px of the working size; prints one JSON line per config and base).
"""
from __future__ import annotations

import cv2
import numpy as np
import torch

from matmap.export.crf_reference import CrfParams, dense_crf
from matmap.export.train.crf_fit import View, fold_miou, view_marginals

_FLOOR = 1e-8  # marginals floored before the log: pydensecrf's unary is -log p


def view_probs(model, view: View, crf_iterations: int) -> np.ndarray:
    """Segmenter marginals float32 [C,H,W] of a cached view, with the CRF-RNN at `crf_iterations`."""
    original = model.crf_iterations
    model.set_crf_iterations(crf_iterations)
    try:
        return view_marginals(model, view).numpy()
    finally:
        model.set_crf_iterations(original)


def dense_refine(probs: np.ndarray, image: np.ndarray, params: CrfParams, iterations: int = 5,
                 cell: int = 1) -> np.ndarray:
    """pydensecrf2 mean-field on marginals [C,H,W] and uint8 RGB [H,W,3] -> labels uint8 [H,W].

    `cell` > 1: the CRF runs on a grid of cell x cell px (theta_alpha, theta_gamma divided by
    cell), its marginals upsampled bilinearly before the argmax."""
    if cell < 1:
        raise ValueError(f"cell must be >= 1, got {cell}")
    c, h, w = probs.shape
    if cell > 1:
        hs, ws = max(1, h // cell), max(1, w // cell)
        small = np.stack([cv2.resize(p, (ws, hs), interpolation=cv2.INTER_AREA) for p in probs])
        colours = cv2.resize(image, (ws, hs), interpolation=cv2.INTER_AREA)
        params = CrfParams(params.theta_alpha / cell, params.theta_beta, params.theta_gamma / cell,
                           params.spatial_weight, params.bilateral_weight, params.compatibility)
    else:
        small, colours = probs, image
    q = dense_crf(np.log(np.clip(small, _FLOOR, None)).astype(np.float32), np.ascontiguousarray(colours),
                  params, iterations)
    if cell > 1:
        q = np.stack([cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR) for p in q])
    return q.argmax(0).astype(np.uint8)


def parse_config(text: str) -> CrfParams:
    """'theta_alpha:theta_beta:w_bilateral:theta_gamma:w_gaussian' -> Potts CrfParams."""
    parts = [float(x) for x in text.split(":")]
    if len(parts) != 5 or min(parts[0], parts[1], parts[3]) <= 0 or min(parts[2], parts[4]) < 0:
        raise ValueError(f"config {text!r}: want theta_alpha:theta_beta:w_bilateral:theta_gamma:w_gaussian, "
                         "thetas > 0, weights >= 0")
    ta, tb, wb, tg, wg = parts
    return CrfParams(theta_alpha=ta, theta_beta=tb, theta_gamma=tg, spatial_weight=wg, bilateral_weight=wb)


def main(argv=None) -> None:
    import argparse
    import json
    from pathlib import Path

    from matmap.export.data.smdra import SmdraDataset
    from matmap.export.train.crf_fit import cache_views
    from matmap.export.train.segment import load_segmenter, validation_positions

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, type=Path, help="CRF stage checkpoint (crf.pt) fitted without the fold")
    ap.add_argument("--data", default=Path("../shared/data"), type=Path)
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--offset", type=int, default=-1, help="first fold position (-1: every // 2, the recipe's fold)")
    ap.add_argument("--configs", required=True, help="';'-separated theta_alpha:theta_beta:w_bil:theta_gamma:w_gauss")
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--cell", type=int, default=1)
    ap.add_argument("--working-size", type=int, default=500)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    model = load_segmenter(args.checkpoint)
    smdra = SmdraDataset(args.data / "smdra", "train", read_depth=False)
    fold = validation_positions(len(smdra), args.every, args.offset)
    views = cache_views(model, [(smdra[i].rgb, smdra[i].labels) for i in fold], args.working_size)
    n = model.num_classes
    for base, t in (("fcn", 0), ("fcn+crf", model.crf_iterations)):
        probs = [view_probs(model, v, t) for v in views]
        base_miou = fold_miou(views, [p.argmax(0).astype(np.uint8) for p in probs], n)
        for text in args.configs.split(";"):
            labels = [dense_refine(p, v.image, parse_config(text), args.iterations, args.cell)
                      for p, v in zip(probs, views)]
            print(json.dumps({"base": base, "photos": len(views), "config": text, "cell": args.cell,
                              "base_miou": round(100 * base_miou, 2),
                              "dense_miou": round(100 * fold_miou(views, labels, n), 2)}), flush=True)


if __name__ == "__main__":
    main()
