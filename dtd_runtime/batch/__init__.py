"""``dtd-batch``: many pairs, folders and bags on a Ray cluster, one StereoDepth per actor (our addition).

:func:`~dtd_runtime.batch.plan.expand` turns inputs into tasks, :func:`~dtd_runtime.batch.run.run_plan`
runs them on Ray Data (extra ``[ray]``), recording each pair in ``manifest.jsonl``.
"""

from dtd_runtime.batch.plan import MANIFEST, BagTask, BatchInput, Manifest, PairTask, Plan, expand, parse_inputs_file
from dtd_runtime.batch.run import BatchSummary, require_ray, run_plan

__all__ = ["MANIFEST", "BagTask", "BatchInput", "BatchSummary", "Manifest", "PairTask", "Plan", "expand",
           "parse_inputs_file", "require_ray", "run_plan"]
