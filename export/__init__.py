"""matmap export: the torch side (models, data, training, evaluation, ONNX export).

Build time only; needs the `train` extra (`pip install -e .[train]`).
"""
