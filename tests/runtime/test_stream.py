"""StereoStream: submit never blocks, the newest pair wins, results carry their stamps, counters add up.

The engine is a fake that blocks until the test releases it, so the tests assert order and counts,
never timings."""

from __future__ import annotations

import queue
import threading

import pytest

from dtd_runtime.errors import InputError, UsageError
from dtd_runtime.stream import StereoStream

WAIT = 10.0  # s: only a failing test waits this long


class GatedEngine:
    """predict(left, right) -> ("done", left) once the test calls release(); ``calls`` lists the lefts in order."""

    def __init__(self, fail_on=()):
        self.calls = []
        self.started: queue.Queue = queue.Queue()
        self._go = threading.Semaphore(0)
        self.fail_on = set(fail_on)

    def predict(self, left, right):
        self.calls.append(left)
        self.started.put(left)
        assert self._go.acquire(timeout=WAIT), "the test never released the engine"
        if left in self.fail_on:
            raise InputError(f"pair {left} is bad")
        return ("done", left)

    def release(self, n=1):
        for _ in range(n):
            self._go.release()

    def next_started(self):
        return self.started.get(timeout=WAIT)


def _balanced(stats):
    return stats.received == stats.done + stats.failed + stats.dropped + stats.pending + stats.running


def test_submit_returns_while_the_engine_is_busy():
    engine = GatedEngine()
    with StereoStream(engine) as stream:
        stream.submit(0, 0, stamp=100)
        assert engine.next_started() == 0  # the worker is inside predict, blocked
        for i in range(1, 20):  # would hang here if submit waited for the engine
            stream.submit(i, i, stamp=100 + i)
        s = stream.stats()
        assert (s.received, s.running, s.pending, s.dropped, s.done) == (20, 1, 1, 18, 0) and _balanced(s)
        engine.release(2)
        assert stream.wait_idle(WAIT)


def test_a_waiting_pair_is_replaced_by_a_newer_one_and_the_newest_runs_next():
    engine = GatedEngine()
    with StereoStream(engine) as stream:
        stream.submit("a", None, stamp=1)
        assert engine.next_started() == "a"
        for name, stamp in (("b", 2), ("c", 3), ("d", 4)):
            stream.submit(name, None, stamp=stamp)
        engine.release()  # "a" finishes; the worker goes straight on to "d", no submit needed
        assert engine.next_started() == "d"
        engine.release()
        assert stream.wait_idle(WAIT)
        results = stream.drain()
    assert engine.calls == ["a", "d"]
    assert [(r.result, r.stamp) for r in results] == [(("done", "a"), 1), (("done", "d"), 4)]
    s = stream.stats()
    assert (s.received, s.done, s.dropped, s.pending, s.running) == (4, 2, 2, 0, 0) and _balanced(s)


def test_the_worker_is_never_idle_while_a_pair_waits():
    engine = GatedEngine()
    with StereoStream(engine) as stream:
        for round_ in range(5):
            stream.submit(f"x{round_}", None)
            if round_ == 0:
                assert engine.next_started() == "x0"
            else:  # submitted while the previous pair runs: it starts the moment that one is released
                engine.release()
                assert engine.next_started() == f"x{round_}"
            s = stream.stats()
            assert s.running == 1 and s.pending == 0 and _balanced(s)
        engine.release()
        assert stream.wait_idle(WAIT)
    assert engine.calls == [f"x{i}" for i in range(5)] and stream.stats().dropped == 0


def test_results_carry_stamp_payload_and_times_by_callback():
    engine = GatedEngine()
    got = []
    done = threading.Event()

    def on_result(r):
        got.append(r)
        if len(got) == 2:
            done.set()

    with StereoStream(engine, on_result=on_result) as stream:
        stream.submit("l0", "r0", stamp=10, payload={"header": 0})
        assert engine.next_started() == "l0"
        stream.submit("l1", "r1", stamp=11, payload={"header": 1})
        engine.release(2)
        assert done.wait(WAIT)
    assert stream.poll() is None  # with a callback nothing waits for poll
    assert [(r.stamp, r.result, r.payload) for r in got] == [(10, ("done", "l0"), {"header": 0}),
                                                             (11, ("done", "l1"), {"header": 1})]
    for r in got:
        assert r.submitted <= r.started <= r.finished <= r.delivered
        assert r.age_s == pytest.approx(r.wait_s + r.inference_s + (r.delivered - r.finished))


def test_an_error_is_that_pairs_result_and_the_worker_goes_on():
    engine = GatedEngine(fail_on={"bad"})
    with StereoStream(engine) as stream:
        stream.submit("bad", None, stamp=1)
        assert engine.next_started() == "bad"
        engine.release()
        first = stream.poll(timeout=WAIT)
        stream.submit("good", None, stamp=2)
        engine.release()
        second = stream.poll(timeout=WAIT)
    assert isinstance(first.error, InputError) and first.result is None and not first.ok
    assert second.ok and second.result == ("done", "good")
    s = stream.stats()
    assert (s.done, s.failed) == (1, 1) and _balanced(s)


def test_a_failing_callback_does_not_end_the_stream():
    engine = GatedEngine()
    calls = []

    def on_result(r):
        calls.append(r.seq)
        raise RuntimeError("consumer bug")

    with StereoStream(engine, on_result=on_result) as stream:
        for i in range(3):
            stream.submit(i, i)
            engine.release()
            assert stream.wait_idle(WAIT)
    assert calls == [0, 1, 2] and stream.stats().done == 3


def test_queue_policy_keeps_order_and_drops_the_oldest_when_full():
    engine = GatedEngine()
    with StereoStream(engine, policy="queue", max_pending=2) as stream:
        stream.submit(0, None)
        assert engine.next_started() == 0
        for i in (1, 2, 3, 4):
            stream.submit(i, None)  # 1 and 2 are dropped, 3 and 4 wait in order
        engine.release(3)
        assert stream.wait_idle(WAIT)
    assert engine.calls == [0, 3, 4]
    s = stream.stats()
    assert (s.received, s.done, s.dropped) == (5, 3, 2) and _balanced(s)


def test_close_finishes_the_running_pair_and_leaves_no_thread():
    engine = GatedEngine()
    before = threading.active_count()
    stream = StereoStream(engine, name="dtd-stream-test")
    stream.submit(1, 1)
    assert engine.next_started() == 1
    stream.submit(2, 2)
    closer = threading.Thread(target=stream.close, kwargs={"drop_pending": True})
    closer.start()
    engine.release()
    closer.join(WAIT)
    assert not closer.is_alive()
    assert not any(t.name == "dtd-stream-test" for t in threading.enumerate())
    assert threading.active_count() == before
    assert engine.calls == [1]  # the waiting pair was dropped, not run
    s = stream.stats()
    assert (s.done, s.dropped, s.pending, s.running) == (1, 1, 0, 0) and _balanced(s)
    with pytest.raises(UsageError, match="closed"):
        stream.submit(3, 3)
    stream.close()  # idempotent
    assert stream.poll(timeout=None).seq == 0  # what was done can still be collected


def test_concurrent_submitters_keep_the_counters_balanced():
    class Instant:
        def predict(self, left, right):
            return left

    with StereoStream(Instant()) as stream:
        def feed(k):
            for i in range(200):
                stream.submit((k, i), None)

        threads = [threading.Thread(target=feed, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(WAIT)
        assert stream.wait_idle(WAIT)
        s = stream.stats()
    assert s.received == 800 and s.done + s.dropped == 800 and s.failed == 0 and _balanced(s)
    assert s.latency_p50 <= s.latency_p90 <= s.latency_max and s.age_p50 <= s.age_p90


@pytest.mark.parametrize("kwargs, message", [
    ({"policy": "newest"}, "expected one of latest, queue"),
    ({"policy": "latest", "max_pending": 3}, "goes with policy='queue'"),
    ({"policy": "queue", "max_pending": 0}, ">= 1"),
    ({"max_results": 0}, ">= 1"),
])
def test_bad_settings(kwargs, message):
    with pytest.raises(UsageError, match=message):
        StereoStream(GatedEngine(), **kwargs)


def test_needs_an_engine_or_a_run_function():
    with pytest.raises(UsageError, match="exactly one"):
        StereoStream()
    with pytest.raises(UsageError, match="no predict"):
        StereoStream(object())
    with StereoStream(run=lambda left, right, payload: (left, payload)) as stream:
        stream.submit(1, 2, payload="p")
        assert stream.poll(timeout=WAIT).result == (1, "p")
