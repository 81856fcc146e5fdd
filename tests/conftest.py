"""Shared fixtures: an isolated in-process ROS context, the recordings' folder, test layers."""

from __future__ import annotations

import contextlib
import heapq
import itertools
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from dp_sysid.recordings import cell_dir, missing_reason

ROOT = Path(__file__).resolve().parents[1]
# Above this share of CPU time taken by the VM's host, a failed real-time test is skipped as
# "not a real-time run".  Quiet days measure 0-1 %; the busy day that prompted this, 22-35 %
# (the bridge loop at SCHED_FIFO 50 then started up to 83 ms late).
MAX_HOST_STEAL = 0.05
#: Test layers (pyproject markers): each test has at least one; ``unit`` excludes the others.
LAYERS = ("unit", "closed_loop", "ros", "realtime")

# Nodes sharing a Context talk without discovery; nothing leaves the machine.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "OFF"
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))


def pytest_collection_modifyitems(config, items) -> None:
    """Refuse a test without a layer marker, or marked ``unit`` and a slower layer or ``data`` too."""
    bad = []
    for item in items:
        names = {m.name for m in item.iter_markers()}
        layers = names & set(LAYERS)
        if not layers or ("unit" in layers and (len(layers) > 1 or "data" in names)):
            bad.append(f"{item.nodeid} ({', '.join(sorted(names & {*LAYERS, 'data'})) or 'no layer'})")
    if bad:
        raise pytest.UsageError(f"each test needs 'unit' alone or one or more of {', '.join(LAYERS[1:])} "
                                f"(module pytestmark or @pytest.mark.<layer>; pyproject.toml): "
                                + "; ".join(bad))


@pytest.fixture
def ros():
    """A fresh rclpy Context for in-process executor tests."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def need_cell202() -> Path:
    """The cell-202 recordings (``dp_sysid.recordings``), or skip naming the missing path."""
    folder = cell_dir(202)
    reason = missing_reason(folder)
    if reason is not None:
        pytest.skip(reason)
    return folder


@contextlib.contextmanager
def unless_host_stole(steal, limit: float = MAX_HOST_STEAL) -> Iterator[None]:
    """Run a real-time test's assertions; if one fails while the host stole more than ``limit``
    of the CPU time (``dp_msgs_py.runtime.CpuSteal`` around the run), skip with the measured
    steal and the failure instead.  With the CPU delivered, a failure fails."""
    try:
        yield
    except AssertionError as e:
        f = steal.fraction
        if f is not None and f > limit:
            pytest.skip(f"not a real-time run: {steal.describe()} (limit {100 * limit:.0f} %); "
                        f"the failed check: {str(e).splitlines()[0][:400]}")
        raise


class VirtualClock:
    """Monotonic (s) and wall (ns) clocks that move only in ``sleep``: the bridge loop and the
    fake client on it run deterministically, independent of the machine's load.  ``call_at``
    and ``call_every`` run callbacks at their virtual time from inside ``sleep`` (a timer, or a
    watchdog thread polling)."""

    def __init__(self, t0_s: float = 1000.0) -> None:
        self.t = t0_s
        self._timers: list[tuple[float, int, Callable[[], None], float]] = []
        self._seq = itertools.count()

    def monotonic(self) -> float:
        return self.t

    def time_ns(self) -> int:
        return int(round(self.t * 1e9))

    def call_at(self, t_s: float, fn: Callable[[], None], every_s: float = 0.0) -> None:
        heapq.heappush(self._timers, (t_s, next(self._seq), fn, every_s))

    def call_every(self, period_s: float, fn: Callable[[], None]) -> None:
        self.call_at(self.t + period_s, fn, period_s)

    def sleep(self, d_s: float) -> None:
        end = self.t + max(float(d_s), 0.0)
        while self._timers and self._timers[0][0] <= end:
            t, _, fn, every = heapq.heappop(self._timers)
            self.t = max(self.t, t)
            if every > 0:
                self.call_at(t + every, fn, every)
            fn()
        self.t = max(self.t, end)
