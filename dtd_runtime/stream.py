"""A non-blocking stream around :class:`~dtd_runtime.stereo.StereoDepth`: cameras at 10-30 Hz, a network at ~1 Hz
(our addition, not the authors').

:class:`StereoStream` takes pairs with their stamps without blocking the caller and runs them on
one worker thread of its own. With the policy ``"latest"`` (the default) at most one pair waits:
a newer pair replaces it (the older one is counted as dropped), so the worker always starts on
the newest pair as soon as it is free and the age of a result stays below one inference plus
the time a pair waits, however long the run. ``"queue"`` keeps up to ``max_pending`` pairs in
order and drops the oldest when full.

Results carry the pair's stamp and payload, the inference time and the age at delivery (seconds
since :meth:`StereoStream.submit`); they go to ``on_result`` (called on the worker thread) or
wait for :meth:`StereoStream.poll`. An error in one pair (a :class:`~dtd_runtime.errors.DTDError`
or any exception of the engine) is that pair's result, never the worker's end.

    with StereoStream(StereoDepth(model="dtd.onnx", calibration=calib)) as stream:
        for stamp, left, right in camera:           # returns at once
            stream.submit(left, right, stamp=stamp)
            for r in stream.drain():                 # or on_result=callback
                use(r.stamp, r.result.depth)
        print(stream.stats())
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Deque

import numpy as np

from dtd_runtime.errors import UsageError

log = logging.getLogger(__name__)

POLICIES = ("latest", "queue")
#: how many recent latencies and ages the percentiles are taken over
WINDOW = 1000


@dataclass(frozen=True)
class StreamResult:
    """One pair's outcome. Times in seconds of ``time.monotonic``; ``result`` is the engine's (a
    :class:`~dtd_runtime.stereo.StereoResult` for StereoDepth) or None when ``error`` is set."""

    seq: int  # submission number, from 0
    stamp: Any  # as given to submit (e.g. a ROS header stamp in ns)
    payload: Any  # as given to submit (e.g. the header and calibration to publish with)
    result: Any
    error: BaseException | None
    submitted: float
    started: float
    finished: float
    delivered: float

    @property
    def ok(self) -> bool:
        return self.error is None

    @property
    def inference_s(self) -> float:
        """Time the engine took on this pair."""
        return self.finished - self.started

    @property
    def wait_s(self) -> float:
        """Time the pair waited for the worker."""
        return self.started - self.submitted

    @property
    def age_s(self) -> float:
        """Age at delivery: from submit to the moment the result was handed on (to ``on_result``, or
        made available to :meth:`StereoStream.poll`)."""
        return self.delivered - self.submitted


@dataclass(frozen=True)
class StreamStats:
    """Counters (``received == done + failed + dropped + pending + running``) and percentiles in seconds
    over the last :data:`WINDOW` results (nan before the first)."""

    received: int
    dropped: int
    done: int
    failed: int
    pending: int
    running: int
    latency_p50: float
    latency_p90: float
    latency_max: float
    age_p50: float
    age_p90: float

    def to_dict(self) -> dict[str, float | int]:
        return dict(self.__dict__)


def _percentile(values: Deque[float], q: float) -> float:
    return float(np.percentile(np.fromiter(values, float), q)) if values else float("nan")


@dataclass
class _Pending:
    seq: int
    left: Any
    right: Any
    stamp: Any
    payload: Any
    submitted: float


@dataclass
class _State:
    received: int = 0
    dropped: int = 0
    done: int = 0
    failed: int = 0
    running: int = 0
    latency: Deque[float] = field(default_factory=lambda: collections.deque(maxlen=WINDOW))
    age: Deque[float] = field(default_factory=lambda: collections.deque(maxlen=WINDOW))


class StereoStream:
    """Pairs in without blocking, results out with their stamps, on one worker thread (module docstring).

    ``engine``: anything with ``predict(left, right)`` (a StereoDepth), or give ``run``: a callable
    ``run(left, right, payload) -> result`` used instead (e.g. rectify with the pair's own
    calibration first). ``policy``: ``"latest"`` or ``"queue"`` (``max_pending`` pairs, the oldest
    dropped when full). ``on_result``: called with each :class:`StreamResult` on the worker thread
    (an exception it raises is logged and counted, the worker goes on); without it results wait
    for :meth:`poll` / :meth:`drain`, at most ``max_results`` of them (the oldest go first).
    Thread-safe: submit, poll and stats may be called from any thread.
    """

    def __init__(self, engine: Any = None, *, run: Callable[[Any, Any, Any], Any] | None = None,
                 policy: str = "latest", max_pending: int = 1, on_result: Callable[[StreamResult], None] | None = None,
                 max_results: int = 64, name: str = "dtd-stream") -> None:
        if policy not in POLICIES:
            raise UsageError(f"policy={policy!r}, expected one of {', '.join(POLICIES)}")
        if (engine is None) == (run is None):
            raise UsageError("give exactly one of engine (with predict(left, right)) or run(left, right, payload)")
        if engine is not None and not callable(getattr(engine, "predict", None)):
            raise UsageError(f"engine {type(engine).__name__} has no predict(left, right)")
        if not isinstance(max_pending, int) or isinstance(max_pending, bool) or max_pending < 1:
            raise UsageError(f"max_pending={max_pending!r}, expected a whole number >= 1")
        if policy == "latest" and max_pending != 1:
            raise UsageError("policy='latest' keeps one waiting pair: max_pending goes with policy='queue'")
        if not isinstance(max_results, int) or isinstance(max_results, bool) or max_results < 1:
            raise UsageError(f"max_results={max_results!r}, expected a whole number >= 1")
        self._run = run if run is not None else (lambda left, right, payload: engine.predict(left, right))
        self.policy, self.max_pending = policy, max_pending
        self._on_result = on_result
        self._pending: Deque[_Pending] = collections.deque()
        self._results: Deque[StreamResult] = collections.deque(maxlen=max_results)
        self._state = _State()
        self._seq = 0
        self._closed = False
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._work, name=name, daemon=True)
        self._thread.start()

    # ---- the caller's side
    def submit(self, left: Any, right: Any, *, stamp: Any = None, payload: Any = None) -> int:
        """Hand a pair to the worker and return its number at once; with ``"latest"`` a pair still waiting
        is dropped for it. UsageError once the stream is closed."""
        now = time.monotonic()
        with self._cond:
            if self._closed:
                raise UsageError("the stream is closed: submit before close()")
            seq = self._seq
            self._seq += 1
            self._state.received += 1
            while len(self._pending) >= self.max_pending:
                self._pending.popleft()
                self._state.dropped += 1
            self._pending.append(_Pending(seq, left, right, stamp, payload, now))
            self._cond.notify_all()
        return seq

    def poll(self, timeout: float | None = 0.0) -> StreamResult | None:
        """The oldest undelivered result, waiting up to ``timeout`` s for one (None: until there is one or
        the stream is closed and idle); None when there is none."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self._results:
                if self._closed and not self._pending and not self._state.running:
                    return None
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cond.wait(left)
            return self._results.popleft()

    def drain(self) -> list[StreamResult]:
        """Every result waiting now, oldest first (does not wait)."""
        with self._cond:
            out = list(self._results)
            self._results.clear()
            return out

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Wait until no pair is waiting or running; False when ``timeout`` ran out first."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._pending or self._state.running:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def stats(self) -> StreamStats:
        with self._cond:
            s = self._state
            return StreamStats(received=s.received, dropped=s.dropped, done=s.done, failed=s.failed,
                               pending=len(self._pending), running=s.running,
                               latency_p50=_percentile(s.latency, 50), latency_p90=_percentile(s.latency, 90),
                               latency_max=_percentile(s.latency, 100), age_p50=_percentile(s.age, 50), age_p90=_percentile(s.age, 90))

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self, *, drop_pending: bool = False, timeout: float | None = None) -> None:
        """Stop taking pairs, finish the running one (and the waiting ones unless ``drop_pending``), join the
        worker. Idempotent."""
        with self._cond:
            self._closed = True
            if drop_pending:
                self._state.dropped += len(self._pending)
                self._pending.clear()
            self._cond.notify_all()
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.warning("%s: the worker is still running a pair after %.1f s", self._thread.name, timeout)

    def __enter__(self) -> "StereoStream":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close(drop_pending=exc[0] is not None)

    # ---- the worker
    def _next(self) -> _Pending | None:
        with self._cond:
            while not self._pending:
                if self._closed:
                    return None
                self._cond.wait()
            item = self._pending.pop() if self.policy == "latest" else self._pending.popleft()
            self._state.running += 1
            return item

    def _work(self) -> None:
        while (item := self._next()) is not None:
            started = time.monotonic()
            result, error = None, None
            try:
                result = self._run(item.left, item.right, item.payload)
            except Exception as exc:  # noqa: BLE001 - one pair's failure is that pair's result
                error = exc
            finished = time.monotonic()
            out = StreamResult(seq=item.seq, stamp=item.stamp, payload=item.payload, result=result, error=error,
                               submitted=item.submitted, started=started, finished=finished, delivered=finished)
            item = None  # the images are not kept past their result
            if self._on_result is not None:
                try:
                    self._on_result(out)
                except Exception:  # noqa: BLE001 - the callback's failure must not end the stream
                    log.exception("on_result failed for pair %d", out.seq)
            with self._cond:
                s = self._state
                s.running -= 1
                if out.error is None:
                    s.done += 1
                else:
                    s.failed += 1
                s.latency.append(out.inference_s)
                s.age.append(out.delivered - out.submitted)
                if self._on_result is None:
                    self._results.append(out)
                self._cond.notify_all()
