"""Where a benchmark writes its record: ``benchmarks/results/<kind>_<machine>_<date>.json`` unless told."""

from __future__ import annotations

import json
import logging
from datetime import date
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
log = logging.getLogger("benchmarks")


def write_record(record: dict, kind: str, path: str | Path | None = None) -> Path:
    """Write ``record`` as JSON to ``path`` or, without one, to the default name for ``kind`` on this machine."""
    from dtd_runtime.bench import machine_slug

    out = Path(path) if path else RESULTS / f"{kind}_{machine_slug()}_{date.today().isoformat()}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1) + "\n")
    log.info("wrote %s", out)
    return out
