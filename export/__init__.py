"""Torch side of dtd-runtime: model, checkpoints, losses, training and ONNX export."""
