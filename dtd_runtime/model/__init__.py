"""The exported model file: its ONNX metadata contract, reading it safely, its cache and its int8 siblings.

One home for what :mod:`export` writes and the runtime reads:
:mod:`~dtd_runtime.model.contract` (the ``dtd.*`` metadata keys, :func:`parse_contract`),
:mod:`~dtd_runtime.model.file` (finding and reading a model file without loading it),
:mod:`~dtd_runtime.model.cache` (the compiled-model cache) and :mod:`~dtd_runtime.model.siblings`
(the int8 files beside an fp32 export).
"""

from dtd_runtime.model.contract import (DISPARITY_UNITS, ENCODER_OUTPUTS, FAST, INPUT_NAMES, MODEL_PRECISIONS,
                                        OUTPUT_NAMES, PRECISIONS, REQUESTED_PRECISIONS, WEIGHTS, ModelContract,
                                        build_metadata, parse_contract, quantization_matches)
from dtd_runtime.model.file import find_model, model_has_tensors, model_metadata, read_model_file, user_cache_model_path
from dtd_runtime.model.siblings import MODEL_FILES, QUANTIZED_KINDS, int8_path

__all__ = ["DISPARITY_UNITS", "ENCODER_OUTPUTS", "FAST", "INPUT_NAMES", "MODEL_FILES", "MODEL_PRECISIONS",
           "OUTPUT_NAMES", "PRECISIONS", "QUANTIZED_KINDS", "REQUESTED_PRECISIONS", "WEIGHTS", "ModelContract",
           "build_metadata", "find_model", "int8_path", "model_has_tensors", "model_metadata", "parse_contract",
           "quantization_matches", "read_model_file", "user_cache_model_path"]
