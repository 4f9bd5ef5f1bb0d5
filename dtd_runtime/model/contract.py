"""The model contract: what an exported DTD ONNX model carries for the runtime.

(Not the fast contract, the accuracy table of :mod:`dtd_runtime.fast`.)

``dtd-export`` writes these keys into the ONNX ``metadata_props``; the runtime
reads them back (through onnxruntime's ``custom_metadata_map``) and refuses a
model that lacks them or was written by an incompatible package version.

Graph contract (contract version 1):

* inputs ``left`` and ``right``: float32 of shape (1, 3, H, W), RGB in [0, 1];
  any input normalisation happens inside the graph;
* output ``disparity``: float32 of shape (1, 1, H, W), in pixels of the network
  input, positive, left-referenced (a left pixel at x matches the right pixel
  at x - d);
* output ``mask``: float32 of shape (1, 1, H, W), 1 where the feature-distance
  mask marks the pixel as distinctive, 0 elsewhere.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Mapping

from dtd_runtime.errors import ModelError

#: bumped whenever the graph's inputs, outputs or their meaning change
CONTRACT_VERSION = 1
#: metadata key prefix
PREFIX = "dtd."

INPUT_NAMES = ("left", "right")
OUTPUT_NAMES = ("disparity", "mask")
#: the encoder's two features (coarse, fine) where the head reads them; dtd-export names these
#: tensors so a runtime can split the graph there (OpenVINO's ``bf16-encoder``)
ENCODER_OUTPUTS = ("encoder_coarse", "encoder_fine")

#: precisions a model file holds (``dtd.precision``)
MODEL_PRECISIONS = ("fp32", "int8")
#: runtime precisions (``StereoDepth(precision=...)``, ``--precision``) -> what each means;
#: :data:`dtd_runtime.backends.BACKENDS` says which backend runs which
PRECISIONS = {
    "fp32": "the model file's own precision (fp32, or int8 for a quantized file)",
    "bf16": "OpenVINO on CPUs with native bf16 (AMX): products, attention and element-wise ops in bf16 "
            "(a static int8 file: its int8 MatMuls stay int8)",
    "bf16-encoder": "OpenVINO: the ViT encoder in bf16, the head (mask ... refinement) in fp32",
}
#: the symbolic precision that picks a backend, one of PRECISIONS and a model file per CPU (dtd_runtime.fast)
FAST = "fast"
#: precisions that resolve to a concrete configuration per machine -> what each means
SYMBOLIC_PRECISIONS = {
    FAST: "the fastest configuration this CPU runs that meets the accuracy contract (EPE at most 2% and bad-3 "
          "at most 0.5 points above fp32's; dtd_runtime.fast)",
}
#: what ``StereoDepth(precision=...)`` and ``--precision`` accept
REQUESTED_PRECISIONS = {**PRECISIONS, **SYMBOLIC_PRECISIONS}

KEY_CONTRACT_VERSION = PREFIX + "contract_version"
KEY_CONFIG = PREFIX + "config"
KEY_ZETA = PREFIX + "zeta"
KEY_INPUT_HEIGHT = PREFIX + "input_height"
KEY_INPUT_WIDTH = PREFIX + "input_width"
KEY_INPUT_LAYOUT = PREFIX + "input_layout"
KEY_DISPARITY_UNITS = PREFIX + "disparity_units"
KEY_WEIGHTS = PREFIX + "weights"
KEY_SOURCE_SHA256 = PREFIX + "source_sha256"
KEY_SOURCES = PREFIX + "sources"
KEY_PACKAGE_VERSION = PREFIX + "package_version"
KEY_EXPORT_DATE = PREFIX + "export_date"
KEY_PRECISION = PREFIX + "precision"
KEY_QUANT_DEVIATION = PREFIX + "quantization_deviation"

INPUT_LAYOUT = "NCHW float32 RGB in [0, 1]"
#: what ``dtd.weights`` may say of the head: trained, "standin" (trained by
#: benchmarks/standin/train_standin.py on a random encoder, a measuring instrument and not a model for
#: users), random, or "unknown" when the checkpoint cannot tell (the authors' flat layout); files
#: written before "unknown" existed say one of the others
WEIGHTS = ("trained", "standin", "random", "unknown")
DISPARITY_UNITS = "pixels of the network input, positive, left-referenced"

REQUIRED_KEYS = (
    KEY_CONTRACT_VERSION,
    KEY_CONFIG,
    KEY_ZETA,
    KEY_INPUT_HEIGHT,
    KEY_INPUT_WIDTH,
    KEY_INPUT_LAYOUT,
    KEY_DISPARITY_UNITS,
    KEY_WEIGHTS,
    KEY_PACKAGE_VERSION,
    KEY_PRECISION,
)


@dataclass(frozen=True)
class ModelContract:
    """What an exported model promises, parsed from its metadata."""

    contract_version: int
    config: dict[str, Any]
    zeta: float
    input_height: int
    input_width: int
    weights: str  # one of WEIGHTS
    package_version: str
    precision: str  # one of MODEL_PRECISIONS
    export_date: str = ""
    source_sha256: dict[str, str] = field(default_factory=dict)
    quantization_deviation: dict[str, Any] = field(default_factory=dict)
    #: where the encoder and head weights came from (files, sha256, checkpoint layout); {} in older files
    sources: dict[str, Any] = field(default_factory=dict)


#: largest network input side accepted from metadata, px
MAX_INPUT_SIDE = 16384
#: longest metadata JSON value parsed, characters
MAX_JSON_CHARS = 1_000_000


def _major(version: str) -> str:
    return version.split(".")[0]


def _short(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, so an error stays one short line."""
    try:
        text = repr(value)
    except ValueError:  # an int too long to print
        return f"<{type(value).__name__} too long to print>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _int_value(value: Any, key: str, source: str) -> int:
    """A metadata integer: an int or a string of at most 18 decimal digits."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) < 10 ** 18:
        return value
    if isinstance(value, str) and len(value.strip()) <= 18 and value.isascii():
        try:
            return int(value)
        except ValueError:
            pass
    raise ModelError(f"{source}: {key}={_short(value)} is not an integer")


def _float_value(value: Any, key: str, source: str) -> float:
    """A metadata number: an int, a float or a numeric string; non-finite values are returned as such."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) or \
            isinstance(value, str) and len(value) <= 64 and value.isascii():
        try:
            return float(value)
        except (ValueError, OverflowError):
            pass
    raise ModelError(f"{source}: {key}={_short(value)} is not a number")


def build_metadata(
    *,
    config: Mapping[str, Any],
    zeta: float,
    input_height: int,
    input_width: int,
    weights: str,
    package_version: str,
    precision: str,
    export_date: str,
    source_sha256: Mapping[str, str] | None = None,
    quantization_deviation: Mapping[str, Any] | None = None,
    sources: Mapping[str, Any] | None = None,
) -> dict[str, str]:
    """Return the metadata_props dict (all values strings) for an exported model."""
    meta = {
        KEY_CONTRACT_VERSION: str(CONTRACT_VERSION),
        KEY_CONFIG: json.dumps(dict(config), sort_keys=True),
        KEY_ZETA: repr(float(zeta)),
        KEY_INPUT_HEIGHT: str(int(input_height)),
        KEY_INPUT_WIDTH: str(int(input_width)),
        KEY_INPUT_LAYOUT: INPUT_LAYOUT,
        KEY_DISPARITY_UNITS: DISPARITY_UNITS,
        KEY_WEIGHTS: weights,
        KEY_PACKAGE_VERSION: package_version,
        KEY_EXPORT_DATE: export_date,
        KEY_PRECISION: precision,
        KEY_SOURCE_SHA256: json.dumps(dict(source_sha256 or {}), sort_keys=True),
    }
    if quantization_deviation is not None:
        meta[KEY_QUANT_DEVIATION] = json.dumps(dict(quantization_deviation), sort_keys=True)
    if sources:
        meta[KEY_SOURCES] = json.dumps(dict(sources), sort_keys=True)
    return meta


def parse_contract(meta: Mapping[str, str], *, source: str = "model",
                   runtime_version: str | None = None) -> ModelContract:
    """Parse and validate metadata_props; raise :class:`ModelError` naming what is wrong.

    ``runtime_version`` defaults to this package's version; a model exported by
    a different major version is refused with both versions named.
    """
    if runtime_version is None:
        from dtd_runtime._version import __version__ as runtime_version
    if not isinstance(meta, Mapping):
        raise ModelError(f"{source}: metadata must be a mapping, got {type(meta).__name__}")
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise ModelError(
            f"{source}: not a DTD model export (metadata lacks {', '.join(missing[:4])}"
            f"{'...' if len(missing) > 4 else ''}); export it with dtd-export"
        )
    version = _int_value(meta[KEY_CONTRACT_VERSION], KEY_CONTRACT_VERSION, source)
    if version != CONTRACT_VERSION:
        raise ModelError(
            f"{source}: contract version {version} is not supported (this runtime reads version {CONTRACT_VERSION})"
        )
    pkg = meta[KEY_PACKAGE_VERSION]
    if not isinstance(pkg, str) or not pkg.strip() or len(pkg) > 64:
        raise ModelError(f"{source}: {KEY_PACKAGE_VERSION}={_short(pkg)} is not a version string")
    if _major(pkg) != _major(str(runtime_version)):
        raise ModelError(
            f"{source}: exported by dtd-runtime {_short(pkg)[1:-1]}, incompatible with this runtime "
            f"{_short(runtime_version)[1:-1]} (major versions differ); re-export the model"
        )
    if not (isinstance(meta[KEY_DISPARITY_UNITS], str) and meta[KEY_DISPARITY_UNITS] == DISPARITY_UNITS):
        raise ModelError(f"{source}: disparity units {_short(meta[KEY_DISPARITY_UNITS])}, expected {DISPARITY_UNITS!r}")
    if not (isinstance(meta[KEY_INPUT_LAYOUT], str) and meta[KEY_INPUT_LAYOUT] == INPUT_LAYOUT):
        raise ModelError(f"{source}: input layout {_short(meta[KEY_INPUT_LAYOUT])}, expected {INPUT_LAYOUT!r}")

    def _json(key: str, default: Any) -> Any:
        raw = meta.get(key)
        if raw is None:
            return default
        if not isinstance(raw, (str, bytes, bytearray)) or len(raw) > MAX_JSON_CHARS:
            raise ModelError(f"{source}: {key} must be a JSON string of at most {MAX_JSON_CHARS} characters")
        try:
            value = json.loads(raw)
        except (ValueError, RecursionError):  # JSONDecodeError, bad UTF-8, or nesting too deep
            raise ModelError(f"{source}: {key} is not valid JSON") from None
        if not isinstance(value, dict):
            raise ModelError(f"{source}: {key} must be a JSON object, got {type(value).__name__}")
        return value

    height = _int_value(meta[KEY_INPUT_HEIGHT], KEY_INPUT_HEIGHT, source)
    width = _int_value(meta[KEY_INPUT_WIDTH], KEY_INPUT_WIDTH, source)
    zeta = _float_value(meta[KEY_ZETA], KEY_ZETA, source)
    if not (0 < height <= MAX_INPUT_SIDE and 0 < width <= MAX_INPUT_SIDE):
        raise ModelError(f"{source}: input size {height}x{width} must be in [1, {MAX_INPUT_SIDE}] per side")
    if not (0.0 <= zeta <= 2.0):
        raise ModelError(f"{source}: zeta={zeta} outside [0, 2] (distance of unit vectors)")
    weights = meta[KEY_WEIGHTS]
    if not isinstance(weights, str) or weights not in WEIGHTS:
        raise ModelError(f"{source}: weights={_short(weights)}, expected {' or '.join(map(repr, WEIGHTS))}")
    precision = meta[KEY_PRECISION]
    if not isinstance(precision, str) or precision not in MODEL_PRECISIONS:
        raise ModelError(f"{source}: precision={_short(precision)}, expected {' or '.join(map(repr, MODEL_PRECISIONS))}")
    export_date = meta.get(KEY_EXPORT_DATE, "")
    return ModelContract(
        contract_version=version,
        config=_json(KEY_CONFIG, {}),
        zeta=zeta,
        input_height=height,
        input_width=width,
        weights=weights,
        package_version=pkg,
        precision=precision,
        export_date=export_date[:64] if isinstance(export_date, str) else _short(export_date),
        source_sha256={str(k): str(v) for k, v in _json(KEY_SOURCE_SHA256, {}).items()},
        quantization_deviation=_json(KEY_QUANT_DEVIATION, {}),
        sources=_json(KEY_SOURCES, {}),
    )


#: the options of an onnxruntime dynamic int8 file (export.quantize) that its ``dtd.quantization_deviation``
#: records -> the value of today's default file (and of a file written before the option existed)
QUANTIZATION_OPTIONS = {"reduce_range": "false", "per_channel": "false", "weight_type": "s8"}


def quantization_matches(have: Mapping[str, Any], want: Mapping[str, str]) -> bool:
    """Whether an int8 file's ``dtd.quantization_deviation`` is what ``want`` asks: each value of ``want``
    is the field's value or its first word ("dynamic" matches "dynamic: encoder weight MatMuls ...",
    "nncf" matches "nncf 3.4.0 post-training ..."); a field the file lacks matches nothing.

    An option of :data:`QUANTIZATION_OPTIONS` that ``want`` does not name must be absent from the file
    or hold its default: ``{"mode": "dynamic", "scope": "encoder"}`` matches today's default file and
    one written before the options existed, not a file quantized with ``reduce_range``; an entry that
    names an option matches only a file that records it (so never a file older than the option)."""
    for key, value in want.items():
        field = str(have.get(key, ""))
        if field != value and field.replace(":", " ").split(" ")[0] != value:
            return False
    return all(str(have.get(key, default)) == default for key, default in QUANTIZATION_OPTIONS.items()
               if key not in want)


def quantization_differences(have: Mapping[str, Any], want: Mapping[str, str]) -> tuple[str, str]:
    """(what the file says, what ``want`` asks) in words for a skip reason, "/"-joined: the fields ``want``
    names (as much of each field as its value names: "static/nncf"), then ``key=value`` for each option of
    :data:`QUANTIZATION_OPTIONS` whose unnamed default the file does not hold."""
    def shown(key: str) -> str:
        field = str(have.get(key, "")) or "?"
        return field if " " in want[key] else field.replace(":", " ").split(" ")[0] or "?"

    extra = [k for k, default in QUANTIZATION_OPTIONS.items() if k not in want and str(have.get(k, default)) != default]
    return ("/".join([shown(k) for k in want] + [f"{k}={have[k]}" for k in extra]),
            "/".join([*want.values()] + [f"{k}={QUANTIZATION_OPTIONS[k]}" for k in extra]))
