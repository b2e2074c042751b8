"""Staged training (the paper's recipe): ImageNet backbone -> material patch classifier ->
FCN-32s -> FCN-16s -> FCN-8s (each initialised from the previous) -> FCN-8s + CRF-RNN end
to end. Stage modules: `classify`, `segment`; `pipeline.run_all` chains them.
"""
