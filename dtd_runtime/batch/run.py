"""``dtd-batch``'s pipeline on Ray Data (extra ``[ray]``; our addition, not the authors').

Pairs go through three stages, one Ray Data dataset:

1. ``map`` tasks read and decode both images (:func:`_decode`), fused by Ray Data into the actors of stage 2
   (the same remote arguments), so that decoded images stay in the actor's process;
2. an actor pool of ``workers`` actors runs StereoDepth, one engine per actor, the model loaded
   once per actor, ``threads`` CPUs each (:class:`_Predict`);
3. ``map`` tasks encode the outputs (the bytes ``dtd-infer`` writes for that pair) and write them
   under a temporary name, then rename (:func:`_write`).

The driver appends one manifest line per result as it streams in (it is the manifest's only
writer, so a pair is recorded once even when Ray reran a task). Ray restarts a lost actor and
reruns its tasks (Ray Data's defaults for actor pools: ``max_restarts=-1``, ``max_task_retries=-1``);
files are written atomically, so a rerun writes the same bytes again and a killed write leaves
none. A bag is split into frame ranges (:mod:`dtd_runtime.ros.parts`): a task plans its parts, an actor
pool of ``workers`` engines runs them (:class:`_BagEngine`, restarted with its calls retried), and a task
merges them into the bag ``process_bag`` writes, once all of its parts are in.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from dtd_runtime.batch.plan import MANIFEST, Manifest, Plan, task_row
from dtd_runtime.errors import DTDError, InputError, OutputError, UsageError, require_extra

log = logging.getLogger(__name__)

#: logical CPUs of a write task (or a bag's planning and merging): they must fit beside engines that hold
#: every CPU of a machine
IO_CPUS = 0.25


@dataclass(frozen=True)
class BatchSummary:
    """What a run did: pairs done, failed, skipped (already done in the manifest); seconds; per worker."""

    done: int
    failed: int
    skipped: int
    seconds: float
    per_worker: Mapping[str, int] = field(default_factory=dict)
    #: exit codes of the failed pairs (dtd-infer's: 3 input, 4 calibration, ...)
    failure_codes: tuple[int, ...] = ()
    manifest: str = ""

    @property
    def pairs_per_s(self) -> float:
        return self.done / self.seconds if self.seconds > 0 else float("nan")

    def line(self) -> str:
        workers = ", ".join(f"{w}: {n}" for w, n in sorted(self.per_worker.items()))
        per = self.pairs_per_s / max(len(self.per_worker), 1)
        return (f"dtd-batch: {self.done} pairs done, {self.failed} failed, {self.skipped} skipped (already done); "
                f"{self.pairs_per_s:.3f} pairs/s overall, {per:.3f} per worker ({workers or 'none'}); "
                f"manifest {self.manifest}")


def require_ray() -> Any:
    return require_extra("ray", "dtd-batch", "ray")


def init_ray(address: str | None, num_cpus: int | None) -> None:
    """Connect to ``address`` (``auto``, ``ray://HOST:PORT``) or start a local cluster; Ray's logs stay off stdout."""
    ray = require_ray()
    if ray.is_initialized():
        return
    os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "fatal")  # Ray's C++ core logs, before it starts
    kwargs: dict[str, Any] = dict(log_to_driver=False, logging_level=logging.WARNING, configure_logging=True)
    if address:
        ray.init(address=address, **kwargs)
    else:
        # "local": a new cluster of its own, even where `ray start` left one (ray.init() would join that)
        ray.init(address="local", num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, **kwargs)
    from ray.data import DataContext

    ctx = DataContext.get_current()
    ctx.enable_progress_bars = False
    ctx.print_on_execution_start = False
    ctx.verbose_stats_logs = False
    logging.getLogger("ray.data").setLevel(logging.ERROR)


# ---- the three stages (module level: Ray pickles them by reference)
def _decode(row: dict[str, Any], max_pixels: int) -> dict[str, Any]:
    from dtd_runtime.io.image import read_image

    row = dict(row)
    try:
        row["left_img"] = read_image(row["left"], max_pixels=max_pixels)
        row["right_img"] = read_image(row["right"], max_pixels=max_pixels)
        row["error"], row["code"] = "", 0
    except DTDError as exc:
        row["left_img"] = row["right_img"] = np.zeros((1, 1), np.uint8)
        row["error"], row["code"] = str(exc), exc.exit_code
    return row


class _Predict:
    """One StereoDepth per actor, built once from ``engine`` (StereoDepth's keyword arguments)."""

    def __init__(self, engine: Mapping[str, Any], keep_rgb: bool = True) -> None:
        from dtd_runtime.stereo import StereoDepth

        self.engine = StereoDepth(**engine)
        self.keep_rgb = keep_rgb  # the left image goes on to the writer only for a PLY's colours
        self.worker = _worker()

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out: dict[str, list] = {k: list(v) for k, v in batch.items() if k not in ("left_img", "right_img")}
        for name in ("disparity", "mask", "depth", "left_rgb", "latency", "worker"):
            out[name] = []
        for i in range(len(batch["key"])):
            result, latency = None, 0.0
            if not batch["error"][i]:
                t0 = time.perf_counter()
                try:
                    result = self.engine.predict(batch["left_img"][i], batch["right_img"][i])
                except DTDError as exc:
                    out["error"][i], out["code"][i] = str(exc), exc.exit_code
                latency = time.perf_counter() - t0
            empty = np.zeros((1, 1), np.float32)
            out["disparity"].append(result.disparity if result is not None else empty)
            out["mask"].append(result.mask if result is not None else empty.astype(bool))
            out["depth"].append(result.depth if result is not None and result.depth is not None else empty)
            out["left_rgb"].append(result.left_rgb if result is not None and self.keep_rgb
                                   else np.zeros((1, 1, 3), np.float32))
            out["latency"].append(latency)
            out["worker"].append(self.worker)
        return {k: _column(v) for k, v in out.items()}


def _column(values: list) -> Any:
    """A batch column: a numpy array for scalars and strings, an object array for arrays of any shape."""
    if values and isinstance(values[0], np.ndarray):
        col = np.empty(len(values), dtype=object)
        col[:] = values
        return col
    return np.asarray(values)


def _write(row: dict[str, Any], save: Sequence[str], calibration: Any, ply_binary: bool) -> dict[str, Any]:
    from dtd_runtime.io.files import write_files_atomic
    from dtd_runtime.io.outputs import encode_outputs

    rec = {k: _plain(row[k]) for k in ("key", "input", "left", "right", "stem", "out_dir", "worker", "latency")}
    rec.update(stamp=None, files=[], status="failed", error=_plain(row["error"]), exit_code=int(row["code"]))
    if row["error"]:
        return rec
    depth = row["depth"] if calibration is not None else None
    result = SimpleNamespace(disparity=row["disparity"], mask=row["mask"].astype(bool), depth=depth,
                             left_rgb=row["left_rgb"])
    try:
        files = encode_outputs(row["stem"], result, save, calibration, ply_binary=ply_binary)
        out = Path(row["out_dir"])
        out.mkdir(parents=True, exist_ok=True)
        write_files_atomic({out / name: data for name, data in files.items()})
    except DTDError as exc:
        rec.update(error=str(exc), exit_code=exc.exit_code)
        return rec
    rec.update(files=sorted(files), status="done", exit_code=0)
    return rec


def _plain(value: Any) -> Any:
    return value.item() if isinstance(value, np.generic) else value


def _worker() -> str:
    import socket

    return f"{socket.gethostname()}:{os.getpid()}"


def _plan_bag(task: dict[str, Any], bag_options: Mapping[str, Any], part_pairs: int | None, workers: int) -> Any:
    """The bag's parts (:func:`dtd_runtime.ros.parts.plan_parts`), or the manifest row of a bag that cannot run."""
    from dtd_runtime.ros.parts import plan_parts

    try:
        Path(task["out"]).parent.mkdir(parents=True, exist_ok=True)
        return plan_parts(task["bag"], task["out"], part_pairs=part_pairs, spread=workers, **bag_options)
    except (DTDError, OSError) as exc:
        return _bag_failed(task, exc)


def _bag_failed(task: Mapping[str, Any], exc: BaseException) -> dict[str, Any]:
    code = exc.exit_code if isinstance(exc, DTDError) else OutputError.exit_code
    return _failed_row(task, str(exc), code)


def _failed_row(task: Mapping[str, Any], error: str, code: int) -> dict[str, Any]:
    return {**task, "kind": "bag", "worker": _worker(), "stamp": None, "files": [], "status": "failed",
            "error": error, "exit_code": code, "latency": 0.0}


class _BagEngine:
    """An actor with one StereoDepth that runs parts of bags (:func:`dtd_runtime.ros.parts.run_part`)."""

    def __init__(self, engine: Mapping[str, Any]) -> None:
        from dtd_runtime.stereo import StereoDepth

        self.engine = StereoDepth(**{**engine, "calibration": None})  # a bag: --calib or its camera_info

    def run(self, parts: Any, index: int, key: str) -> dict[str, Any]:
        from dtd_runtime.ros.parts import run_part

        try:
            r = run_part(parts, index, self.engine, _worker())
        except DTDError as exc:
            return {"key": key, "error": str(exc), "exit_code": exc.exit_code}
        return {"key": key, "error": "", "pairs": r.pairs_done + r.skipped, "wall": r.wall_s}


def _merge_bag(task: dict[str, Any], parts: Any, wall_s: float) -> list[dict[str, Any]]:
    """The output bag from its parts: one manifest row per pair, then the bag's own row."""
    from dtd_runtime.ros.parts import merge_parts

    t0 = time.perf_counter()
    try:
        summary, pairs = merge_parts(parts, wall_s)
    except DTDError as exc:
        return [_bag_failed(task, exc)]
    rows = [{"key": f"{task['key']}@{p['bag_time']}", "kind": "bag-pair", "input": task["input"], "bag": task["bag"],
             "stamp": p["stamp_ns"] / 1e9, "files": [task["out"]] if p["status"] == "done" else [],
             "status": p["status"], "error": p["error"], "exit_code": p["exit_code"], "latency": p["latency"],
             "worker": p["worker"]} for p in pairs]
    rows.append({**task, "kind": "bag", "worker": _worker(), "stamp": None, "files": [task["out"]], "status": "done",
                 "error": "", "exit_code": 0, "latency": time.perf_counter() - t0, "pairs_done": summary.pairs_done,
                 "skipped": [s.reason for s in summary.skipped], "summary": summary.lines()[0]})
    return rows


def _run_bags(ray: Any, bags: Sequence[Any], plans: Mapping[str, Any], engine: Mapping[str, Any], workers: int,
              threads: int, record: Callable[[dict[str, Any]], None],
              on_progress: Callable[[int, int], None] | None) -> None:
    """Every part of every bag on an actor pool of ``workers`` engines; a bag is merged once its parts are done."""
    from ray.util import ActorPool

    todo: dict[str, tuple[dict[str, Any], Any]] = {}
    for task in bags:
        row = task_row(task)
        parts = ray.get(plans[task.key])
        if isinstance(parts, dict):  # the bag could not be planned
            record(parts)
            continue
        todo[task.key] = row, parts
        if on_progress is not None:
            on_progress(0, sum(len(p.lefts) for p in parts.parts) - 1)  # the bag counted as one pair so far
    if not todo:
        return
    n_parts = sum(len(p.parts) for _, p in todo.values())
    actor = ray.remote(num_cpus=threads, max_restarts=-1, max_task_retries=-1)(_BagEngine)
    pool = ActorPool([actor.remote(engine) for _ in range(min(workers, n_parts))])
    refs = {key: ray.put(parts) for key, (_, parts) in todo.items()}
    left = {key: len(parts.parts) for key, (_, parts) in todo.items()}
    wall = dict.fromkeys(todo, 0.0)
    failed: dict[str, dict[str, Any]] = {}  # the first failed part of a bag: the bag fails, as in process_bag
    for key, (_, parts) in todo.items():
        for k in range(len(parts.parts)):
            pool.submit(lambda a, v: a.run.remote(*v), (refs[key], k, key))
    merges = []
    while pool.has_next():
        result = pool.get_next_unordered()
        key = result["key"]
        row, parts = todo[key]
        left[key] -= 1
        if result["error"]:
            failed.setdefault(key, result)
        else:
            wall[key] += result["wall"]
            if on_progress is not None:
                on_progress(result["pairs"], 0)
        if left[key] == 0:
            if key in failed:
                record(_failed_row(row, failed[key]["error"], failed[key]["exit_code"]))
                shutil.rmtree(parts.parts_dir, ignore_errors=True)
            else:
                merges.append(ray.remote(num_cpus=IO_CPUS, max_retries=3)(_merge_bag).remote(row, refs[key], wall[key]))
    for ref in merges:
        for row in ray.get(ref):
            record(row)


# ---- the driver
def pair_dataset(rows: Sequence[Mapping[str, Any]], *, engine: Mapping[str, Any], save: Sequence[str],
                 calibration: Any, workers: int, threads: int, max_pixels: int, ply_binary: bool) -> Any:
    """The Ray Data dataset of the three stages (module docstring) over pair ``rows`` (:func:`task_row`)."""
    import ray

    ds = ray.data.from_items(list(rows), override_num_blocks=max(1, len(rows)))
    # the actors' CPUs: Ray Data fuses the decode into the actor stage (remote arguments alike), so the
    # decoded images never cross the object store
    ds = ds.map(_decode, fn_kwargs={"max_pixels": max_pixels}, num_cpus=threads)
    ds = ds.map_batches(_Predict, batch_size=1, compute=ray.data.ActorPoolStrategy(size=workers),
                        num_cpus=threads, fn_constructor_kwargs={"engine": engine, "keep_rgb": "ply" in save},
                        batch_format="numpy")
    return ds.map(_write, fn_kwargs={"save": tuple(save), "calibration": calibration, "ply_binary": ply_binary},
                  num_cpus=IO_CPUS)


def run_plan(plan: Plan, out_dir: Path, *, engine: Mapping[str, Any], save: Sequence[str], calibration: Any = None,
             workers: int = 1, threads: int = 2, address: str | None = None, max_pixels: int,
             ply_binary: bool = True, bag_options: Mapping[str, Any] | None = None, part_pairs: int | None = None,
             on_row: Callable[[dict[str, Any]], None] | None = None,
             on_progress: Callable[[int, int], None] | None = None) -> BatchSummary:
    """Run the plan's pairs (and bags, in parts of ``part_pairs`` pairs) on Ray, recording each in
    ``out_dir/manifest.jsonl``; pairs the manifest records as done are skipped, and bags it records as done.
    ``engine``: StereoDepth's keyword arguments (``threads`` is set here). ``on_row`` sees every manifest row
    as it is written; ``on_progress(done, more)``: pairs done, and pairs found in a bag beyond the one it
    was counted as (the CLI's progress bar)."""
    if workers < 1 or threads < 1:
        raise UsageError(f"--workers {workers} and --threads {threads} must be >= 1")
    manifest = Manifest(out_dir / MANIFEST)
    before = manifest.rows()
    done_before = {r["key"] for r in before if r.get("status") == "done"}
    pairs = [t for t in plan.pairs if t.key not in done_before]
    bags = [t for t in plan.bags if t.key not in done_before]
    bags_done = {t.key for t in plan.bags} - {t.key for t in bags}
    skipped = len(plan.pairs) - len(pairs) + sum(r.get("pairs_done", 0) for r in before
                                                   if r["key"] in bags_done and r.get("kind") == "bag")
    engine = {**engine, "threads": threads}
    # a local cluster gets a logical CPU beyond the engines' for the decode and write tasks
    init_ray(address, num_cpus=max(os.cpu_count() or 1, workers * threads) + 1)
    import ray

    seen: set[str] = set()
    per_worker: dict[str, int] = {}
    done = failed = 0
    codes: list[int] = []
    t0 = time.perf_counter()
    with manifest.open() as handle:
        def record(row: dict[str, Any]) -> None:
            nonlocal done, failed
            if row["key"] in seen:  # a rerun task's second result: already recorded
                return
            seen.add(row["key"])
            Manifest.write(handle, row)
            kind = row.get("kind")
            if row["status"] == "done" and kind != "bag":  # a bag's row follows its pairs' rows
                done += 1
                per_worker[row["worker"]] = per_worker.get(row["worker"], 0) + 1
            elif row["status"] != "done":
                failed += 1
                codes.append(row["exit_code"] or InputError.exit_code)
            if on_row is not None:
                on_row(row)
            if on_progress is not None and kind is None:
                on_progress(1, 0)
            elif on_progress is not None and kind == "bag" and row["status"] != "done":
                on_progress(1, 0)

        plans = {t.key: ray.remote(num_cpus=IO_CPUS, max_retries=3)(_plan_bag).remote(
            task_row(t), bag_options or {}, part_pairs, workers) for t in bags}
        if pairs:
            ds = pair_dataset([task_row(t) for t in pairs], engine=engine, save=save, calibration=calibration,
                              workers=workers, threads=threads, max_pixels=max_pixels, ply_binary=ply_binary)
            for row in ds.iter_rows():
                record(dict(row))
        _run_bags(ray, bags, plans, engine, workers, threads, record, on_progress)
    return BatchSummary(done=done, failed=failed, skipped=skipped, seconds=time.perf_counter() - t0,
                        per_worker=per_worker, failure_codes=tuple(codes), manifest=str(manifest.path))
