"""Network backends: the registry (:mod:`~dtd_runtime.backends.registry`), the shared base class,
onnxruntime and OpenVINO, execution providers and CPU capabilities.

    from dtd_runtime.backends import new_backend, available_backends
    net = new_backend("onnx", "dtd.onnx", threads=2)           # a NetworkBackend
    disp, valid, feature_mask = net.run(left, right)           # float RGB [0, 1] at net.input_size

A backend module is imported only when one is made. ``precision="fast"`` is a policy above this
package (:mod:`dtd_runtime.fast`); nothing here imports it.
"""

from dtd_runtime.backends.registry import (BACKENDS, NETWORK_BACKENDS, BackendInfo, available_backends, backend_info,
                                           backend_label, check_fast_providers, check_providers, new_backend,
                                           resolve_precision)
from dtd_runtime.model.file import find_model, read_model_file, user_cache_model_path

__all__ = ["BACKENDS", "NETWORK_BACKENDS", "BackendInfo", "available_backends", "backend_info", "backend_label",
           "check_fast_providers", "check_providers", "find_model", "new_backend", "read_model_file",
           "resolve_precision", "user_cache_model_path"]
