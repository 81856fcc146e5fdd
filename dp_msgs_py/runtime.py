"""Node plumbing shared by every node: config dataclasses as ROS parameters, and ``run_nodes``.

``declare_dataclass`` declares a config dataclass's fields as ROS parameters with descriptors
from their ``dp_model.settings`` schema; ``watch_dataclass`` applies or refuses later
``set_parameters`` calls (validated by rebuilding the frozen config).

``run_nodes`` is the one way a node process runs: init, one events executor always spun with
a finite timeout (rclpy 7.1.6's EventsExecutor hangs otherwise), clean shutdown on Ctrl-C,
SIGTERM and ExternalShutdownException, with each node's ``on_shutdown()`` called while the
context is still valid (so a torque-owning node can publish zero first).

``set_timer_slack`` shortens the calling thread's timer slack (no privilege needed): its sleeps
end within about 10 us of their deadline instead of about 70 us.
``set_sched_slice`` asks the kernel (Linux 6.12+ EEVDF) for a short time slice for the calling
thread, so that it preempts CPU-bound work when it wakes (no privilege needed either; measured
and not used by the bridge, decision 0061).
``set_thread_priority`` gives the calling thread a real-time scheduling priority (the
CloudPendulum bridge's loop thread; on a machine shared with CPU-heavy work a normal-priority
200-400 Hz Python loop waits milliseconds for a core), ``restore_thread_priority`` undoes it.
``GcControl`` keeps the garbage collector out of a real-time loop (freeze + disable, collect
the young generations when the loop is idle; a full collection costs several control periods,
docs/decisions/0020-gc-off-the-control-path.md).
``CpuSteal`` measures the share of CPU time a virtual machine's host gave to other guests
over a span (``/proc/stat`` "steal"): no thread priority inside the guest gets that time back.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import os
import signal
import sys
import typing
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import rclpy
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.context import Context
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions

from dp_model import settings

C = TypeVar("C")


def _param_type(tp: Any, default: Any) -> Parameter.Type:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is bool or isinstance(default, bool):
        return Parameter.Type.BOOL
    if tp is int:
        return Parameter.Type.INTEGER
    if tp is float:
        return Parameter.Type.DOUBLE
    if tp is str:
        return Parameter.Type.STRING
    if origin in (list, tuple, Sequence) and args:
        inner = args[0]
        return {float: Parameter.Type.DOUBLE_ARRAY, int: Parameter.Type.INTEGER_ARRAY,
                str: Parameter.Type.STRING_ARRAY, bool: Parameter.Type.BOOL_ARRAY}[inner]
    raise TypeError(f"unsupported parameter type {tp!r}")


_INT64 = (-(2**63), 2**63 - 1)


def descriptor_for(cls: type, name: str, prefix: str = "") -> ParameterDescriptor:
    """The ``ParameterDescriptor`` of field ``name`` from its ``dp_model.settings.Setting``:
    description (with unit and validation), read_only, a range for numbers, a fixed type."""
    f, s = settings.schema(cls)[name]
    hint = typing.get_type_hints(cls)[name]
    ptype = _param_type(hint, settings.field_default(f))
    d = ParameterDescriptor(name=prefix + name, type=ptype.value, description=s.text(),
                            read_only=s.read_only, dynamic_typing=False)
    if s.choices:
        d.additional_constraints = "one of " + ", ".join(str(c) for c in s.choices)
    if s.min is not None or s.max is not None:
        if ptype == Parameter.Type.DOUBLE:
            d.floating_point_range = [FloatingPointRange(
                from_value=-math.inf if s.min is None else float(s.min),
                to_value=math.inf if s.max is None else float(s.max), step=0.0)]
        elif ptype == Parameter.Type.INTEGER:
            d.integer_range = [IntegerRange(
                from_value=_INT64[0] if s.min is None else math.ceil(s.min),
                to_value=_INT64[1] if s.max is None else math.floor(s.max), step=0)]
    return d


def _ros_value(ptype: Parameter.Type, v: Any) -> Any:
    if isinstance(v, tuple):
        v = list(v)
    if ptype == Parameter.Type.DOUBLE and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if ptype == Parameter.Type.DOUBLE_ARRAY:
        v = [float(x) for x in v]
    return v


def _from_ros(cls: type, name: str, v: Any) -> Any:
    """A parameter value as the field's type (arrays come back as array.array or lists)."""
    if not isinstance(v, (str, bytes)) and hasattr(v, "__len__") and not isinstance(v, dict):
        v = list(v)
    return settings.coerce(cls, name, v)


def declare_dataclass(node: Node, cls: type[C], prefix: str = "", **overrides: Any) -> C:
    """Declare one ROS parameter per dataclass field (default = field default) and read them.

    Each parameter gets the descriptor of the field's ``setting`` (``descriptor_for``), so
    ``ros2 param describe`` shows description, unit, range and read-only, and a value of the
    wrong type or out of range is refused.  ``--ros-args -p name:=value`` and
    ``--params-file`` configure any node's config.  ``overrides`` replace defaults (e.g. a
    launch description's values).  A bad value raises ValueError naming the node and field.
    """
    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        try:
            default = settings.field_default(f)
        except TypeError:
            raise TypeError(f"{cls.__name__}.{f.name} needs a default to become a ROS parameter") from None
        default = overrides.get(f.name, default)
        ptype = _param_type(hints[f.name], default)
        default = _ros_value(ptype, default)
        name = prefix + f.name
        if node.has_parameter(name):
            param = node.get_parameter(name)
        else:
            desc = descriptor_for(cls, f.name, prefix)
            try:
                if isinstance(default, list) and not default:
                    # an empty list would be typed BYTE_ARRAY: declare by type, unset = default
                    param = node.declare_parameter(name, ptype, desc)
                else:
                    param = node.declare_parameter(name, default, desc)
            except (InvalidParameterTypeException, InvalidParameterValueException) as e:
                raise ValueError(f"{node.get_name()}: parameter '{name}': {e}") from None
        v = default if param.type_ == Parameter.Type.NOT_SET else param.value
        values[f.name] = _from_ros(cls, f.name, v)
    try:
        return cls(**values)
    except ValueError as e:
        raise ValueError(f"{node.get_name()}: {e}") from e


def watch_dataclass(node: Node, cls: type[C], get: Callable[[], C], apply: Callable[[C], None],
                    prefix: str = "") -> None:
    """Apply or refuse ``set_parameters`` calls on the fields of ``cls`` (declared with
    ``declare_dataclass``).

    A change is validated by rebuilding the config (``dataclasses.replace(get(), ...)``, so
    ranges, choices and cross-field rules of ``__post_init__`` hold) and refused with that
    error as the reason; a read-only field is refused by rclpy from its descriptor.  Once the
    parameters are stored, ``apply(new_config)`` hands the config to the library object.
    """
    names = {prefix + f.name: f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    table = settings.schema(cls)
    pending: list[C] = []

    def changes(params: list[Parameter]) -> dict[str, Any]:
        return {names[p.name]: _from_ros(cls, names[p.name], p.value) for p in params if p.name in names}

    def validate(params: list[Parameter]) -> SetParametersResult:
        ch = changes(params)
        if not ch:
            return SetParametersResult(successful=True)
        for k in ch:
            if table[k][1].read_only:   # rclpy refuses these first; kept for direct calls
                return SetParametersResult(successful=False, reason=(
                    f"{prefix + k} is read-only: fixed when the node starts"))
        try:
            pending[:] = [dataclasses.replace(get(), **ch)]  # type: ignore[type-var]
        except (TypeError, ValueError) as e:
            return SetParametersResult(successful=False, reason=f"{prefix}{e}")
        return SetParametersResult(successful=True)

    def commit(params: list[Parameter]) -> None:
        if pending and changes(params):
            new = pending.pop()
            apply(new)
            node.get_logger().info("parameters changed: " + ", ".join(
                f"{prefix + k}={v!r}" for k, v in changes(params).items()))

    node.add_on_set_parameters_callback(validate)
    node.add_post_set_parameters_callback(commit)


def isolated_env_defaults() -> None:
    """Keep DDS discovery on this machine unless the caller chose otherwise."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def set_thread_priority(priority: int, nice: int = -10) -> tuple[str, Any]:
    """Raise the calling thread's scheduling priority; never raises.

    ``priority`` 1..99: SCHED_FIFO at that priority if permitted (root or CAP_SYS_NICE, or an
    rtprio limit in /etc/security/limits.conf), else the thread's nice value ``nice`` if
    permitted, else unchanged.  0: unchanged.  Linux applies both per thread.  Returns (what was
    done, for the log; the previous setting, for ``restore_thread_priority``).
    """
    import threading

    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return "normal priority", None
    tid = threading.get_native_id()
    prev = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority,
            os.getpriority(os.PRIO_PROCESS, tid))
    try:
        p = max(1, min(int(priority), os.sched_get_priority_max(os.SCHED_FIFO)))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(p))
        return f"SCHED_FIFO priority {p}", prev
    except (OSError, ValueError) as e:
        why = e.strerror if isinstance(e, OSError) else str(e)
    try:
        os.setpriority(os.PRIO_PROCESS, tid, int(nice))
        return f"nice {nice} (SCHED_FIFO not permitted: {why})", prev
    except OSError as e:
        return f"normal priority (SCHED_FIFO and nice {nice} not permitted: {why}; {e.strerror})", prev


#: prctl options (linux/prctl.h).
_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30


def set_timer_slack(slack_s: float) -> str:
    """Set the calling thread's timer slack to ``slack_s`` > 0 s (Linux ``prctl``
    PR_SET_TIMERSLACK; a thread may set its own without privilege); never raises.

    The kernel lets a normal thread's timed waits end up to its slack (default 50 us) late, to
    batch wake-ups: a 0.2-ms ``time.sleep`` then takes about 0.27 ms.  SCHED_FIFO threads have
    no slack.  Returns what was done, for the log.
    """
    if slack_s <= 0 or not sys.platform.startswith("linux"):
        return "timer slack unchanged"
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        ns = max(1, int(round(slack_s * 1e9)))
        if libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) != 0:
            return f"timer slack unchanged ({os.strerror(ctypes.get_errno())})"
        got = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
        return f"timer slack {got} ns"
    except (OSError, AttributeError) as e:
        return f"timer slack unchanged ({e})"


def timer_slack_ns() -> int | None:
    """The calling thread's timer slack in ns (None where it cannot be read)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        v = int(ctypes.CDLL(None, use_errno=True).prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))
    except (OSError, AttributeError):
        return None
    return v if v >= 0 else None


#: sched_setattr / sched_getattr syscall numbers per machine (the C library has no wrapper).
_SCHED_ATTR_SYSCALLS = {"x86_64": (314, 315), "aarch64": (274, 275)}
_SCHED_ATTR_SIZE = 48                               # SCHED_ATTR_SIZE_VER0: up to sched_period


def _sched_attr_type() -> Any:
    import ctypes

    class SchedAttr(ctypes.Structure):              # struct sched_attr (linux/sched/types.h)
        _fields_ = [("size", ctypes.c_uint32), ("sched_policy", ctypes.c_uint32),
                    ("sched_flags", ctypes.c_uint64), ("sched_nice", ctypes.c_int32),
                    ("sched_priority", ctypes.c_uint32), ("sched_runtime", ctypes.c_uint64),
                    ("sched_deadline", ctypes.c_uint64), ("sched_period", ctypes.c_uint64)]
    return SchedAttr


def _sched_attr_call(set_attr: bool, attr: Any) -> str:
    """sched_setattr / sched_getattr of the calling thread; "" on success, else the reason."""
    import ctypes
    import platform

    nrs = _SCHED_ATTR_SYSCALLS.get(platform.machine())
    if nrs is None or not sys.platform.startswith("linux"):
        return f"no sched_setattr on {sys.platform} {platform.machine()}"
    libc = ctypes.CDLL(None, use_errno=True)
    args = (nrs[0], 0, ctypes.byref(attr), 0) if set_attr else (
        nrs[1], 0, ctypes.byref(attr), _SCHED_ATTR_SIZE, 0)
    if libc.syscall(*args) != 0:
        return os.strerror(ctypes.get_errno())
    return ""


def sched_slice_ns() -> int | None:
    """The calling thread's EEVDF slice in ns (``sched_getattr``'s ``sched_runtime`` of a
    SCHED_OTHER thread; None where it cannot be read or the thread is not SCHED_OTHER)."""
    try:
        attr = _sched_attr_type()()
        if _sched_attr_call(False, attr) or attr.sched_policy != os.SCHED_OTHER:
            return None
        return int(attr.sched_runtime)
    except (OSError, AttributeError):
        return None


def set_sched_slice(slice_s: float) -> str:
    """Ask the scheduler for a ``slice_s`` > 0 s time slice for the calling thread (Linux 6.12+
    EEVDF: ``sched_setattr`` with SCHED_OTHER and ``sched_runtime``; the kernel clamps it to
    0.1-100 ms); never raises.

    A shorter slice gives the thread an earlier virtual deadline, so when it wakes it preempts
    a CPU-bound task at once instead of waiting out that task's slice (the kernel's base
    slice, 1.4 ms on the 2-core machine).  It needs no privilege and no nice change; the
    thread's share of the CPU is unchanged.  Only a SCHED_OTHER thread is changed (its nice
    kept); a SCHED_FIFO one has no slice.  Kernels before 6.12 accept the call and ignore the
    value.  Returns what was done, for the log.  A slice shorter than the thread's work per
    wake-up costs more than it saves on a 4-ms tick, so the bridge keeps the kernel's
    (decision 0061, ``benchmarks/sched_slice.py``).
    """
    import threading

    if slice_s <= 0:
        return "scheduler slice unchanged"
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            return "scheduler slice unchanged (not SCHED_OTHER)"
        nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        attr = _sched_attr_type()(size=_SCHED_ATTR_SIZE, sched_policy=os.SCHED_OTHER,
                                  sched_nice=nice, sched_runtime=max(1, int(round(slice_s * 1e9))))
        why = _sched_attr_call(True, attr)
    except (OSError, AttributeError) as e:
        why = str(e)
    if why:
        return f"scheduler slice unchanged ({why})"
    got = sched_slice_ns()
    return f"scheduler slice {got} ns" if got is not None else "scheduler slice set (unread)"


def restore_thread_priority(prev: Any) -> None:
    """Undo ``set_thread_priority`` in the same thread (``prev`` is what it returned); never raises."""
    import threading

    if prev is None:
        return
    policy, prio, nice = prev
    try:
        os.sched_setscheduler(0, policy, os.sched_param(prio))
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except OSError:
        pass


class GcControl:
    """Garbage collection for a real-time process: ``start()`` collects everything, freezes the
    heap (moved out of every later collection) and disables automatic collection; ``idle()``
    (call it when nothing is due) collects generation 0 once it holds more than ``gen0``
    objects, and generation 1 every ``gen1``-th time (both cost well under a millisecond;
    generation 2, the frozen start-up heap, is never collected during the run); ``stop()``
    restores automatic collection if it was on.  Nesting (in-process: the runner and the plant
    loop) is harmless: only the outermost ``stop`` re-enables.
    """

    _depth = 0

    def __init__(self, gen0: int = 2000, gen1: int = 10) -> None:
        self.gen0, self.gen1 = int(gen0), int(gen1)
        self._was_enabled = False
        self._started = False

    def start(self) -> None:
        if self._started:
            return
        self._started = True
        if GcControl._depth == 0:
            self._was_enabled = gc.isenabled()
            gc.collect()
            gc.freeze()
            gc.disable()
        GcControl._depth += 1

    def idle(self) -> bool:
        """Collect the young generations if due. True if it collected."""
        c0, c1, _ = gc.get_count()
        if c0 <= self.gen0:
            return False
        gc.collect(1 if c1 >= self.gen1 else 0)
        return True

    def stop(self) -> None:
        if not self._started:
            return
        self._started = False
        GcControl._depth = max(0, GcControl._depth - 1)
        if GcControl._depth == 0 and self._was_enabled:
            gc.enable()


def _cpu_ticks(path: str) -> tuple[int, int] | None:
    """(steal, total) jiffies of the aggregate ``cpu`` line of ``/proc/stat``; None if unreadable."""
    try:
        with open(path) as f:
            fields = f.readline().split()
    except OSError:
        return None
    if len(fields) < 9 or fields[0] != "cpu":
        return None
    ticks = [int(v) for v in fields[1:9]]     # user nice system idle iowait irq softirq steal
    return ticks[7], sum(ticks)


class CpuSteal:
    """Context manager (or ``start()``): ``fraction`` of all CPU time (every core) stolen by the
    hypervisor while the block ran (so far, if still open), from ``/proc/stat`` (None where it
    cannot be read, e.g. not Linux).

    A real-time run in a virtual machine whose host takes a large share of the CPU misses its
    deadlines at any guest priority (docs/decisions/0014-cpu-steal.md).
    """

    def __init__(self, path: str = "/proc/stat") -> None:
        self.path = path
        self._start: tuple[int, int] | None = None
        self._end: tuple[int, int] | None = None

    def start(self) -> CpuSteal:
        self._start, self._end = _cpu_ticks(self.path), None
        return self

    def __enter__(self) -> CpuSteal:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self._end = _cpu_ticks(self.path)

    @property
    def fraction(self) -> float | None:
        end = self._end or _cpu_ticks(self.path)
        if self._start is None or end is None or end[1] <= self._start[1]:
            return None
        return (end[0] - self._start[0]) / (end[1] - self._start[1])

    def describe(self) -> str:
        f = self.fraction
        return "host steal unknown" if f is None else f"host steal {100 * f:.1f} % of CPU time"


def realtime_priority_from_env() -> int:
    """``$DP_REALTIME_PRIORITY`` as an int (0 if unset, empty or not a number)."""
    try:
        return max(0, int(os.environ.get("DP_REALTIME_PRIORITY", "0") or 0))
    except ValueError:
        return 0


def make_executor(context: Context | None = None):
    from rclpy.experimental import EventsExecutor

    return EventsExecutor(context=context) if context is not None else EventsExecutor()


def spin_until(executor, predicate: Callable[[], bool], timeout_s: float,
               step_s: float = 0.01) -> bool:
    """Spin with a finite timeout until ``predicate()`` or ``timeout_s`` (wall). Returns it."""
    import time

    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            return False
        executor.spin_once(timeout_sec=step_s)
    return True


def run_nodes(factories: Sequence[Callable[..., Node]], args: list[str] | None = None,
              spin_timeout_s: float = 0.05) -> int:
    """Run nodes in this process on one events executor until Ctrl-C, SIGTERM or a node is done.

    A node may define ``done`` (bool attribute: stop the process), ``on_shutdown()`` and
    ``executor_priority`` (int: the executor thread, which runs every callback of the process,
    gets ``set_thread_priority(max of them)``).  ``$DP_REALTIME_PRIORITY`` (int) does the same for
    the whole process from the start (every thread created later inherits it: the DDS threads
    that deliver messages too).  A real-time process (either of them > 0) also runs under
    ``GcControl``: the heap frozen after the nodes are built, young generations collected
    between executor events.
    """
    isolated_env_defaults()
    env_prio = realtime_priority_from_env()
    if env_prio > 0:
        print(f"[run_nodes] {set_thread_priority(env_prio)[0]}", flush=True)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)

    def _term(signum, frame):  # SIGTERM behaves like Ctrl-C: zero torque, close files, exit
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    # Ctrl-C / SIGINT -> KeyboardInterrupt even when the parent left SIGINT ignored (a background
    # job of a non-interactive shell does: the process would not stop on SIGINT at all).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    nodes: list[Node] = []
    code = 0
    gc_ctl: GcControl | None = None
    try:
        nodes = [f() for f in factories]
        prio = max([int(getattr(n, "executor_priority", 0) or 0) for n in nodes] or [0])
        if prio > env_prio:
            nodes[0].get_logger().info(f"executor thread: {set_thread_priority(prio)[0]}")
        executor = make_executor()
        for n in nodes:
            executor.add_node(n)
        if max(prio, env_prio) > 0:
            gc_ctl = GcControl()
            gc_ctl.start()
        while rclpy.ok() and not any(getattr(n, "done", False) for n in nodes):
            executor.spin_once(timeout_sec=spin_timeout_s)
            if gc_ctl is not None:
                gc_ctl.idle()
        code = max([int(getattr(n, "exit_code", 0)) for n in nodes] or [0])
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if gc_ctl is not None:
            gc_ctl.stop()
        for n in nodes:
            hook = getattr(n, "on_shutdown", None)
            if hook is not None:
                try:
                    hook()
                except Exception as e:  # noqa: BLE001 - shutting down: report, keep going
                    print(f"[{n.get_name()}] on_shutdown failed: {e}")
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown()
    return code
