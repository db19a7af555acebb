"""Detector training (torch, the `train` extra only).

Imported only by `inspector train` and training scripts, never by runtime code or tests:
the runtime uses the exported ONNX files through onnxruntime.
"""
