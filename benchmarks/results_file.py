"""Where a benchmark writes its record: ``benchmarks/results/<kind>_<machine>_<date>.json`` unless told."""

from __future__ import annotations

import json
import logging
import subprocess
from datetime import date
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
log = logging.getLogger("benchmarks")


def git_state(repo: Path = RESULTS.parents[1]) -> dict:
    """``{"commit": HEAD's sha, "dirty": uncommitted changes to tracked files}``; None values outside a git checkout."""
    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, timeout=30)
        except OSError:
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def write_record(record: dict, kind: str, path: str | Path | None = None) -> Path:
    """Write ``record`` as JSON to ``path`` or, without one, to the default name for ``kind`` on this machine,
    with the git commit it was measured at and whether the tree was dirty (``record["git"]``)."""
    from dtd_runtime.bench.latency import machine_slug

    record = {**record, "git": git_state()}
    out = Path(path) if path else RESULTS / f"{kind}_{machine_slug()}_{date.today().isoformat()}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1) + "\n")
    log.info("wrote %s", out)
    return out
