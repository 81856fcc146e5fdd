"""CloudPendulum hardware session and control loop (pure library, no rclpy).

The organisers' client, ``cloudpendulumclient`` (on the CloudPendulum JupyterHub, not on the
package index), is imported lazily by ``import_client_class``; without it ``ClientMissingError``
says what to install and where.  Its API as used here (one value per actuator, shoulder first):
``start_experiment(user_token=, experiment_type=, experiment_time=, preparation_time=, record=,
initial_state=, cell_id=) -> (session_token, livestream_url)`` (blocks until a cell is free),
``set_impedance_controller_params(kp_list, kd_list, session)``, ``get_position(session)``,
``get_velocity(session)``, ``get_torque(session)``, ``set_torque([tau1, tau2], session)``,
``stop_experiment(session) -> video_url``.  A session ends at its booked time or when no request
arrives for 2 s; failed requests raise ``RuntimeError``.

``CloudPendulumSession`` is one booking: ``start()`` books and switches to pure torque control
(kp = kd = 0), ``read()`` samples position, velocity and torque with a wall-clock stamp and the
duration of each call, ``send(tau)`` clips and sends a torque, ``stop(reason)`` sends zero torque
and stops the experiment (idempotent, never raises, safe from any thread).

``BridgeLoop.run()`` is the control loop at ``control_period_s`` on an absolute schedule (wall
clock; iteration k is due at t_start + k * period, never re-based, so a late iteration does not
shift the ones after it; whole periods missed are skipped and counted in ``missed_periods``):
read -> ``on_sample`` -> command from ``command_source`` (which may wait until
``answer_wait_periods`` periods after the iteration's scheduled start for the command answering
this very sample, the real-time analogue of lock-step; zero if the command is older than
``command_timeout_periods`` periods) -> local safety -> ``send`` -> ``on_tick``.  With
``fixed_latency`` (default) the torque is sent at that deadline even when the answer came
earlier, so the latency from sample to torque is the same every period, whatever the graph's
jitter (a controller compensates a constant latency: set its ``latency_compensation_s`` to
``answer_wait_periods * control_period_s`` plus the cell's own latency); an answer later than
the deadline is not waited for: the previous command is held one more period.

Start-up (torque going live): the loop first runs with zero torque, publishing samples, until
``live_after_answers`` consecutive samples were answered in time by the graph (or
``live_timeout_s`` passed: a warning, then live anyway); then ``on_live(reading)`` is called
once and the commands are forwarded from the next sample on.  A controller that starts its
reference clock on this signal (``dp-nmpc`` with ``torque_live_topic``) starts exactly when its
torques reach the cell, with the estimator already settled on real samples.  It ends on
the booking's end time, a ``request_stop``, a velocity above ``velocity_abort_rad_s``, a server
``RuntimeError``, any other exception, or a stall (a call or a loop gap longer than
``stall_timeout_s``: the server has then ended the session); on every path ``stop()`` runs.
``check_stall()`` lets another thread detect a call that hangs (it stops the session itself).

Timing of the answer path: ``answer_latency_s`` (in ``on_tick`` and per iteration in
``latencies_s``) is the sample's stamp to the moment ``command_source`` handed over the command
answering it (wall clock; NaN when it did not answer this sample); the answer is *fresh* when
that is within ``answer_wait_periods`` periods.  ``timing_summary()`` (also in ``status()``
once stopped) gives its p50 / p99 / p99.9 / max, the share of iterations without a fresh
answer (and of those, the ones whose own platform requests after the stamp left time for
one: ``not_fresh_with_time``) and the SD of the sample period.

The user token is a ``Secret``: its ``str``/``repr`` are masked, and every text this module
produces from a client error passes through ``mask``.
"""

from __future__ import annotations

import array
import importlib
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from dp_model.robots import CONTROL_PERIOD_S, PLATFORM_TORQUE_LIMIT_NM
from dp_model.settings import check_settings, setting

CLIENT_MODULE = "cloudpendulumclient.client"
TOKEN_ENV = "CLOUDPENDULUM_TOKEN"
CONFIG_PATH = Path(str(resources.files("dp_hardware_bridge") / "config" / "cloudpendulum.yaml"))
NODE_NAME = "cloudpendulum_bridge"
EXPERIMENT_TYPES = ("DoublePendulum", "Acrobot", "Pendubot")
#: The platform ends a session when no request arrives for this long (s).
SESSION_TIMEOUT_S = 2.0
#: Development bookings are at most this long (s).
MAX_DEVELOPMENT_BOOKING_S = 60.0

INSTALL_HINT = (
    "The CloudPendulum client package 'cloudpendulumclient' is not installed in this Python "
    "environment ({exe}). It is provided by the CloudPendulum organisers and is not on PyPI: run "
    "the bridge on the CloudPendulum JupyterHub (open a terminal there), where the client is "
    "preinstalled in the default Python, and install this repository into that same Python "
    "(`python -m pip install --user -e <repo>` or a venv created with "
    "`python -m venv --system-site-packages`). Check with `python -c \"import cloudpendulumclient\"`. "
    "Without hardware, use the simulated plant (`dp-sim-plant`, `dp-bringup sim`). "
    "See docs/hardware.md.")

#: Stop reasons (``BridgeLoop.reason``) and whether they are faults (non-zero exit code).
STOP_REASONS: dict[str, bool] = {
    "end_of_booking": False, "requested": False, "shutdown": False,
    "velocity_abort": True, "server_error": True, "stall": True, "exception": True,
    "bad_sample": True, "start_failed": True,
}

#: how many of the worst answers ``timing_summary`` locates in time
WORST_ANSWERS = 5

#: Layout of /bridge/timing (Float64MultiArray, one message per loop iteration).
TIMING_FIELDS: tuple[str, ...] = (
    "stamp_s", "loop_dt_s", "get_position_s", "get_velocity_s", "get_torque_s", "set_torque_s",
    "command_age_s", "stale", "tau1_sent_nm", "tau2_sent_nm", "iteration", "live", "late_s",
    "answer_latency_s",
)


class ClientMissingError(ImportError):
    """``cloudpendulumclient`` is not importable; the message says what to install and where."""


class TokenError(ValueError):
    """No usable user token (the message never contains the token)."""


def import_client_class(module: str = CLIENT_MODULE) -> type:
    """The ``Client`` class of ``module`` (default the organisers' client), imported now."""
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if module == CLIENT_MODULE or (e.name and module.startswith(e.name)):
            import sys

            raise ClientMissingError(INSTALL_HINT.format(exe=sys.executable)
                                     + f" (import of '{module}' failed: {e})") from None
        raise
    try:
        return mod.Client
    except AttributeError:
        raise ClientMissingError(f"module '{module}' has no 'Client' class") from None


# ---------------------------------------------------------------- the token


class Secret:
    """A string that never shows itself: ``str``/``repr`` give ``'***'``; ``reveal()`` gives it."""

    __slots__ = ("_value",)

    def __init__(self, value: str) -> None:
        self._value = str(value)

    def reveal(self) -> str:
        return self._value

    def __str__(self) -> str:
        return "***"

    def __repr__(self) -> str:
        return "Secret('***')"

    def __bool__(self) -> bool:
        return bool(self._value)

    def __reduce__(self):  # never pickled into a file or another process by accident
        raise TypeError("Secret cannot be pickled")


def mask(text: Any, *secrets: Secret | str | None) -> str:
    """``str(text)`` with every occurrence of each secret replaced by ``***``."""
    s = str(text)
    for sec in secrets:
        v = sec.reveal() if isinstance(sec, Secret) else sec
        if v and len(v) >= 4:
            s = s.replace(v, "***")
    return s


def read_token(token_file: str = "", env: dict[str, str] | None = None) -> Secret:
    """The user token: from ``token_file`` if given (first non-empty line), else ``$CLOUDPENDULUM_TOKEN``."""
    env = os.environ if env is None else env
    if token_file:
        p = Path(token_file).expanduser()
        try:
            text = p.read_text()
        except OSError as e:
            raise TokenError(f"token_file {p}: cannot read it ({e.strerror})") from None
        lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
        if not lines:
            raise TokenError(f"token_file {p} is empty")
        return Secret(lines[0])
    value = env.get(TOKEN_ENV, "").strip()
    if not value:
        raise TokenError(f"no CloudPendulum user token: set {TOKEN_ENV} or the token_file parameter "
                         "(a file holding the token; keep it chmod 600)")
    return Secret(value)


# ---------------------------------------------------------------- configuration


@dataclass(frozen=True)
class BridgeConfig:
    """Booking, loop and local-safety settings (SI units); every field is a ROS parameter.

    ``initial_state``: [q1, q2] rad the organisers' preparation moves the pendulum to (the
    client takes positions only); [] = the server's default.  ``client_module``: where
    ``Client`` comes from (tests: ``dp_hardware_bridge.fake_client``).
    """

    experiment_type: str = setting("Pendubot", "experiment booked", choices=EXPERIMENT_TYPES)
    cell_id: int = setting(203, "CloudPendulum cell", min=0)
    experiment_time_s: float = setting(20.0, "booked experiment time (development: at most "
                                       f"{MAX_DEVELOPMENT_BOOKING_S:g} s)", unit="s", min=0.0,
                                       min_exclusive=True)
    preparation_time_s: float = setting(0.0, "organisers' preparation before the experiment",
                                        unit="s", min=0.0)
    record: bool = setting(True, "record a video (URL in the log and on /safety/status)")
    initial_state: list[float] = setting([0.0, 0.0], "[q1, q2] the preparation moves to; [] = "
                                         "the server's default", unit="rad", length=(0, 2))
    control_period_s: float = setting(CONTROL_PERIOD_S, "loop period (400 Hz target)", unit="s",
                                      min=0.0, min_exclusive=True, max=0.5)
    command_timeout_periods: float = setting(4.0, "/command older than this (vs the current "
                                             "sample) -> zero torque", unit="periods", min=0.0,
                                             min_exclusive=True)
    answer_wait_periods: float = setting(0.6, "wait up to this part of a period for the /command "
                                         "answering the sample", unit="periods", min=0.0, max=1.0)
    fixed_latency: bool = setting(True, "send at that deadline even if the answer came earlier: "
                                  "constant latency")
    live_after_answers: int = setting(20, "warm-up: zero torque until this many samples in a row "
                                      "were answered in time", min=0)
    live_timeout_s: float = setting(2.0, "... or this long (warning), then /hardware/torque_live "
                                    "goes true", unit="s", min=0.0)
    torque_limit_nm: float = setting(PLATFORM_TORQUE_LIMIT_NM, "every torque sent is clipped to "
                                     "this (platform limit)", unit="N m", min=0.0,
                                     min_exclusive=True, max=PLATFORM_TORQUE_LIMIT_NM)
    velocity_abort_rad_s: float = setting(40.0, "|hardware velocity| above this -> zero torque, "
                                          "stop", unit="rad/s", min=0.0, min_exclusive=True)
    stall_timeout_s: float = setting(SESSION_TIMEOUT_S, "a request / loop gap longer than this -> "
                                     "the session is dead", unit="s", min=0.0, min_exclusive=True,
                                     max=SESSION_TIMEOUT_S)
    end_margin_s: float = setting(0.05, "stop this long before the booked end", unit="s", min=0.0)
    token_file: str = setting("", "file holding the user token; \"\" = $CLOUDPENDULUM_TOKEN")
    client_module: str = setting(CLIENT_MODULE, "module providing Client (tests, dry runs: "
                                 "dp_hardware_bridge.fake_client)")
    allow_long_booking: bool = setting(False, "true only for organiser-approved bookings over "
                                       f"{MAX_DEVELOPMENT_BOOKING_S:g} s")

    def __post_init__(self) -> None:
        if self.experiment_type not in EXPERIMENT_TYPES:
            raise ValueError(f"experiment_type '{self.experiment_type}': expected one of {EXPERIMENT_TYPES}")
        if not self.experiment_time_s > 0:
            raise ValueError(f"experiment_time_s must be > 0, got {self.experiment_time_s}")
        if self.experiment_time_s > MAX_DEVELOPMENT_BOOKING_S and not self.allow_long_booking:
            raise ValueError(f"experiment_time_s = {self.experiment_time_s} s: development bookings are at "
                             f"most {MAX_DEVELOPMENT_BOOKING_S:g} s (set allow_long_booking for more)")
        if self.preparation_time_s < 0:
            raise ValueError("preparation_time_s must be >= 0")
        if len(self.initial_state) not in (0, 2):
            raise ValueError(f"initial_state: [] or [q1, q2] rad, got {list(self.initial_state)}")
        if not 0 < self.control_period_s <= 0.5:
            raise ValueError(f"control_period_s must be in (0, 0.5] s (a request at least every "
                             f"{SESSION_TIMEOUT_S:g} s keeps the session), got {self.control_period_s}")
        if not 0 < self.torque_limit_nm <= PLATFORM_TORQUE_LIMIT_NM:
            raise ValueError(f"torque_limit_nm must be in (0, {PLATFORM_TORQUE_LIMIT_NM}], "
                             f"got {self.torque_limit_nm}")
        if not 0 <= self.answer_wait_periods < 1:
            raise ValueError(f"answer_wait_periods must be in [0, 1), got {self.answer_wait_periods}")
        if self.live_after_answers < 0 or not self.live_timeout_s >= 0:
            raise ValueError("live_after_answers and live_timeout_s must be >= 0")
        if not self.velocity_abort_rad_s > 0 or not self.command_timeout_periods > 0:
            raise ValueError("velocity_abort_rad_s and command_timeout_periods must be > 0")
        if not 0 < self.stall_timeout_s <= SESSION_TIMEOUT_S:
            raise ValueError(f"stall_timeout_s must be in (0, {SESSION_TIMEOUT_S:g}] s")
        check_settings(self)

    @property
    def command_timeout_s(self) -> float:
        return self.command_timeout_periods * self.control_period_s


# ---------------------------------------------------------------- one booking


@dataclass(frozen=True, eq=False)
class Reading:
    """One sample: stamp_ns (wall, mid of get_position), q (2,) rad as reported, dq (2,) rad/s,
    tau (2,) N m measured, durations (3,) s of get_position / get_velocity / get_torque."""

    stamp_ns: int
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    durations: np.ndarray


class SessionError(RuntimeError):
    """A request failed; the message is already masked."""


class CloudPendulumSession:
    """One CloudPendulum booking through ``client`` (see the module docstring).

    ``monotonic`` and ``wall_ns`` are the clocks (s, ns); ``log(level, text)`` receives masked text.
    """

    def __init__(self, client: Any, token: Secret, config: BridgeConfig,
                 log: Callable[[str, str], None] | None = None,
                 monotonic: Callable[[], float] = time.monotonic,
                 wall_ns: Callable[[], int] = time.time_ns) -> None:
        self.client = client
        self.config = config
        self._token = token
        self._log_fn = log or (lambda level, text: None)
        self._mono = monotonic
        self._wall_ns = wall_ns
        self._lock = threading.RLock()
        self.session: str | None = None
        self.livestream_url: str = ""
        self.video_url: str = ""
        self.t_start: float | None = None       # monotonic, when start_experiment returned
        self.t_end: float | None = None         # monotonic, when we stop on our own
        self.stopped = False
        self.stop_reason = ""
        self.stop_errors: list[str] = []
        self.last_tau_sent = np.zeros(2)
        self.last_request: float | None = None  # monotonic end of the last request
        self.in_call: tuple[str, float] | None = None  # (method, monotonic start) while blocked
        self.requests = 0
        self.clipped = 0

    # -------------------------------------------------------- plumbing

    def _log(self, level: str, text: str) -> None:
        try:
            self._log_fn(level, mask(text, self._token))
        except Exception:  # noqa: BLE001 - a broken logger must never stop a stop
            pass

    def _call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, float]:
        """client.name(*args) -> (result, duration s); RuntimeError -> SessionError (masked)."""
        t0 = self._mono()
        self.in_call = (name, t0)
        try:
            out = getattr(self.client, name)(*args, **kwargs)
        except RuntimeError as e:
            raise SessionError(mask(f"{name} failed: {e}", self._token)) from None
        finally:
            self.in_call = None
            self.last_request = self._mono()
            self.requests += 1
        return out, self.last_request - t0

    # -------------------------------------------------------- booking

    def start(self) -> str:
        """Book a cell (blocks until one is free), switch to pure torque; returns the livestream URL."""
        c = self.config
        init = [float(v) for v in c.initial_state] if len(c.initial_state) else None
        self._log("info", f"booking a {c.experiment_type} cell {c.cell_id}: {c.experiment_time_s:g} s, "
                          f"preparation {c.preparation_time_s:g} s, record {c.record}, initial state {init}")
        (session, url), _ = self._call(
            "start_experiment", user_token=self._token.reveal(), experiment_type=c.experiment_type,
            experiment_time=c.experiment_time_s, preparation_time=c.preparation_time_s,
            record=c.record, initial_state=init, cell_id=c.cell_id)
        with self._lock:
            self.session = session
            self.livestream_url = str(url or "")
            self.t_start = self._mono()
            self.t_end = self.t_start + c.experiment_time_s - c.end_margin_s
        self._log("info", f"cell booked, livestream {self.livestream_url}")
        self._call("set_impedance_controller_params", [0.0, 0.0], [0.0, 0.0], session)
        self._call("set_torque", [0.0, 0.0], session)
        return self.livestream_url

    @property
    def active(self) -> bool:
        return self.session is not None and not self.stopped

    def remaining_s(self) -> float:
        return math.inf if self.t_end is None else self.t_end - self._mono()

    # -------------------------------------------------------- the loop's requests

    def read(self) -> Reading:
        """Position, velocity, torque (three requests), stamped at the mid of get_position."""
        s = self.session
        w0 = self._wall_ns()
        q, d_q = self._call("get_position", s)
        w1 = self._wall_ns()
        dq, d_dq = self._call("get_velocity", s)
        tau, d_tau = self._call("get_torque", s)
        return Reading((w0 + w1) // 2, _pair(q, "position"), _pair(dq, "velocity"),
                       _pair(tau, "torque"), np.array([d_q, d_dq, d_tau]))

    def clip(self, tau: Any) -> tuple[np.ndarray, bool]:
        """Torque (2,) N m within +-torque_limit_nm (non-finite -> 0); and whether it changed."""
        t = np.asarray(tau, dtype=float).reshape(2)
        lim = self.config.torque_limit_nm
        out, changed = [], False
        for v in (float(t[0]), float(t[1])):     # floats: numpy on 2-vectors costs us here
            if not math.isfinite(v):
                v, changed = 0.0, True
            c = min(max(v, -lim), lim)
            changed = changed or c != v
            out.append(c)
        return np.array(out), changed

    def send(self, tau: Any) -> tuple[np.ndarray, float]:
        """Clip and send; returns (the torque sent (2,), call duration s)."""
        out, changed = self.clip(tau)
        self.clipped += int(changed)
        with self._lock:   # stop() never waits long on this lock (see there)
            if self.stopped:
                return np.zeros(2), 0.0
            _, dur = self._call("set_torque", [float(out[0]), float(out[1])], self.session)
            self.last_tau_sent = out
        return out, dur

    # -------------------------------------------------------- every exit path

    def stop(self, reason: str) -> str:
        """Zero torque, then stop_experiment; returns the video URL ('' if none). Never raises.

        Waits at most 0.5 s for a ``send`` in progress (a hung request must not block a stop).
        """
        got = self._lock.acquire(timeout=0.5)
        try:
            if self.stopped:
                return self.video_url
            self.stopped = True
            self.stop_reason = reason
            if self.session is None:
                return ""
            for name, args in (("set_torque", ([0.0, 0.0], self.session)),
                               ("stop_experiment", (self.session,))):
                try:
                    out, _ = self._call(name, *args)
                    if name == "set_torque":
                        self.last_tau_sent = np.zeros(2)
                    else:
                        self.video_url = str(out or "")
                except Exception as e:  # noqa: BLE001 - stopping: record, go on to the next step
                    self.stop_errors.append(mask(f"{name}: {e}", self._token))
            level = "info" if not STOP_REASONS.get(reason, True) else "error"
            errs = f"; errors while stopping: {self.stop_errors}" if self.stop_errors else ""
            self._log(level, f"experiment stopped ({reason}), video {self.video_url or '-'}{errs}")
            return self.video_url
        finally:
            if got:
                self._lock.release()


def _pair(values: Any, what: str) -> np.ndarray:
    a = np.asarray(values, dtype=float).reshape(-1)
    if a.shape != (2,) or not (math.isfinite(a[0]) and math.isfinite(a[1])):
        raise ValueError(f"{what}: expected 2 finite values, got {values!r}")
    return a


# ---------------------------------------------------------------- the control loop

#: command_source(reading, deadline) -> (tau (2,) N m, stamp_ns of the sample it answers) or None.
#: It may wait until ``deadline`` (monotonic s) for the command answering ``reading``.
CommandSource = Callable[[Reading, float], "tuple[Any, int] | None"]


class BridgeLoop:
    """The real-time loop around one ``CloudPendulumSession`` (see the module docstring).

    Counters: ``iterations``, ``stale`` (no command answering the sample in time while warming
    up, or a missing/old one sent as zero once live; ``stale_live`` the latter only),
    ``overruns`` (iterations started more than a period late), ``missed_periods`` (whole periods
    skipped by them), ``clipped``; ``max_call_s`` per request kind, ``max_late_s`` (latest start
    vs schedule); ``live`` / ``live_iteration`` once commands are forwarded; ``reason``/``detail``
    once stopped, ``max_abs_velocity``.
    """

    def __init__(self, session: CloudPendulumSession, command_source: CommandSource,
                 on_sample: Callable[[Reading], None] | None = None,
                 on_tick: Callable[[dict[str, float]], None] | None = None,
                 sleep: Callable[[float], None] = time.sleep,
                 on_live: Callable[[Reading], None] | None = None) -> None:
        self.session = session
        self.config = session.config
        self.command_source = command_source
        self.on_sample = on_sample or (lambda r: None)
        self.on_tick = on_tick or (lambda d: None)
        self.on_live = on_live or (lambda r: None)
        self._sleep = sleep
        self._mono = session._mono
        self._stop_request: str | None = None
        self.phase = "idle"          # idle / booking / running / stopped
        self.reason = ""
        self.detail = ""
        self.iterations = 0
        self.stale = 0
        self.stale_live = 0
        self.overruns = 0
        self.missed_periods = 0
        self.max_late_s = 0.0
        self.live = False
        self.live_iteration: int | None = None
        self.max_abs_velocity = 0.0
        self.max_call_s = dict.fromkeys(("get_position", "get_velocity", "get_torque", "set_torque"), 0.0)
        self.last_iteration: float | None = None
        self.finished = threading.Event()
        # one dict, updated in place every iteration (no per-iteration allocation for on_tick)
        self._tick: dict[str, float] = dict.fromkeys(TIMING_FIELDS, math.nan)
        self._zero = np.zeros(2)
        # per iteration, in arrays of doubles (no GC-tracked objects in the loop)
        self.latencies_s = array.array("d")
        self.read_tails_s = array.array("d")     # platform time after the stamp: d_pos / 2 + d_vel + d_tau
        self.sample_steps_s = array.array("d")

    def request_stop(self, reason: str = "requested") -> None:
        if self._stop_request is None:
            self._stop_request = reason

    @property
    def fault(self) -> bool:
        return STOP_REASONS.get(self.reason, True) if self.reason else False

    def _end(self, reason: str, detail: str = "") -> None:
        if not self.reason:
            self.reason, self.detail = reason, mask(detail, self.session._token)

    def check_stall(self, now: float | None = None) -> bool:
        """From another thread: a call or loop gap over ``stall_timeout_s`` -> stop now. True if stalled."""
        if self.phase != "running" or self.reason:
            return bool(self.reason == "stall")
        now = self._mono() if now is None else now
        lim = self.config.stall_timeout_s
        call = self.session.in_call
        if call is not None and now - call[1] > lim:
            self._end("stall", f"{call[0]} has not returned for {now - call[1]:.2f} s "
                               f"(> {lim:g} s: the session is dead)")
        elif self.last_iteration is not None and now - self.last_iteration > lim:
            self._end("stall", f"no loop iteration for {now - self.last_iteration:.2f} s (> {lim:g} s)")
        else:
            return False
        self.session.stop("stall")
        return True

    def run(self) -> str:
        """Book, loop, stop. Returns the stop reason. Never raises."""
        s = self.session
        try:
            self.phase = "booking"
            if self._stop_request is None:
                s.start()
            if self._stop_request is None:
                self.phase = "running"
                self._loop()
            self._end(self._stop_request or "requested")
        except SessionError as e:
            self._end("start_failed" if self.phase == "booking" else "server_error", str(e))
        except ValueError as e:
            self._end("bad_sample" if self.phase == "running" else "exception", str(e))
        except Exception as e:  # noqa: BLE001 - every exit path ends in zero torque and a stop
            self._end("exception", f"{type(e).__name__}: {e}")
        finally:
            self._end("exception", "loop ended without a reason")
            s.stop(self.reason)
            self.phase = "stopped"
            self.finished.set()
        return self.reason

    def _go_live(self, r: Reading, answered: int, t_first: float) -> None:
        c = self.config
        self.live = True
        self.live_iteration = self.iterations
        if answered < c.live_after_answers:
            self.session._log("warning", f"torque live after {self._mono() - t_first:.2f} s without "
                                         f"{c.live_after_answers} samples answered in time in a row "
                                         f"(best {answered}): the graph is slow or not answering")
        else:
            self.session._log("info", f"torque live after {self.iterations} samples "
                                      f"({self._mono() - t_first:.3f} s of zero torque)")
        self.on_live(r)

    def _loop(self) -> None:
        s, c = self.session, self.config
        period, lim, timeout_ns = c.control_period_s, c.stall_timeout_s, int(c.command_timeout_s * 1e9)
        wait_s = c.answer_wait_periods * period
        names = ("get_position", "get_velocity", "get_torque")
        tick, zero, max_call = self._tick, self._zero, self.max_call_s
        t_first = next_t = self._mono()
        prev_stamp: int | None = None
        answered_run = best_run = 0          # consecutive samples answered in time (warm-up)
        self.last_iteration = next_t
        while True:
            if self._stop_request is not None or s.stopped:
                self._end(self._stop_request or s.stop_reason or "requested")
                return
            now = self._mono()
            late = now - next_t
            if now >= (s.t_end or math.inf):
                self._end("end_of_booking", f"booked {c.experiment_time_s:g} s elapsed")
                return
            if now - self.last_iteration > lim:
                self._end("stall", f"loop gap {now - self.last_iteration:.2f} s (> {lim:g} s)")
                return
            r = s.read()
            d = r.durations
            d0, d1, d2 = float(d[0]), float(d[1]), float(d[2])
            for n, v in zip(names, (d0, d1, d2), strict=True):
                if v > max_call[n]:
                    max_call[n] = v
                    if v > lim:
                        self._end("stall", f"{n} took {v:.2f} s (> {lim:g} s: the session is dead)")
                        return
            vmax = max(abs(float(r.dq[0])), abs(float(r.dq[1])))
            self.max_abs_velocity = max(self.max_abs_velocity, vmax)
            if vmax > c.velocity_abort_rad_s:
                self._end("velocity_abort", f"|dq| = {vmax:.1f} rad/s > {c.velocity_abort_rad_s:g} rad/s "
                                            f"(dq = {r.dq.round(2).tolist()})")
                return
            self.on_sample(r)
            cmd = self.command_source(r, next_t + wait_s)
            answered = cmd is not None and int(cmd[1]) >= r.stamp_ns
            latency = (s._wall_ns() - r.stamp_ns) * 1e-9 if answered else math.nan
            age = math.nan if cmd is None else (r.stamp_ns - int(cmd[1])) * 1e-9
            live = self.live
            if live:
                stale = cmd is None or r.stamp_ns - int(cmd[1]) > timeout_ns
                tau = zero if stale else cmd[0]
                self.stale_live += int(stale)
            else:                             # warming up: zero torque, measure the graph's answers
                stale = not answered
                tau = zero
            self.stale += int(stale)
            if c.fixed_latency:               # constant sample-to-torque latency
                hold = next_t + wait_s - self._mono()
                if hold > 0:
                    self._sleep(hold)
            sent, d_set = s.send(tau)
            if d_set > max_call["set_torque"]:
                max_call["set_torque"] = d_set
                if d_set > lim:
                    self._end("stall", f"set_torque took {d_set:.2f} s (> {lim:g} s: the session is dead)")
                    return
            end = self._mono()
            self.iterations += 1
            tick["stamp_s"] = r.stamp_ns * 1e-9
            tick["loop_dt_s"] = (r.stamp_ns - prev_stamp) * 1e-9 if prev_stamp is not None else math.nan
            tick["get_position_s"], tick["get_velocity_s"], tick["get_torque_s"] = d0, d1, d2
            tick["set_torque_s"] = d_set
            tick["command_age_s"] = age
            tick["stale"] = float(stale)
            tick["tau1_sent_nm"], tick["tau2_sent_nm"] = float(sent[0]), float(sent[1])
            tick["iteration"] = float(self.iterations)
            tick["live"] = float(live)
            tick["late_s"] = late
            tick["answer_latency_s"] = latency
            self.latencies_s.append(latency)
            self.read_tails_s.append(0.5 * d0 + d1 + d2)
            if prev_stamp is not None:
                self.sample_steps_s.append((r.stamp_ns - prev_stamp) * 1e-9)
            prev_stamp = r.stamp_ns
            self.on_tick(tick)
            self.last_iteration = end
            if late > self.max_late_s:
                self.max_late_s = late
            if not live:
                answered_run = answered_run + 1 if answered else 0
                best_run = max(best_run, answered_run)
                if answered_run >= c.live_after_answers or end - t_first >= c.live_timeout_s:
                    self._go_live(r, best_run, t_first)
            # Absolute schedule: the next slot on the grid t_first + k * period.
            next_t += period
            now = self._mono()
            if now < next_t:
                self._sleep(next_t - now)
            elif now - next_t >= period:      # whole periods missed: skip them, stay on the grid
                skipped = int((now - next_t) // period)
                next_t += skipped * period
                self.overruns += 1
                self.missed_periods += skipped

    def timing_summary(self) -> dict[str, Any]:
        """Answer latency (ms) percentiles (a sample not answered counts as infinitely late;
        ``max`` is over the answered ones), where the worst answers fell (``latency_worst``:
        [s since the first sample, ms]), iterations without a fresh answer, period SD (ms)."""
        lat = np.array(self.latencies_s, dtype=float)   # a copy: the loop may still append
        n = int(lat.size)
        wait = self.config.answer_wait_periods * self.config.control_period_s
        fresh = int(np.count_nonzero(lat <= wait + 1e-9))
        ms = np.where(np.isfinite(lat), lat, np.inf) * 1e3
        # Samples whose own platform requests (after the stamp) left no time for a fresh answer.
        tails = np.array(self.read_tails_s, dtype=float)[:n]
        no_time = int(np.count_nonzero(tails >= wait)) if tails.size == n else 0
        out: dict[str, Any] = {"iterations": n, "not_fresh": n - fresh,
                               "not_fresh_share": (n - fresh) / n if n else math.nan,
                               "fresh_limit_ms": wait * 1e3, "platform_left_no_time": no_time,
                               "not_fresh_with_time": int(np.count_nonzero(~(lat <= wait + 1e-9)
                                                                           & (tails < wait)))
                               if tails.size == n else n - fresh}
        for name, q in (("p50", 50.0), ("p99", 99.0), ("p99_9", 99.9)):
            v = float(np.percentile(ms, q, method="higher")) if n else math.nan
            out[f"latency_{name}_ms"] = v if math.isfinite(v) else None   # None: not answered
        answered = ms[np.isfinite(ms)]
        out["latency_max_ms"] = float(answered.max()) if answered.size else None
        steps = np.array(self.sample_steps_s, dtype=float)
        # Where the worst answers fell: [s since the first sample, ms], worst first.
        t_s = np.concatenate([[0.0], np.cumsum(steps)])[:n] if steps.size == n - 1 else None
        worst = np.argsort(-np.where(np.isfinite(ms), ms, -1.0))[:WORST_ANSWERS] if n else []
        out["latency_worst"] = ([[round(float(t_s[i]), 4), round(float(ms[i]), 3)] for i in worst
                                 if math.isfinite(ms[i])] if t_s is not None else [])
        out["period_mean_ms"] = float(steps.mean() * 1e3) if steps.size else None
        out["period_sd_ms"] = float(steps.std() * 1e3) if steps.size > 1 else None
        return out

    def status(self) -> dict[str, Any]:
        """JSON-ready summary for /safety/status (no token, no session token)."""
        s = self.session
        return {"source": NODE_NAME, "phase": self.phase,
                "state": "tripped" if self.fault else ("stopped" if self.phase == "stopped" else "ok"),
                "reason": self.reason, "detail": self.detail,
                "experiment_type": self.config.experiment_type, "cell_id": self.config.cell_id,
                "livestream_url": s.livestream_url, "video_url": s.video_url,
                "remaining_s": None if s.t_end is None or s.stopped else round(s.remaining_s(), 3),
                "last_tau_sent_nm": s.last_tau_sent.tolist(), "stop_errors": list(s.stop_errors),
                "max_abs_velocity_rad_s": self.max_abs_velocity,
                "live": self.live,
                "counters": {"iterations": self.iterations, "stale_commands": self.stale,
                             "stale_commands_live": self.stale_live,
                             "overruns": self.overruns, "missed_periods": self.missed_periods,
                             "clipped": s.clipped, "requests": s.requests},
                "max_call_s": dict(self.max_call_s), "max_late_s": self.max_late_s,
                **({"timing": self.timing_summary()} if self.phase == "stopped" else {})}


__all__ = [
    "BridgeConfig", "BridgeLoop", "CLIENT_MODULE", "CONFIG_PATH", "ClientMissingError",
    "CloudPendulumSession", "INSTALL_HINT", "NODE_NAME", "Reading", "STOP_REASONS", "Secret",
    "SessionError", "TIMING_FIELDS", "TOKEN_ENV", "TokenError", "import_client_class", "mask",
    "read_token",
]
