"""Torch side of dtd-runtime: model, checkpoints, losses, training and ONNX export.

The public entry point is :func:`load_model` (:mod:`export.loading`), which returns a
:class:`LoadedModel`: the network with what is known of its weights.
"""

from __future__ import annotations

from export.config import DTDConfig
from export.loading import LoadedModel, load_model
from export.model import DTDNet

__all__ = ["DTDConfig", "DTDNet", "LoadedModel", "load_model"]
