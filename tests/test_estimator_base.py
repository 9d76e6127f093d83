"""The pipeline's clock: run_estimator times each step call, the frame fetch and finish separately."""
from __future__ import annotations

import numpy as np

from app.core.estimator import Estimator, EstimatorResult, run_estimator


class _FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class _Counting(Estimator):
    """Each call advances a fake clock by a known amount, so the expected timings are exact."""

    kind = "counting"

    def __init__(self, clock: _FakeClock) -> None:
        super().__init__("counting")
        self.clock = clock
        self.seen: list[tuple[int, int]] = []

    def frames(self, sequence):
        for x in sequence:
            self.clock.t += 0.5  # fetch
            yield x

    def start(self, sequence) -> None:
        self.clock.t += 10.0

    def step(self, k: int, frame) -> None:
        self.clock.t += 1.0 + k
        self.seen.append((k, frame))

    def finish(self) -> EstimatorResult:
        self.clock.t += 100.0
        ks = np.array([k for k, _ in self.seen], dtype=float)
        return EstimatorResult(self.name, self.kind, ks, np.zeros((len(ks), 3)))


def test_run_estimator_times_each_call_separately():
    clock = _FakeClock()
    ticks = []
    r = run_estimator(_Counting(clock), [7, 8, 9], on_step=lambda: ticks.append(1), clock=clock)
    np.testing.assert_allclose(r.step_s, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(r.read_s, [0.5, 0.5, 0.5])
    assert r.finish_s == 100.0
    assert r.runtime_s == 10.0 + 1.5 + 6.0 + 100.0
    assert len(ticks) == 3


def test_run_is_run_estimator():
    clock = _FakeClock()
    est = _Counting(clock)
    r = est.run([4, 5])
    assert est.seen == [(0, 4), (1, 5)] and len(r.step_s) == 2
