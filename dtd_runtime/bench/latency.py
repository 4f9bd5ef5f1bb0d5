"""Latency measurement of the runtime: the whole ``StereoDepth.predict`` path and the bare session
(the onnxruntime session or OpenVINO infer request, ``run_graph``).

Used by ``dtd-bench`` and the scripts in ``benchmarks/``. Timings are wall-clock
(``time.perf_counter``) after warm-up runs; peak RSS is the process's high-water mark.
"""

from __future__ import annotations

import os
import platform
import resource
import statistics
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from typing import Any, Callable, Sequence

import numpy as np

from dtd_runtime.errors import UsageError


@dataclass(frozen=True)
class Timing:
    """Summary of N timed calls, seconds."""

    runs: int
    p50: float
    p90: float
    mean: float
    std: float
    min: float
    max: float

    @classmethod
    def of(cls, samples: list[float]) -> "Timing":
        if not samples:
            raise UsageError("no timed runs")
        s = sorted(samples)
        return cls(runs=len(s), p50=float(np.percentile(s, 50)), p90=float(np.percentile(s, 90)),
                   mean=statistics.fmean(s), std=statistics.pstdev(s), min=s[0], max=s[-1])


def time_calls(fn: Callable[[], Any], *, runs: int, warmup: int) -> Timing:
    """Call ``fn`` ``warmup`` times untimed, then ``runs`` times timed."""
    if runs < 1 or warmup < 0:
        raise UsageError(f"runs={runs} must be >= 1 and warmup={warmup} >= 0")
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return Timing.of(samples)


def peak_rss_mb() -> float:
    """High-water mark of this process's resident set, MiB.

    On Linux this is ``VmHWM`` of /proc/self/status, the peak of the current program image:
    ``ru_maxrss`` survives ``exec``, so a child started by a large parent would report at
    least the parent's size. Elsewhere ``ru_maxrss`` (macOS reports bytes, others KiB).
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024  # kB
    except (OSError, ValueError, IndexError):
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024) if platform.system() == "Darwin" else peak / 1024


def current_rss_mb() -> float:
    """Current resident set of this process, MiB (from /proc on Linux; peak elsewhere)."""
    try:
        with open("/proc/self/statm") as fh:
            pages = int(fh.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / (1024 * 1024)
    except (OSError, ValueError, IndexError):
        return peak_rss_mb()


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_slug() -> str:
    """Short machine name for result files, e.g. ``intel-xeon-processor-2c``."""
    import re

    name = re.sub(r"\((r|tm)\)", "", cpu_model().lower())
    name = re.sub(r"[^a-z0-9]+", "-", name).strip("-")[:40] or "cpu"
    return f"{name}-{os.cpu_count()}c"


def machine_info() -> dict[str, Any]:
    import onnxruntime

    from dtd_runtime.backends.openvino import openvino_version

    return {
        "cpu": cpu_model(),
        "cores_visible": os.cpu_count(),
        "machine": platform.machine(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "onnxruntime": onnxruntime.__version__,
        "openvino": openvino_version(),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def synthetic_pair(width: int, height: int, disparity: float = 8.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A textured uint8 RGB pair (H, W, 3) whose right view is the left shifted by ``disparity`` px (rounded)."""
    rng = np.random.default_rng(seed)
    d = int(round(disparity))
    base = rng.integers(0, 256, size=(height, width + d, 3), dtype=np.uint8)
    left = np.ascontiguousarray(base[:, :width])  # left x ...
    right = np.ascontiguousarray(base[:, d:d + width])  # ... is right x - d
    return left, right


@dataclass(frozen=True)
class BenchReport:
    model: str
    backend: str
    precision: str
    threads: int
    input_size: tuple[int, int]  # (width, height) fed to the network
    image_size: tuple[int, int]  # (width, height) given to predict
    predict: Timing
    session: Timing | None
    peak_rss_mb: float
    machine: dict[str, Any] = field(default_factory=dict)
    provider: str = ""  # onnxruntime execution provider that ran ("" for OpenVINO and SGM)
    #: with precision "fast": what it chose and its contract figures (dtd_runtime.fast.FastChoice.to_dict)
    fast: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def benchmark(model: str | None, *, backend: str | None = None, threads: int = 2, runs: int = 10, warmup: int = 2,
              left: np.ndarray | None = None, right: np.ndarray | None = None,
              precision: str = "fp32", providers: Sequence[Any] | None = None,
              cache_dir: str | os.PathLike | None = None, fast_contract: Any = None) -> BenchReport:
    """Time ``StereoDepth.predict`` (and, for a network backend, its bare inference call) on one pair.

    ``backend``/``precision``/``providers``/``cache_dir``/``fast_contract`` as for
    :class:`dtd_runtime.stereo.StereoDepth`; with ``precision="fast"`` the report's ``fast``
    says what was chosen.

    Without images, a synthetic pair at the network's input size (SGM: 320x192) is used.
    """
    from dtd_runtime.stereo import StereoDepth

    engine = StereoDepth(model=model, backend=backend, threads=threads, precision=precision, providers=providers,
                         cache_dir=cache_dir, fast_contract=fast_contract)
    if engine.network is not None:
        net_w, net_h = engine.network.input_size
    else:
        net_w, net_h = (left.shape[1], left.shape[0]) if left is not None else (320, 192)
    if left is None or right is None:
        left, right = synthetic_pair(net_w, net_h)
    predict = time_calls(lambda: engine.predict(left, right), runs=runs, warmup=warmup)
    session = None
    if engine.network is not None:
        network = engine.network
        feeds = {name: np.random.default_rng(i).random((1, 3, net_h, net_w), dtype=np.float32)
                 for i, name in enumerate(("left", "right"))}
        session = time_calls(lambda: network.run_graph(feeds), runs=runs, warmup=warmup)
    return BenchReport(model=str(model) if model else "", backend=engine.backend, precision=engine.precision,
                       threads=threads, input_size=(net_w, net_h), image_size=(left.shape[1], left.shape[0]),
                       predict=predict, session=session, peak_rss_mb=peak_rss_mb(), machine=machine_info(),
                       provider=engine.provider,
                       fast=None if engine.fast_choice is None else engine.fast_choice.to_dict())
