"""What ``dtd-batch`` runs: its inputs expanded to one task per stereo pair (or per bag), and the manifest.

An input is what ``dtd-infer`` takes: ``LEFT RIGHT`` (files or folders), an MS2 sequence folder, a pair
list, or a bag. With ``--inputs FILE`` every line is one input, written as its dtd-infer arguments
(``left.png right.png``, ``image_2/ image_3/``, ``sync_data/<seq>``, ``--pairs list.txt``,
``--bag drive.bag``), and its outputs go to a subfolder
named after it (:func:`input_name`). The manifest (``manifest.jsonl`` in the output folder) holds
one JSON line per pair done or failed; a second run skips the pairs it records as done.
"""

from __future__ import annotations

import json
import os
import re
import shlex
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

from dtd_runtime.errors import InputError, OutputError, UsageError
from dtd_runtime.io.pairs import check_stems, input_pairs

MANIFEST = "manifest.jsonl"


@dataclass(frozen=True)
class BatchInput:
    """One input: image pairs (``left``/``right`` files or folders, or ``pairs`` a list file) or a ``bag``."""

    left: str | None = None
    right: str | None = None
    pairs: str | None = None
    bag: str | None = None

    def __post_init__(self) -> None:
        kinds = [self.bag is not None, self.pairs is not None, self.left is not None or self.right is not None]
        if sum(kinds) != 1:
            raise UsageError(f"an input is LEFT RIGHT, --pairs LIST or --bag BAG, got {self.describe()}")

    def describe(self) -> str:
        if self.bag is not None:
            return f"--bag {self.bag}"
        if self.pairs is not None:
            return f"--pairs {self.pairs}"
        return f"{self.left} {self.right}" if self.right is not None else str(self.left)


def parse_inputs_file(path: str | os.PathLike) -> list[BatchInput]:
    """The inputs of an ``--inputs`` file: one per line, as dtd-infer arguments; # starts a comment."""
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read --inputs {str(path)!r}: {getattr(exc, 'strerror', None) or exc}") from None
    base = Path(path).parent
    out = []
    for n, line in enumerate(lines, 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            words = shlex.split(line, comments=True)
        except ValueError as exc:
            raise InputError(f"{path}:{n}: {exc}") from None

        def rel(p: str) -> str:
            return p if Path(p).is_absolute() else str(base / p)

        if len(words) == 2 and words[0] in ("--bag", "--pairs"):
            out.append(BatchInput(**{words[0][2:]: rel(words[1])}))
        elif len(words) == 2 and not any(w.startswith("--") for w in words):
            out.append(BatchInput(left=rel(words[0]), right=rel(words[1])))
        elif len(words) == 1 and not words[0].startswith("--"):
            out.append(BatchInput(left=rel(words[0])))  # an MS2 sequence folder (input_pairs checks it)
        else:
            raise InputError(f"{path}:{n}: expected 'LEFT RIGHT', 'SEQ_DIR' (MS2), '--pairs LIST' or '--bag BAG', "
                             f"got {line.strip()!r}")
    if not out:
        raise InputError(f"--inputs {str(path)!r} holds no input")
    return out


def input_name(item: BatchInput) -> str:
    """The subfolder of an input's outputs: its path (the left folder or file, the list, the bag) with the
    separators replaced, so that different inputs never share one."""
    path = item.bag or item.pairs or item.left or ""
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", str(Path(path)).strip("/"))
    return name.strip("._") or "input"


@dataclass(frozen=True)
class PairTask:
    """One pair to run: ``key`` names it in the manifest; its files go to ``out_dir``, named by ``stem``."""

    key: str
    input: str
    left: str
    right: str
    stem: str
    out_dir: str


@dataclass(frozen=True)
class BagTask:
    """One bag to run with :func:`dtd_runtime.ros.process_bag`, its output bag at ``out``."""

    key: str
    input: str
    bag: str
    out: str


@dataclass
class Plan:
    pairs: list[PairTask] = field(default_factory=list)
    bags: list[BagTask] = field(default_factory=list)
    #: (input, name, reason) of files that pair with nothing (as dtd-infer reports them)
    unmatched: list[tuple[str, str, str]] = field(default_factory=list)


def expand(inputs: Iterable[BatchInput], out_dir: Path, *, subfolders: bool, out_bag: str | None = None) -> Plan:
    """The tasks of ``inputs``: each pair of an image input, each bag whole. ``subfolders``: each input's
    outputs in ``out_dir/<input_name>`` (several inputs), else in ``out_dir`` itself."""
    plan = Plan()
    names: dict[str, str] = {}
    for item in inputs:
        name = input_name(item)
        if name in names and names[name] != item.describe():
            raise UsageError(f"inputs {names[name]!r} and {item.describe()!r} would share the output folder {name!r}")
        names[name] = item.describe()
        where = out_dir / name if subfolders else out_dir
        if item.bag is not None:
            if out_bag is not None:
                out = Path(out_bag)
            else:
                from dtd_runtime.ros import bag_kind

                suffix = ".bag" if bag_kind(item.bag).ros_version == 1 else ""
                out = where / (Path(item.bag).stem + "_depth" + suffix)
            plan.bags.append(BagTask(key=f"bag:{item.bag}", input=item.describe(), bag=item.bag, out=str(out)))
            continue
        pairs, unmatched = input_pairs(item.left, item.right, item.pairs)
        check_stems(pairs)
        plan.unmatched += [(item.describe(), n, why) for n, why in unmatched]
        plan.pairs += [PairTask(key=f"{p.left}\t{p.right}", input=item.describe(), left=str(p.left),
                                right=str(p.right), stem=p.left.stem, out_dir=str(where)) for p in pairs]
    return plan


class Manifest:
    """``manifest.jsonl``: one JSON object per line, appended and flushed as results come in (the driver is
    its only writer). :meth:`done` is the keys recorded with status "done"; a torn last line is ignored."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def rows(self) -> list[dict[str, Any]]:
        if not self.path.is_file():
            return []
        rows = []
        for line in self.path.read_text(encoding="utf-8").splitlines():
            try:
                rows.append(json.loads(line))
            except ValueError:
                continue  # an interrupted write; that pair runs again
        return rows

    def done(self) -> set[str]:
        return {r["key"] for r in self.rows() if r.get("status") == "done"}

    def open(self):
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            handle = open(self.path, "a", encoding="utf-8")
            if handle.tell() > 0:
                with open(self.path, "rb") as f:
                    f.seek(-1, os.SEEK_END)
                    if f.read(1) != b"\n":  # a line torn by an interrupted run: start a new one
                        handle.write("\n")
            return handle
        except OSError as exc:
            raise OutputError(f"cannot write the manifest {str(self.path)!r}: {exc.strerror or exc}") from None

    @staticmethod
    def write(handle, row: dict[str, Any]) -> None:
        handle.write(json.dumps(row, sort_keys=True) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def task_row(task: PairTask | BagTask) -> dict[str, Any]:
    return asdict(task)
