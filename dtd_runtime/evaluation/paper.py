"""The paper's published figures: Tables I (Oxford RobotCar night) and II (MS2 night) of Vankadari et
al., "Dusk Till Dawn", ICRA 2024, as printed (``paper_tables.json``, package data, with the BibTeX).

``dtd-eval --paper robotcar|ms2`` prints them under its own rows, labelled "published", in the same
columns (:data:`dtd_runtime.evaluation.metrics.METRIC_NAMES`; Table II published only abs_rel, rmse,
a1 and a3, the others are None), and its ``--json`` report carries them under their own key
``published``. Nothing here is computed: they are the paper's numbers, never mixed with ours.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

from dtd_runtime.errors import InputError, UsageError
from dtd_runtime.evaluation.metrics import METRIC_NAMES

#: the package's copy of the published tables (../shared/paper/dtd_icra2024_tables.json)
PAPER_TABLES_FILE = Path(__file__).with_name("paper_tables.json")
#: how the table's header line cites the paper (the BibTeX entry is in the JSON report)
CITATION = "Vankadari et al., ICRA 2024"
#: the tables of the paper: Table I and Table II
TABLES = ("robotcar", "ms2")
#: the settings the published rows were scored with (the paper's; dtd-eval's defaults)
PAPER_SETTINGS = {"min_depth": 1e-3, "max_depth": 50.0, "bins": 10, "aggregation": "dataset-bins"}


@dataclass(frozen=True)
class PublishedRow:
    """One printed row: ``metric`` "U" or "W", the method as the paper names it, and its values keyed
    by :data:`METRIC_NAMES` (None where the paper printed none)."""

    metric: str
    method: str
    values: Mapping[str, float | None]


@dataclass(frozen=True)
class PublishedTable:
    """One table of the paper: its caption, the citation and the rows (U rows, then W rows)."""

    name: str
    caption: str
    source: str
    bibtex: str
    code: str
    max_depth_m: float
    columns: tuple[str, ...]  # the metrics the paper printed, a subset of METRIC_NAMES
    rows: tuple[PublishedRow, ...]

    def to_dict(self) -> dict:
        """Plain JSON types, for the ``published`` key of dtd-eval's JSON report."""
        return {"table": self.name, "label": "published", "caption": self.caption, "source": self.source,
                "bibtex": self.bibtex, "code": self.code, "max_depth_m": self.max_depth_m,
                "columns": list(self.columns),
                "rows": [{"metric": r.metric, "method": r.method, "values": dict(r.values)} for r in self.rows]}


def published_table(name: str) -> PublishedTable:
    """Table ``name`` (one of :data:`TABLES`) of the paper; :class:`UsageError` for another name."""
    if name not in TABLES:
        raise UsageError(f"--paper {name!r}: expected one of {', '.join(TABLES)}")
    try:
        data = json.loads(PAPER_TABLES_FILE.read_text(encoding="utf-8"))
        table = data["tables"][name]
        columns = tuple(table["columns"])
        unknown = [c for c in columns if c not in METRIC_NAMES]
        if unknown:
            raise InputError(f"{PAPER_TABLES_FILE}: table {name!r} has columns {unknown} that are not metrics "
                             f"of dtd-eval ({', '.join(METRIC_NAMES)})")
        rows = []
        for row in table["rows"]:
            if len(row["values"]) != len(columns) or row["metric"] not in ("U", "W"):
                raise InputError(f"{PAPER_TABLES_FILE}: table {name!r}, row {row.get('method')!r}: expected U or W "
                                 f"and {len(columns)} values")
            given = dict(zip(columns, (float(v) for v in row["values"])))
            rows.append(PublishedRow(row["metric"], str(row["method"]), {k: given.get(k) for k in METRIC_NAMES}))
        return PublishedTable(name, table["caption"], data["source"], data["bibtex"], data["code"],
                              float(data["max_depth_m"]), columns, tuple(rows))
    except InputError:
        raise
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{PAPER_TABLES_FILE}: cannot read the published tables ({type(exc).__name__}: {exc})") from None
