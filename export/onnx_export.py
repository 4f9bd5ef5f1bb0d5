"""ONNX export of the DTD network: one self-contained file the torch-free runtime can run.

The graph (contract in :mod:`dtd_runtime.model.contract`): inputs ``left``, ``right`` of shape
(1, 3, H, W), RGB float32 in [0, 1] (the checkpoint's input normalisation happens inside
the graph); outputs ``disparity`` (1, 1, H, W) in pixels of the network input, positive,
left-referenced (the raw output times ``config.px_per_unit(W)``, a constant of the graph),
and ``mask`` (1, 1, H, W), 1 where the feature-distance mask marks a distinctive feature.

Everything that depends only on (H, W) is a constant: the ViT positional embedding is baked
for (H, W) before tracing (the bicubic resize never reaches the graph, so ONNX Resize-cubic
rounding cannot differ from torch), and zeta, the sine encodings and the shifted-window masks
are folded after export.

Exporter: ``torch.onnx.export(..., dynamo=True)`` (torch.export + onnxscript). The legacy
TorchScript exporter (``dynamo=False``) fails on this network: ``torch.roll`` in the shifted
windows receives shifts computed from traced sizes, which its symbolic requires constant.
The dynamo exporter's smallest opset is 18 (the contract needs >= 17).
"""

from __future__ import annotations

import logging
import os
import time
import warnings
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import onnx
import torch
from torch import nn

from dtd_runtime import __version__
from dtd_runtime.model.contract import INPUT_NAMES, OUTPUT_NAMES, WEIGHTS, build_metadata
from dtd_runtime.errors import ModelError, OutputError, UsageError, first_line
from dtd_runtime.io.files import write_bytes_atomic
from export.loading import LoadedModel
from export.model import DTDNet
from export.naming import name_encoder_outputs

log = logging.getLogger(__name__)

#: the dynamo exporter's smallest opset; the contract asks for >= 17
MIN_OPSET = 18
#: constant-folding limits (elements) high enough to fold the weight transposes and the
#: (H, W)-only constants (sine encodings, window masks); onnxscript's defaults stop at 8k/256k
_FOLD_INPUT_LIMIT = 1 << 24
_FOLD_OUTPUT_LIMIT = 1 << 26
#: largest onnxruntime-vs-torch differences ``dtd-export --check`` (and the tests) accept
PARITY_MAX_DISPARITY_PX = 1e-3
PARITY_MAX_MASK_SHARE = 1e-3


@dataclass(frozen=True)
class ParityReport:
    """onnxruntime vs torch eval on the same inputs (worst case over the pairs compared)."""

    max_abs_disparity_px: float  # max |disparity_onnx - disparity_torch|, input pixels
    mask_disagreement: float  # share of pixels whose mask differs, in [0, 1]
    pairs: int = 1
    #: the last pair's onnxruntime outputs ({"disparity", "mask"}, each (1, 1, H, W))
    onnx_outputs: dict[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    def ok(self, max_px: float = PARITY_MAX_DISPARITY_PX, max_mask: float = PARITY_MAX_MASK_SHARE) -> bool:
        return self.max_abs_disparity_px <= max_px and self.mask_disagreement <= max_mask


@dataclass(frozen=True)
class ExportReport:
    """What :func:`export_onnx` wrote."""

    path: Path | None  # None from build_onnx (nothing written yet)
    size_bytes: int
    seconds: float  # wall time of trace + conversion + folding + checks + write
    opset: int
    height: int
    width: int
    weights: str  # "trained", "random" or "unknown" (dtd.weights)
    parity: ParityReport | None = None


class DeployGraph(nn.Module):
    """The eval path only: ``(left, right) -> (disparity, mask)``, each (1, 1, H, W).

    ``DTDNet.forward`` in eval mode already returns the disparity in input pixels (raw output
    times ``config.px_per_unit(W)``) and the full-resolution mask; this drops the rest.
    """

    def __init__(self, net: DTDNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """left, right of shape (1, 3, H, W) RGB in [0, 1] -> disparity, mask of shape (1, 1, H, W)."""
        out = self.net(left, right)
        return out["disparity"], out["mask"]


def utc_now_iso() -> str:
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat()


def check_output_path(path: str | os.PathLike) -> Path:
    """OutputError unless ``path`` can be created (existing folder, not itself a folder)."""
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise OutputError(f"output folder {str(folder)!r} does not exist or is not a folder")
    if target.is_dir():
        raise OutputError(f"output path {str(target)!r} is a folder, expected a file name")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"output folder {str(folder)!r} is not writable")
    return target


def _resolve(model_or_loaded: DTDNet | LoadedModel, weights: str | None,
             sources: Mapping[str, str] | None) -> tuple[DTDNet, str, dict[str, str], dict[str, Any]]:
    """(network, weights, {file name: sha256}, provenance) of what is exported."""
    provenance: dict[str, Any] = {}
    if isinstance(model_or_loaded, LoadedModel):
        net = model_or_loaded.model
        known = model_or_loaded.weights
        if weights is not None and weights != known:
            raise UsageError(f"weights={weights!r} contradicts the loaded model (its head is {known})")
        weights = known
        sources = dict(model_or_loaded.sources) if sources is None else dict(sources)
        provenance = dict(model_or_loaded.provenance)
    elif isinstance(model_or_loaded, DTDNet):
        net = model_or_loaded
        if weights is None:
            raise UsageError(f"weights must be given ({', '.join(map(repr, WEIGHTS))}) when exporting a bare DTDNet")
        sources = dict(sources or {})
    else:
        raise UsageError(f"expected a DTDNet or LoadedModel, got {type(model_or_loaded).__name__}")
    if weights not in WEIGHTS:
        raise UsageError(f"weights={weights!r}, expected one of {', '.join(map(repr, WEIGHTS))}")
    return net, weights, sources, provenance


def _trace(net: DTDNet, height: int, width: int, opset: int) -> onnx.ModelProto:
    """torch.export + onnxscript translation of the eval graph at a static (height, width)."""
    g = torch.Generator().manual_seed(0)
    example = (torch.rand(1, 3, height, width, generator=g), torch.rand(1, 3, height, width, generator=g))
    encoder = net.encoder
    old_baked, was_training = encoder.baked_pos_embed, net.training
    net.eval()
    encoder.bake_pos_embed(height, width)  # the resized embedding becomes an initializer
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # torch.export's own deprecation notices
            program = torch.onnx.export(
                DeployGraph(net).eval(), example, None, input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES),
                opset_version=opset, dynamo=True, optimize=True, external_data=False, verbose=False)
        return program.model_proto
    except Exception as exc:  # the exporters raise many kinds; report one line at this boundary
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ModelError(f"ONNX export of the DTD network failed ({type(exc).__name__}: {first[:300]})") from exc
    finally:
        encoder.baked_pos_embed = old_baked
        net.train(was_training)


def fold_constants(proto: onnx.ModelProto) -> onnx.ModelProto:
    """Fold everything computable from initializers (weight transposes, encodings, window masks)."""
    import onnxscript.optimizer

    return onnxscript.optimizer.optimize(proto, input_size_limit=_FOLD_INPUT_LIMIT,
                                         output_size_limit=_FOLD_OUTPUT_LIMIT)


def check_graph_signature(proto: onnx.ModelProto, height: int, width: int) -> None:
    """ModelError unless inputs/outputs are exactly the contract's names, float32, static shapes."""
    expected = [(n, [1, 3, height, width]) for n in INPUT_NAMES], [(n, [1, 1, height, width]) for n in OUTPUT_NAMES]
    for kind, values, want in (("input", proto.graph.input, expected[0]), ("output", proto.graph.output, expected[1])):
        got = []
        for v in values:
            t = v.type.tensor_type
            dims = [d.dim_value if d.HasField("dim_value") else d.dim_param for d in t.shape.dim]
            got.append((v.name, dims))
            if t.elem_type != onnx.TensorProto.FLOAT:
                raise ModelError(f"exported {kind} {v.name!r} has element type {t.elem_type}, expected float32")
        if got != want:
            raise ModelError(f"exported graph {kind}s are {got}, expected {want}")


def finalize(proto: onnx.ModelProto, metadata: Mapping[str, str], *, doc: str = "") -> bytes:
    """Shape inference, metadata, full check; return the serialized model."""
    try:
        proto = onnx.shape_inference.infer_shapes(proto, check_type=True, strict_mode=True, data_prop=True)
    except onnx.shape_inference.InferenceError as exc:
        raise ModelError(f"ONNX shape inference failed on the exported graph: {exc}") from None
    del proto.metadata_props[:]
    onnx.helper.set_model_props(proto, dict(metadata))
    proto.producer_name = "dtd-runtime"
    proto.producer_version = __version__
    if doc:
        proto.doc_string = doc
    try:
        onnx.checker.check_model(proto, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ModelError(f"exported model fails onnx.checker (full_check): {first_line(exc)}") from None
    return proto.SerializeToString()


def build_onnx(model_or_loaded: DTDNet | LoadedModel, *, height: int | None = None, width: int | None = None,
               opset: int = MIN_OPSET, weights: str | None = None, sources: Mapping[str, str] | None = None,
               fuse_attention: bool = True) -> tuple[bytes, ExportReport]:
    """The serialized ONNX model of the eval graph and its report (``path`` None, nothing written).

    Arguments as for :func:`export_onnx`. Raises UsageError (bad size, opset, weights), ModelError.
    """
    start = time.perf_counter()
    net, weights, sources, provenance = _resolve(model_or_loaded, weights, sources)
    cfg = net.config
    height = cfg.input_height if height is None else int(height)
    width = cfg.input_width if width is None else int(width)
    cfg.check_input_size(height, width)
    if int(opset) < MIN_OPSET:
        raise UsageError(f"opset {opset} not supported: the dynamo exporter needs opset >= {MIN_OPSET}")
    log.info("tracing the DTD eval graph at %dx%d (opset %d, %s weights)", height, width, opset, weights)
    proto = _trace(net, height, width, int(opset))
    log.info("folding constants (%d nodes)", len(proto.graph.node))
    proto = fold_constants(proto)
    proto, _ = name_encoder_outputs(proto)  # the encoder/head boundary, for split runtimes
    if fuse_attention:
        from export.optimize import fuse_contrib_ops

        proto, fused = fuse_contrib_ops(proto)
        log.info("fused %d ViT attention blocks into MultiHeadAttention and %d GELUs into BiasGelu; rewrote %d "
                 "GridSamples and %d Gathers as row copies", fused["attention"], fused["gelu"], fused["grid_sample"],
                 fused["gather"])
    check_graph_signature(proto, height, width)
    meta = build_metadata(config=cfg.to_dict(), zeta=cfg.zeta, input_height=height, input_width=width,
                          weights=weights, package_version=__version__, precision="fp32",
                          export_date=utc_now_iso(), source_sha256=sources, sources=provenance)
    data = finalize(proto, meta, doc=f"Dusk Till Dawn stereo network ({cfg.encoder}), eval path, {height}x{width}")
    log.info("built the ONNX model (%.1f MB, %d nodes)", len(data) / 1e6, len(proto.graph.node))
    return data, ExportReport(path=None, size_bytes=len(data), seconds=time.perf_counter() - start,
                              opset=int(opset), height=height, width=width, weights=weights)


def export_onnx(model_or_loaded: DTDNet | LoadedModel, path: str | os.PathLike, *, height: int | None = None,
                width: int | None = None, opset: int = MIN_OPSET, weights: str | None = None,
                sources: Mapping[str, str] | None = None,
                parity_pairs: Sequence[tuple[Any, Any]] | None = None, fuse_attention: bool = True) -> ExportReport:
    """Export the eval graph of a DTD network at a static (height, width) to ``path``.

    Args:
        model_or_loaded: a :class:`DTDNet` or the :class:`LoadedModel` from
            ``export.load_model(...)`` (which supplies ``weights`` and ``sources``, and the
            provenance written as ``dtd.sources``).
        path: output file; written atomically (nothing appears there on failure).
        height, width: input size baked into the graph (default: the config's); must satisfy
            ``config.check_input_size``.
        opset: ONNX opset, >= 18 (the dynamo exporter's minimum).
        weights: "trained", "random" or "unknown"; required for a bare DTDNet.
        sources: {file name: sha256} of the weight files, for the metadata.
        parity_pairs: optional (left, right) pairs of shape (1, 3, height, width) in [0, 1];
            each is run through torch and onnxruntime and the report carries the worst case.
        fuse_attention: rewrite the ViT attention into com.microsoft.MultiHeadAttention, the
            GELUs into com.microsoft.BiasGelu and the constant-index lookups into row copies
            (:func:`export.optimize.fuse_contrib_ops`: same maths; faster and half the peak
            memory in onnxruntime, see README "Latency").

    The network itself is left as it was (its baked embedding and train/eval mode restored).
    Raises UsageError (bad size, opset, weights), OutputError (unwritable path), ModelError.
    """
    start = time.perf_counter()
    target = check_output_path(path)
    data, report = build_onnx(model_or_loaded, height=height, width=width, opset=opset, weights=weights,
                              sources=sources, fuse_attention=fuse_attention)
    write_bytes_atomic(target, data)
    seconds = time.perf_counter() - start
    log.info("wrote %s (%.1f MB) in %.1f s", target, len(data) / 1e6, seconds)
    parity = None
    if parity_pairs:
        parity = compare_pairs(model_or_loaded, data, parity_pairs)
        log.info("parity vs torch over %d pair(s): max |disparity diff| %.3g px, mask disagreement %.3g%%",
                 parity.pairs, parity.max_abs_disparity_px, 100 * parity.mask_disagreement)
    return replace(report, path=target, seconds=seconds, parity=parity)


# ---- onnxruntime helpers ----------------------------------------------------------------
def ort_session(model: str | os.PathLike | bytes, threads: int | None = None):
    """An onnxruntime CPU session for a model path or serialized bytes; ModelError if it fails."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    options.log_severity_level = 3  # errors only: no graph-cleanup warnings on stderr
    source = model if isinstance(model, (bytes, bytearray)) else str(model)
    try:
        return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph/... types
        where = "model bytes" if isinstance(model, (bytes, bytearray)) else repr(str(model))
        raise ModelError(f"onnxruntime cannot load {where}: {first_line(exc, 300)}") from None


def run_session(session, left: Any, right: Any) -> dict[str, np.ndarray]:
    """Run the contract graph on one pair of shape (1, 3, H, W); returns {"disparity", "mask"}.

    ``session``: an onnxruntime session, or a runtime backend (``run_graph``, e.g. the
    :class:`~dtd_runtime.backends.onnxruntime.OnnxBackend` users run).
    """
    feeds = {"left": _as_numpy(left), "right": _as_numpy(right)}
    if hasattr(session, "run_graph"):
        disparity, mask = session.run_graph(feeds)[:2]
    else:
        disparity, mask = session.run(list(OUTPUT_NAMES), feeds)
    return {"disparity": disparity, "mask": mask}


def _as_numpy(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.ascontiguousarray(x, dtype=np.float32)


def compare_with_torch(model: DTDNet | LoadedModel, onnx_model: Any, left: Any, right: Any) -> ParityReport:
    """Max abs disparity difference (px) and mask disagreement share, onnxruntime vs torch eval.

    ``onnx_model``: a path, serialized bytes, an onnxruntime session or a runtime backend;
    ``left``, ``right``: arrays or tensors of shape (1, 3, H, W) RGB in [0, 1].
    """
    return compare_pairs(model, onnx_model, [(left, right)])


def compare_pairs(model: DTDNet | LoadedModel, onnx_model: Any, pairs: Sequence[tuple[Any, Any]]) -> ParityReport:
    """:func:`compare_with_torch` over several pairs, worst case of each number."""
    net = model.model if isinstance(model, LoadedModel) else model
    session = onnx_model if hasattr(onnx_model, "run") else ort_session(onnx_model)
    worst_px = worst_mask = 0.0
    out: dict[str, np.ndarray] = {}
    was_training = net.training
    net.eval()
    try:
        for left, right in pairs:
            out = run_session(session, left, right)
            with torch.no_grad():
                ref = net(torch.from_numpy(_as_numpy(left)), torch.from_numpy(_as_numpy(right)))
            diff = np.abs(out["disparity"] - ref["disparity"].numpy())
            worst_px = max(worst_px, float(diff.max()))
            worst_mask = max(worst_mask, float(np.mean(out["mask"] != ref["mask"].numpy())))
    finally:
        net.train(was_training)
    return ParityReport(max_abs_disparity_px=worst_px, mask_disagreement=worst_mask, pairs=len(pairs),
                        onnx_outputs=out)


def read_metadata(path: str | os.PathLike) -> dict[str, str]:
    """metadata_props of an ONNX file (without loading the weights into memory twice)."""
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # protobuf DecodeError, OSError, ...: one line at this boundary
        raise ModelError(f"cannot read ONNX model {str(path)!r}: {first_line(exc, 200)}") from None
    return {p.key: p.value for p in proto.metadata_props}
