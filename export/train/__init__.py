"""Staged training (the paper's recipe): ImageNet backbone -> material patch classifier ->
FCN-32s -> FCN-16s -> FCN-8s (each initialised from the previous) -> CRF-RNN on the frozen
FCN-8s, then the real-context stage and calibration. Stage modules: `classify`, `segment`,
`crf_fit`, `real` (MINC-2500 / KTH-TIPS fine-tuning), `calibrate` (temperatures, known
classes), `expert` + `mixture` (the lab expert and the gated two-expert classifier);
`pipeline.run_all` chains them.
"""
