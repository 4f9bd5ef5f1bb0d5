"""Loading and saving weights: official DINO/DINOv2 files, the authors' DTD checkpoint, ours.

Every file is read with ``torch.load(..., weights_only=True)`` (a checkpoint
carrying a code payload is refused, never executed), its SHA-256 is logged, and
a missing key, an unexpected key or a shape mismatch is a :class:`ModelError`
naming the file and the first offending keys. Nothing is loaded with
``strict=False``.
"""

from __future__ import annotations

import hashlib
import logging
import os
import pickle
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import torch

from dtd_runtime.model.contract import WEIGHTS
from dtd_runtime.errors import ModelError, UsageError, first_line
from dtd_runtime.io.files import atomic_output
from export.config import DTDConfig

log = logging.getLogger(__name__)

#: ``format`` field of the package's own checkpoints
PACKAGE_FORMAT = "dtd-runtime-checkpoint/1"
#: key prefix of the authors' DTD checkpoint (StereoDepthNet.state_dict())
AUTHORS_PREFIX = "model."
_SHOW = 5  # offending keys listed in an error


def sha256_file(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def read_weights_file(path: str | os.PathLike) -> tuple[Any, str]:
    """Load a torch file safely; return (object, sha256). Raises :class:`ModelError`."""
    p = Path(path)
    if not p.is_file():
        raise ModelError(f"checkpoint {str(p)!r} does not exist or is not a file")
    digest = sha256_file(p)
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = first_line(exc)
        raise ModelError(
            f"checkpoint {str(p)!r} refused: it is not a plain tensor file (weights_only load failed: {first})"
        ) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as exc:
        raise ModelError(f"checkpoint {str(p)!r} is corrupt or not a torch file: {exc}") from None
    log.info("loaded %s (sha256 %s)", p, digest)
    return obj, digest


def _as_state_dict(obj: Any, path: str | os.PathLike, what: str) -> dict[str, torch.Tensor]:
    if not isinstance(obj, Mapping) or not obj or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items()
    ):
        raise ModelError(f"{str(path)!r} is not a {what} state dict (expected a flat {{name: tensor}} mapping, "
                         f"got {type(obj).__name__})")
    return dict(obj)


def _fmt(keys: list[str]) -> str:
    return ", ".join(keys[:_SHOW]) + (f" (+{len(keys) - _SHOW} more)" if len(keys) > _SHOW else "")


def check_state(expected: Mapping[str, torch.Tensor], state: Mapping[str, torch.Tensor],
                path: str | os.PathLike, what: str) -> None:
    """ModelError unless ``state`` has exactly the keys and shapes of ``expected``."""
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing keys: {_fmt(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {_fmt(unexpected)}")
        raise ModelError(f"{what} checkpoint {str(path)!r} does not fit the model: " + "; ".join(parts))
    wrong = [f"{k} {tuple(state[k].shape)} (expected {tuple(v.shape)})"
             for k, v in expected.items() if tuple(state[k].shape) != tuple(v.shape)]
    if wrong:
        raise ModelError(f"{what} checkpoint {str(path)!r}: shape mismatch for {_fmt(wrong)}")


def load_into(module: torch.nn.Module, state: Mapping[str, torch.Tensor], path: str | os.PathLike,
              what: str) -> None:
    """Copy ``state`` into ``module`` strictly, casting dtypes; ModelError on any mismatch."""
    expected = module.state_dict()
    check_state(expected, state, path, what)
    module.load_state_dict({k: v.to(expected[k].dtype) for k, v in state.items()}, strict=True)


def load_head_weights(model: torch.nn.Module, state: Mapping[str, torch.Tensor], path: str | os.PathLike) -> None:
    """Load DTD head weights (our key names) into a DTDNet strictly: the head and, when its config
    trains the last encoder blocks (``trainable_encoder_blocks``), those blocks' ``encoder.blocks.N.*``,
    which replace the encoder file's (so load the encoder first). Exactly the keys of
    ``model.head_state_dict()``; anything else is a ModelError."""
    full = model.state_dict()
    expected = model.head_state_dict()
    check_state(expected, state, path, "DTD head")
    merged = dict(full)
    merged.update({k: v.to(expected[k].dtype) for k, v in state.items()})
    model.load_state_dict(merged, strict=True)


def load_encoder_weights(encoder: torch.nn.Module, path: str | os.PathLike) -> str:
    """Load an official DINO ViT-S/8 or DINOv2 ViT-S/14 file into ``encoder``; return its sha256.

    The official files are flat state dicts (``cls_token``, ``pos_embed``,
    ``patch_embed.proj.*``, ``blocks.N.*``, ``norm.*``); float16 is cast to float32.
    A classification ``head.*`` (num_classes > 0 exports) is ignored.
    """
    obj, digest = read_weights_file(path)
    state = _as_state_dict(obj, path, "ViT encoder")
    state = {k: v for k, v in state.items() if not k.startswith("head.")}
    load_into(encoder, state, path, "encoder")
    return digest


def is_package_checkpoint(obj: Any) -> bool:
    return isinstance(obj, Mapping) and obj.get("format") == PACKAGE_FORMAT


def head_state_from(obj: Any, path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], DTDConfig | None, str]:
    """Head weights (our key names), the config if the file carries one, and the layout name."""
    if is_package_checkpoint(obj):
        try:
            cfg = DTDConfig.from_dict(obj["config"])
            state = _as_state_dict(obj["model"], path, "DTD head")
        except (KeyError, TypeError) as exc:
            raise ModelError(f"package checkpoint {str(path)!r} is incomplete: {exc}") from None
        return state, cfg, "package"
    state = _as_state_dict(obj, path, "DTD head")
    stray = sorted(k for k in state if not k.startswith(AUTHORS_PREFIX))
    if stray:
        raise ModelError(
            f"DTD checkpoint {str(path)!r}: keys without the authors' {AUTHORS_PREFIX!r} prefix: {_fmt(stray)}"
        )
    return {k[len(AUTHORS_PREFIX):]: v for k, v in state.items()}, None, "authors"


#: what a checkpoint says about its head weights (``Checkpoint.weights``)
TRAINED, UNKNOWN = "trained", "unknown"


@dataclass(frozen=True)
class Checkpoint:
    """A DTD checkpoint file, read and hashed once (:meth:`read`).

    ``head_state`` holds the head weights under our key names (no ``encoder.*``);
    ``config`` is the architecture a package checkpoint carries (None for the authors'
    flat layout); ``extra`` is a package checkpoint's ``extra`` mapping (the encoder's
    weights or the sha256 of the DINO file it was trained on, training state), empty
    for the authors' layout.
    """

    path: Path
    sha256: str
    layout: str  # "package" (ours) or "authors" (flat ``model.*`` state dict)
    head_state: dict[str, torch.Tensor] = field(repr=False)
    config: DTDConfig | None = None
    extra: dict[str, Any] = field(default_factory=dict, repr=False)
    step: int = 0  # optimizer steps taken by the trainer (package layout)

    @classmethod
    def read(cls, path: str | os.PathLike) -> Checkpoint:
        """Load, hash and parse ``path``; ModelError when it is missing, unsafe, corrupt or malformed."""
        obj, digest = read_weights_file(path)
        head_state, config, layout = head_state_from(obj, path)
        extra, step = {}, 0
        if layout == "package":
            extra = dict(obj["extra"]) if isinstance(obj.get("extra"), Mapping) else {}
            step = int(obj["step"]) if isinstance(obj.get("step"), int) else 0
        log.info("DTD checkpoint %s: %s layout", path, layout)
        return cls(path=Path(path), sha256=digest, layout=layout, head_state=head_state, config=config,
                   extra=extra, step=step)

    @property
    def weights(self) -> str:
        """What the file says of its head: ``extra["weights"]`` when the writer recorded it, else
        "trained" for a package checkpoint the trainer wrote after at least one optimizer step,
        else "unknown" (the authors' flat layout cannot tell trained weights from random ones)."""
        claim = self.extra.get("weights")
        if isinstance(claim, str) and claim in WEIGHTS and claim != UNKNOWN:
            return claim
        return TRAINED if self.layout == "package" and self.step > 0 else UNKNOWN

    def describe(self) -> dict[str, Any]:
        """File name, sha256, layout and weights claim: what export metadata records of this file."""
        return {"file": self.path.name, "sha256": self.sha256, "layout": self.layout, "weights": self.weights}


def save_checkpoint(path: str | os.PathLike, model: torch.nn.Module, config: DTDConfig, *,
                    optimizer: torch.optim.Optimizer | None = None, step: int = 0,
                    extra: Mapping[str, Any] | None = None) -> None:
    """Write a package checkpoint atomically: head weights (with the trained encoder blocks, if
    any: ``model.head_state_dict()``), config, optimizer state, step."""
    head = {k: v.detach().cpu() for k, v in model.head_state_dict().items()}
    payload: dict[str, Any] = {"format": PACKAGE_FORMAT, "config": config.to_dict(), "model": head, "step": int(step)}
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
    if extra:
        payload["extra"] = dict(extra)
    with atomic_output(path) as tmp:
        torch.save(payload, tmp)


def read_package_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load one of our checkpoints (for resuming); ModelError if it is another layout."""
    obj, digest = read_weights_file(path)
    if not is_package_checkpoint(obj):
        raise ModelError(f"{str(path)!r} is not a dtd-runtime checkpoint (format {PACKAGE_FORMAT!r})")
    out = dict(obj)
    out["sha256"] = digest
    return out


def load_encoder_for_checkpoint(model: torch.nn.Module, dino_weights: str | os.PathLike | None, extra: Mapping[str, Any],
                  path: str | os.PathLike | None) -> str | None:
    """Encoder weights from the checkpoint's ``extra`` when it carries them, else from ``dino_weights``.

    Returns the sha256 of the DINO file used (None when the weights are random or the checkpoint's).
    """
    if "encoder_state" in extra:
        if dino_weights is not None:
            raise UsageError(f"{str(path)!r} carries its own encoder weights; do not pass dino weights with it")
        load_into(model.encoder, extra["encoder_state"], path, "encoder")
        return None
    if dino_weights is None:
        if "encoder_sha256" in extra:
            raise UsageError(f"{str(path)!r} was trained on the DINO weights with sha256 {extra['encoder_sha256']}; "
                             "pass that file as dino weights")
        log.warning("no DINO weights: the encoder is randomly initialised (seeded)")
        return None
    digest = load_encoder_weights(model.encoder, dino_weights)
    if "encoder_sha256" in extra and extra["encoder_sha256"] != digest:
        raise ModelError(f"{str(path)!r} was trained on DINO weights with sha256 {extra['encoder_sha256']}, "
                         f"but {str(dino_weights)!r} has sha256 {digest}")
    return digest
