"""matmap service: gRPC server, onnxruntime inference, sessions, config, metrics, CLI, client.

Never imports torch (tests/test_no_torch.py checks it).
"""
