"""Reusable helper: a real exported DTD ONNX model, small enough for unit tests.

``export_tiny_model(folder)`` exports a randomly initialised ``DTDConfig.tiny()`` network
(64x96 input by default, about 2.6 MB, about 10 s on two cores) through the production path
(:func:`export.onnx_export.export_onnx`), metadata contract included (weights="random").
Use it from a module- or session-scoped fixture, e.g.::

    @pytest.fixture(scope="module")
    def tiny_onnx(tmp_path_factory):
        return export_tiny_model(tmp_path_factory.mktemp("tiny"))

``save_tiny_checkpoint(folder)`` writes the same network as a package checkpoint plus a
matching DINO-layout encoder file, the inputs ``dtd-export`` needs.
"""

from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
pytest.importorskip("onnxscript")

from export.config import DTDConfig  # noqa: E402
from export.model import DTDNet  # noqa: E402


def tiny_model(seed: int = 0, **overrides) -> DTDNet:
    """A random ``DTDConfig.tiny(**overrides)`` network in eval mode (deterministic from ``seed``)."""
    torch.manual_seed(seed)
    return DTDNet(DTDConfig.tiny(**overrides)).eval()


def export_tiny_model(folder: str | Path, *, name: str = "dtd_tiny.onnx", height: int | None = None,
                      width: int | None = None, seed: int = 0, quantize: bool = False, fuse_attention: bool = True,
                      **overrides) -> Path:
    """Export a tiny random DTD model to ``folder/name``; with ``quantize`` also ``<stem>.int8.onnx``.

    Returns the fp32 path. Inputs (1, 3, H, W) RGB in [0, 1]; outputs disparity (input px) and mask.
    """
    from export.onnx_export import export_onnx

    path = Path(folder) / name
    export_onnx(tiny_model(seed, **overrides), path, height=height, width=width, weights="random",
                sources={"tiny-random": f"torch.manual_seed({seed})"}, fuse_attention=fuse_attention)
    if quantize:
        from export.quantize import quantize_int8

        quantize_int8(path, path.with_name(path.stem + ".int8.onnx"))
    return path


def save_tiny_checkpoint(folder: str | Path, *, seed: int = 0, **overrides) -> tuple[Path, Path]:
    """Write (dino_weights, checkpoint) for a tiny network: DINO-layout encoder file + package checkpoint."""
    from export.checkpoints import save_checkpoint

    model = tiny_model(seed, **overrides)
    folder = Path(folder)
    dino = folder / "tiny_dino.pth"
    ckpt = folder / "tiny_dtd.pt"
    torch.save({k: v.clone() for k, v in model.encoder.state_dict().items()}, dino)
    save_checkpoint(ckpt, model, model.config)
    return dino, ckpt
