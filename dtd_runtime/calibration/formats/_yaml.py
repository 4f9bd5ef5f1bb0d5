"""Helpers shared by the YAML readers (ROS camera_calibration, Kalibr camchain): private.

Every failure is one :class:`~dtd_runtime.errors.CalibrationError` naming the source and the key.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import yaml

from dtd_runtime.calibration._checks import _finite_matrix
from dtd_runtime.errors import CalibrationError

#: most numbers a YAML calibration value may hold (calibration matrices are tiny)
_MAX_VALUES = 64


def is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def numbers(key: str, value: Any, shape: tuple[int, ...] | None, source: str) -> np.ndarray:
    """A short numeric list, array or ``{rows, cols, data}`` map as float64 of ``shape``; nested lists one level."""
    if isinstance(value, Mapping):  # camera_calibration YAML: {rows, cols, data}
        rows, cols, data = value.get("rows"), value.get("cols"), value.get("data")
        if not (_is_int(rows) and _is_int(cols) and isinstance(data, list)):
            raise CalibrationError(f"{source}: {key} needs integer rows, cols and a data list")
        if rows * cols != len(data):
            raise CalibrationError(f"{source}: {key} is {rows}x{cols} but its data holds {len(data)} values")
        value = data
    if value is None:
        raise CalibrationError(f"{source}: {key} is missing")
    if isinstance(value, (list, tuple)):
        flat = value
        if value and len(value) <= _MAX_VALUES and all(isinstance(r, (list, tuple)) for r in value):
            # rows of a matrix (Kalibr T_cn_cnm1); YAML aliases may repeat a long row: count before copying
            flat = [x for row in value for x in row] if sum(map(len, value)) <= _MAX_VALUES else value
        if len(flat) > _MAX_VALUES or not all(is_number(x) for x in flat):
            raise CalibrationError(f"{source}: {key} is not a list of at most {_MAX_VALUES} numbers")
        value = flat
    else:  # a message field: numpy array, array.array, tuple
        try:
            ok = not isinstance(value, (str, bytes, Mapping)) and np.size(value) <= _MAX_VALUES
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise CalibrationError(f"{source}: {key} is not a list of at most {_MAX_VALUES} numbers")
    return _finite_matrix(key, value, shape, source)


def safe_yaml(text: str, source: str) -> Any:
    """``yaml.safe_load`` with every parser failure as one-line CalibrationError."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        first = str(exc).strip().splitlines()
        raise CalibrationError(f"{source}: malformed YAML ({first[0] if first else 'parse error'})") from None
    except (RecursionError, ValueError, TypeError, OverflowError) as exc:  # deep nesting, bad timestamps
        raise CalibrationError(f"{source}: malformed YAML ({type(exc).__name__})") from None
