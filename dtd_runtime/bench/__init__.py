"""``dtd-bench``'s library: latency of StereoDepth on this machine, with the machine named.

:func:`~dtd_runtime.bench.latency.benchmark` times ``StereoDepth.predict`` on a pair and
returns a :class:`~dtd_runtime.bench.latency.BenchReport`.
"""

from dtd_runtime.bench.latency import BenchReport, Timing, benchmark, machine_info, machine_slug, time_calls

__all__ = ["BenchReport", "Timing", "benchmark", "machine_info", "machine_slug", "time_calls"]
