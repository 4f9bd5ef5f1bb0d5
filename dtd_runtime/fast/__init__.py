"""``precision="fast"``: the fast contract (an accuracy table) and the resolver that picks a configuration from it.

(Not the model contract, the ONNX metadata of :mod:`dtd_runtime.model.contract`.)

This policy sits above :mod:`dtd_runtime.backends`: it reads the table (:mod:`dtd_runtime.fast.table`),
asks the backends what this CPU runs, and builds the chosen backend
(:func:`~dtd_runtime.fast.resolve.new_fast_backend`). The backends never import it.
"""

from dtd_runtime.fast.resolve import FastChoice, contract_for, new_fast_backend, resolve_fast
from dtd_runtime.fast.table import (CONTRACT_FORMAT, CONTRACT_FORMAT_VERSION, DEFAULT_CONTRACT, DEFAULT_LIMITS,
                                    MAX_CONTRACT_BYTES, NEEDS, SHIPPED_CONTRACTS, FastContract, FastContractError,
                                    FastMode, SpeedOrder, judge, load_contract, parse_contract_table,
                                    shipped_contracts)
from dtd_runtime.model.contract import quantization_matches
from dtd_runtime.model.siblings import MODEL_FILES, int8_path

__all__ = ["CONTRACT_FORMAT", "CONTRACT_FORMAT_VERSION", "DEFAULT_CONTRACT", "DEFAULT_LIMITS", "MAX_CONTRACT_BYTES",
           "MODEL_FILES", "NEEDS", "SHIPPED_CONTRACTS", "FastChoice", "FastContract", "FastContractError", "FastMode",
           "SpeedOrder", "contract_for", "int8_path", "judge", "load_contract", "new_fast_backend",
           "parse_contract_table", "quantization_matches", "resolve_fast", "shipped_contracts"]
