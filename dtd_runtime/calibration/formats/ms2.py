"""KAIST Multi-Spectral Stereo (MS2) ``calib.npy`` -> StereoCalibration fields, read without running its pickle.

MS2 ships each sequence's calibration as ``sync_data/<seq>/calib.npy``: an ``np.save`` of a Python
dict (``K_rgbL`` 3x3, ``R_rgbR``, ``T_rgbR`` in millimetres, and the same for ``nir`` and ``thr``).
Such a file is a pickle, and ``np.load(allow_pickle=True)`` runs whatever code a crafted one names.
:func:`load_calib_npy` never does: it parses the ``.npy`` header itself, then unpickles the
payload with :class:`_NumpyOnlyUnpickler`, which admits only the globals numpy's own array and
scalar pickles use (``numpy.ndarray``, ``numpy.dtype``, ``_reconstruct`` and ``scalar`` under both
``numpy.core.multiarray``, as numpy 1 writes them, and ``numpy._core.multiarray``, as numpy 2 does),
each through a wrapper that takes only the arguments numpy writes. Any other global (``open``,
``os.system``, ``numpy.save``, a class) is refused before it is looked up, so it is never called;
the result must be a dict of str keys and numeric arrays.
"""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from dtd_runtime.calibration._checks import MAX_CALIB_BYTES, _finite_matrix, _positive
from dtd_runtime.errors import CalibrationError
from dtd_runtime.io.files import checked_path

#: the modalities of an MS2 rig: keys ``K_<m>L`` (left intrinsics) and ``T_<m>R`` (left -> right translation, mm)
MODALITIES = ("rgb", "nir", "thr")
#: values per array of a calib.npy at most (its matrices have 9 or 3; 4x4 transforms 16)
MAX_VALUES = 1024
_NPY_MAGIC = b"\x93NUMPY"
_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}

# numpy's own reconstruct functions, taken from its pickles rather than imported from a private module
# (numpy.core in numpy 1, numpy._core in numpy 2)
_RECONSTRUCT = np.zeros(0).__reduce__()[0]
_SCALAR = np.float64(0).__reduce__()[0]


class _Global:
    """What the unpickler gets for an admitted global: a stateless object (no ``__dict__``, no slots),
    so a pickle's BUILD cannot change it between loads."""

    __slots__ = ()


class _NdarrayType(_Global):
    """Stands for ``numpy.ndarray``: only :class:`_Reconstruct` accepts it, and it cannot be called
    (the real class would build an array of any size the pickle announces)."""

    __slots__ = ()


class _Reconstruct(_Global):
    """numpy's ``_reconstruct`` for the one call its ndarray pickles make: (ndarray, (0,), b'b')."""

    __slots__ = ()

    def __call__(self, subtype: object, shape: object, typecode: object) -> np.ndarray:
        if subtype is not _NDARRAY or shape != (0,) or typecode not in (b"b", "b"):
            raise pickle.UnpicklingError("_reconstruct called with other arguments than numpy's ndarray pickles use")
        return _RECONSTRUCT(np.ndarray, (0,), b"b")  # its state (shape, dtype, data) follows, checked by numpy


class _Dtype(_Global):
    """``numpy.dtype`` of a short type string, as numpy's dtype pickles give it ('f8', '<i4', 'O8')."""

    __slots__ = ()

    def __call__(self, spec: object, align: object = False, copy: object = True) -> np.dtype:
        if not isinstance(spec, str) or len(spec) > 8 or not isinstance(align, bool) or not isinstance(copy, bool):
            raise pickle.UnpicklingError(f"numpy.dtype called with {type(spec).__name__} {str(spec)[:20]!r}, "
                                         "expected a type string")
        return np.dtype(spec, align, copy)


class _Scalar(_Global):
    """numpy's ``scalar`` for numeric scalars only (an object scalar would hand back any object)."""

    __slots__ = ()

    def __call__(self, dtype: object, data: object = b"") -> np.generic:
        if not isinstance(dtype, np.dtype) or dtype.kind not in "biuf" or not isinstance(data, bytes):
            raise pickle.UnpicklingError("scalar called with other arguments than a numeric numpy scalar's pickle")
        return _SCALAR(dtype, data)


_NDARRAY = _NdarrayType()

#: (module, name) -> what the unpickler gets for it; nothing else is admitted
_ALLOWED_GLOBALS = {
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _Dtype(),
    **{(module, "_reconstruct"): _Reconstruct() for module in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(module, "scalar"): _Scalar() for module in ("numpy.core.multiarray", "numpy._core.multiarray")},
}


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """An unpickler whose only globals are :data:`_ALLOWED_GLOBALS`; no persistent ids."""

    def find_class(self, module: str, name: str) -> Any:
        try:
            return _ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(f"global '{module}.{name}' is not allowed") from None

    def persistent_load(self, pid: Any) -> Any:
        raise pickle.UnpicklingError("persistent ids are not allowed")


def _as_numeric(key: str, value: object, source: str) -> np.ndarray:
    if isinstance(value, np.generic):
        value = np.asarray(value)
    if not isinstance(value, np.ndarray) or value.dtype.kind not in "biuf":
        what = f"array of {value.dtype}" if isinstance(value, np.ndarray) else type(value).__name__
        raise CalibrationError(f"{source}: {key!r} holds {what}, expected a numeric array")
    if value.size > MAX_VALUES:
        raise CalibrationError(f"{source}: {key!r} holds {value.size} values, more than any calibration "
                               f"matrix (limit {MAX_VALUES})")
    return value


def load_calib_npy(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The dict of an MS2 ``calib.npy`` (str key -> numeric array), read without running its pickle.

    Raises :class:`CalibrationError` naming the file when it is missing, larger than
    :data:`~dtd_runtime.calibration.MAX_CALIB_BYTES`, not an ``.npy``, truncated, or holds
    anything but a dict of numeric arrays (a pickle naming any other global is refused unrun).
    """
    p = checked_path(path, "calibration", CalibrationError)
    source = str(path)
    try:
        size = p.stat().st_size
        if size > MAX_CALIB_BYTES:
            raise CalibrationError(f"{source}: {size} bytes, larger than any calibration file (limit {MAX_CALIB_BYTES})")
        data = p.read_bytes()
    except OSError as exc:
        raise CalibrationError(f"cannot read calibration {source!r}: {exc.strerror or exc}") from None
    if not data.startswith(_NPY_MAGIC):
        raise CalibrationError(f"{source}: not an .npy file (MS2 calib.npy)")
    fh = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(fh)
        reader = _HEADER_READERS.get(version)
        if reader is None:
            raise CalibrationError(f"{source}: .npy format version {version[0]}.{version[1]} is not supported "
                                   "(expected 1.0 or 2.0)")
        shape, _, dtype = reader(fh, max_header_size=10_000)
    except CalibrationError:
        raise
    except Exception as exc:  # noqa: BLE001 - numpy's header parser raises ValueError, SyntaxError, ...
        raise CalibrationError(f"{source}: unreadable .npy header ({type(exc).__name__}: {exc})") from None
    if dtype != np.dtype(object) or shape != ():
        raise CalibrationError(f"{source}: holds an array of {dtype} of shape {shape}, expected the pickled "
                               "dict of an MS2 calib.npy")
    try:
        loaded = _NumpyOnlyUnpickler(fh, encoding="ASCII").load()
    except Exception as exc:  # noqa: BLE001 - a refused global, a truncated or corrupt pickle: all refused
        raise CalibrationError(f"{source}: refused: not a complete, plain dict of numeric arrays "
                               f"({type(exc).__name__}: {exc})") from None
    if isinstance(loaded, np.ndarray) and loaded.dtype == np.dtype(object) and loaded.shape == ():
        loaded = loaded.item()  # np.save wraps the dict in a 0-d object array
    if not isinstance(loaded, dict):
        raise CalibrationError(f"{source}: holds {type(loaded).__name__}, expected the dict of an MS2 calib.npy")
    out = {}
    for key, value in loaded.items():
        if not isinstance(key, str):
            raise CalibrationError(f"{source}: key {key!r} is {type(key).__name__}, expected str keys")
        out[key] = _as_numeric(key, value, source)
    return out


def is_npy(path: Path) -> bool:
    """True when ``path`` is a file starting with the ``.npy`` magic (False when it cannot be read)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(len(_NPY_MAGIC)) == _NPY_MAGIC
    except OSError:
        return False


def read_ms2(path: str | os.PathLike, modality: str = "rgb") -> dict[str, Any]:
    """StereoCalibration fields of an MS2 ``calib.npy`` for ``modality`` (rgb, nir, thr; the images
    of ``sync_data/<seq>/<modality>/img_left|img_right`` are rectified): fx = ``K_<m>L[0, 0]``,
    baseline = ``|T_<m>R[0]| / 1000`` (the file stores millimetres), cx, cy from ``K_<m>L``, doffs 0
    (MS2 converts depth to disparity with fx * B / Z alone)."""
    if modality not in MODALITIES:
        raise CalibrationError(f"{path}: MS2 modality {modality!r}, expected one of {', '.join(MODALITIES)}")
    source = str(path)
    values = load_calib_npy(path)
    k_key, t_key = f"K_{modality}L", f"T_{modality}R"
    for key in (k_key, t_key):
        if key not in values:
            raise CalibrationError(f"{source}: no {key} (found {', '.join(sorted(values)[:12]) or 'no keys'})")
    K = _finite_matrix(k_key, values[k_key], (3, 3), source)
    T = _finite_matrix(t_key, values[t_key], (3,), source)
    fx = _positive(f"{k_key}[0, 0] (fx)", K[0, 0], source)
    if abs(T[0]) < 1.0:
        raise CalibrationError(f"{source}: {t_key}[0]={T[0]:g} gives a baseline under 1 mm; MS2 stores the "
                               "translation in millimetres (is this file in metres?)")
    if abs(T[1]) > abs(T[0]) or abs(T[2]) > abs(T[0]):
        raise CalibrationError(f"{source}: {t_key}={T.tolist()} is not a horizontal baseline; expected |T[0]| "
                               "to dominate (rectified left/right pair)")
    return dict(fx=fx, baseline=abs(float(T[0])) / 1000.0, doffs=0.0, cx=float(K[0, 2]), cy=float(K[1, 2]),
                source=source)
