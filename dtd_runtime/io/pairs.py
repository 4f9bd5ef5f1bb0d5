"""Stereo pairs of image files: a pair list, two folders, the stems their outputs are named by.

``dtd-infer`` and ``dtd-batch`` take the same inputs: LEFT RIGHT files, LEFT_DIR RIGHT_DIR folders
(every file name present in both), an MS2 sequence folder ``sync_data/<seq>`` alone (its
``rgb/img_left`` and ``rgb/img_right``, matched by id, :mod:`dtd_runtime.io.ms2`; its ``calib.npy``:
:func:`sequence_calibration`) or a ``--pairs`` list (one "LEFT RIGHT" pair per line, tab or shell
quoting for spaces, paths relative to the list).
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass
from pathlib import Path

from dtd_runtime.errors import InputError, UsageError
from dtd_runtime.io import ms2

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".pnm", ".tif", ".tiff", ".webp"}


@dataclass(frozen=True)
class Pair:
    left: Path
    right: Path


def images_in(folder: Path) -> dict[str, Path]:
    """File name -> path of the images in ``folder``, sorted by name."""
    return {p.name: p for p in sorted(folder.iterdir()) if p.suffix.lower() in IMAGE_EXTS and p.is_file()}


def read_pair_list(path: str) -> list[Pair]:
    """The pairs of a ``--pairs`` list file; InputError naming the line for a bad one."""
    lst = Path(path)
    try:
        lines = lst.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read pair list {path!r}: {getattr(exc, 'strerror', None) or exc}") from None
    pairs = []
    for n, line in enumerate(lines, 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            parts = line.split("\t") if "\t" in line else shlex.split(line)
        except ValueError as exc:
            raise InputError(f"{path}:{n}: {exc}") from None
        if len(parts) != 2:
            raise InputError(f"{path}:{n}: expected 'LEFT RIGHT', got {len(parts)} fields")
        pairs.append(Pair(*(p if Path(p).is_absolute() else lst.parent / p for p in map(Path, parts))))
    if not pairs:
        raise InputError(f"pair list {path!r} holds no pairs")
    return pairs


def input_pairs(left: str | None, right: str | None, pair_list: str | None) -> tuple[list[Pair], list[tuple[str, str]]]:
    """Pairs to run and (name, reason) of unmatched inputs, from LEFT RIGHT (files or folders) or a pair list."""
    if pair_list:
        if left or right:
            raise UsageError("give LEFT RIGHT or --pairs LIST, not both")
        return read_pair_list(pair_list), []
    if left and not right:
        if not ms2.is_sequence(left):
            raise UsageError(f"{left!r} alone is not an MS2 sequence folder (expected rgb/img_left and rgb/img_right "
                             "in it); give LEFT RIGHT images (or folders) or --pairs LIST")
        left, right = (str(d) for d in ms2.image_dirs(left))
    if not left or not right:
        raise UsageError("give LEFT RIGHT images (or folders), an MS2 sequence folder, --pairs LIST or --demo")
    lp, rp = Path(left), Path(right)
    if lp.is_dir() != rp.is_dir():
        raise UsageError(f"{left!r} and {right!r} must both be files or both be folders")
    if not lp.is_dir():
        return [Pair(lp, rp)], []
    lefts, rights = images_in(lp), images_in(rp)
    names = sorted(set(lefts) & set(rights))
    if not names:
        raise InputError(f"no image file name is present in both {left!r} and {right!r}")
    unmatched = [(str(lefts.get(n) or rights[n]), "no image of that name in the other folder")
                 for n in sorted(set(lefts) ^ set(rights))]
    return [Pair(lefts[n], rights[n]) for n in names], unmatched


def sequence_calibration(left: str | None, right: str | None) -> Path | None:
    """The ``calib.npy`` path of an input that is an MS2 sequence folder alone (it need not exist), else None."""
    if left and not right and ms2.is_sequence(left):
        return Path(left) / ms2.CALIB_FILE
    return None


def check_stems(pairs: list[Pair]) -> None:
    """UsageError when two left images share a stem: their outputs would collide."""
    stems = [p.left.stem for p in pairs]
    dup = sorted({s for s in stems if stems.count(s) > 1})
    if dup:
        raise UsageError(f"several left images share the stem {dup[0]!r}; their outputs would collide")
