"""The int8 files that live beside an fp32 export, by the ``dtd-export --quantize`` kind that writes them.

Both sides read this: ``dtd-export --quantize KIND`` writes ``int8_path(model, KIND)``, and
``precision="fast"`` (:mod:`dtd_runtime.fast`) looks for the same file beside the model.
"""

from __future__ import annotations

import os
from pathlib import Path

#: model-file kind -> the suffix its file adds to the fp32 file's stem. An int8 kind is the
#: ``dtd-export --quantize`` value that writes it: ``int8`` (onnxruntime dynamic or static QDQ),
#: ``nncf-int8`` (NNCF post-training QDQ, OpenVINO's int8 kernels)
MODEL_FILES = {"fp32": "", "int8": ".int8", "nncf-int8": ".nncf_int8"}
#: the kinds ``dtd-export --quantize`` writes
QUANTIZED_KINDS = tuple(k for k in MODEL_FILES if k != "fp32")


def int8_path(model: str | os.PathLike, kind: str = "int8") -> Path:
    """The int8 version of ``model`` beside it: ``<stem>.int8<suffix>`` (what ``dtd-export --quantize int8``
    writes) or, for ``kind="nncf-int8"``, ``<stem>.nncf_int8<suffix>``."""
    p = Path(model)
    return p.with_name(p.stem + MODEL_FILES[kind] + (p.suffix or ".onnx"))
