"""Test double of ``cloudpendulumclient.client.Client`` on top of ``SimPlant``, in real time.

Implements the documented API (see ``dp_hardware_bridge.cloudpendulum``).  The plant advances
by wall time: every request first steps the ``SimPlant`` with the torque last set, one
``period_s`` at a time (the cell's internal cycle: use a short one, e.g. 1 ms, for a fine time
resolution; a step costs about 30 us), over every period that has ended by the wall time since
the session started (a slow client therefore sees a plant that moved on, as on the hardware;
a reading is at most one period old, never ahead of the wall clock).  Like the service:
the session ends at its booked time, when no request arrives for 2 s, on ``stop_experiment``
or on a platform safety exception; requests on an ended session raise ``RuntimeError``; the
torque is zero once it ended.  ``Acrobot`` / ``Pendubot`` select the plant's robot
(``DoublePendulum`` uses ``robot``).

Fault injection (for tests): ``fail_at`` {method: t_s} raises ``RuntimeError`` on the first
call of ``method`` at or after session time t_s (the session goes on); ``stall_at`` {method:
(t_s, duration_s)} makes the first such call block for duration_s; ``echo_token_in_errors``
puts the user token into error messages (a careless server), to test masking.

The plant's ``command_latency_steps`` is replaced by the ``command_latency_steps`` argument
(default 0): the torque set at wall time t acts from the first plant period starting after t,
so the latency is the real one of the requests and the graph.  ``monotonic`` and ``sleep``
replace the wall clock (s) for tests on a virtual clock.

Platform call times (``call_times``): "" (default) answers every request at once; "cell202"
replays the durations of the requests measured in a real control run of cell 202
(``data/cell202_call_times.npz``, see ``data/README.md``: get_q, get_dq, set_u; get_torque
replays get_dq's), in order and cyclically, one sequence per request kind.  A request of
duration d acts on the plant at its middle (the plant is simulated d/2 ahead of the request's
start, with the torque then in force: only the caller's thread talks to the client) and
returns after one sleep of d, as a request blocked on the network for d does.

No user token is needed: without one the bridge uses ``dry_run_token`` (the fake account's);
``Client()`` with no arguments (a dry run through ``client_module``) accepts any token, so a
user whose ``$CLOUDPENDULUM_TOKEN`` holds a real one is not refused either (``valid_tokens``
None; tests pass the tokens they want accepted).

``Client()`` with no arguments works (``client_module: dp_hardware_bridge.fake_client``); its
plant options then come from ``$DP_FAKE_CLIENT`` (JSON of ``SimPlantConfig`` fields plus the
keys of ``FakeClient.__init__``), e.g. ``{"velocity_noise_rad_s": 0.0, "fail_at": {...}}``.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import fields, replace
from importlib import resources
from typing import Any

import numpy as np

from .sim_plant import SimPlant, SimPlantConfig

VALID_TOKEN = "fake-user-token"
_ROBOTS = {"Acrobot": "acrobot", "Pendubot": "pendubot"}
#: ``call_times`` choices: name -> (file in dp_hardware_bridge/data, unit s).
CALL_TIME_SETS = {"cell202": ("cell202_call_times.npz", 1e-5)}
#: Which recorded sequence each request replays (the recording has no get_torque time).
_CALL_KEYS = {"get_position": "get_q", "get_velocity": "get_dq", "get_torque": "get_dq",
              "set_torque": "set_u"}


def load_call_times(name: str) -> dict[str, np.ndarray]:
    """The shipped call-time sequences ``name`` (``CALL_TIME_SETS``): request -> durations (s)."""
    if name not in CALL_TIME_SETS:
        raise ValueError(f"call_times '{name}': expected '' or one of {sorted(CALL_TIME_SETS)}")
    file, unit = CALL_TIME_SETS[name]
    path = resources.files("dp_hardware_bridge") / "data" / file
    with resources.as_file(path) as p, np.load(p) as data:
        seqs = {k.rsplit("_", 1)[0]: data[k].astype(float) * unit for k in data.files}
    return {req: seqs[key] for req, key in _CALL_KEYS.items()}


class FakeClient:
    """``Client`` of the organisers, simulated. Inspect ``plant``, ``torque_log``, ``calls``, ``ended``."""

    def __init__(self, plant_config: SimPlantConfig | None = None, *,
                 valid_tokens: tuple[str, ...] | None = (VALID_TOKEN,),
                 robot: str = "acrobot", session_timeout_s: float = 2.0, booking_delay_s: float = 0.0,
                 fail_at: dict[str, float] | None = None,
                 stall_at: dict[str, tuple[float, float]] | None = None,
                 echo_token_in_errors: bool = False, command_latency_steps: int = 0,
                 call_times: str = "",
                 cells: tuple[tuple[int, str], ...] = (
                     (201, "DoublePendulum"), (202, "DoublePendulum"), (203, "DoublePendulum"),
                     (204, "DoublePendulum")),
                 monotonic: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if plant_config is None:
            plant_config, extra = _env_options()
            fail_at = fail_at if fail_at is not None else extra.pop("fail_at", None)
            stall_at = stall_at if stall_at is not None else extra.pop("stall_at", None)
            echo_token_in_errors = bool(extra.pop("echo_token_in_errors", echo_token_in_errors))
            robot = str(extra.pop("robot", robot))
            call_times = str(extra.pop("call_times", call_times))
            if valid_tokens == (VALID_TOKEN,):                   # a dry run: any token
                valid_tokens = extra.pop("valid_tokens", None)
        # The wall-clock delay of the requests is the real command latency; the plant's own
        # latency model would count it twice, so it is replaced (default 0 extra periods).
        self.plant_config = replace(plant_config, command_latency_steps=int(command_latency_steps))
        self.valid_tokens = None if valid_tokens is None else tuple(valid_tokens)
        self.robot = robot
        self.session_timeout_s = session_timeout_s
        self.booking_delay_s = booking_delay_s
        self.fail_at = dict(fail_at or {})
        self.stall_at = {k: tuple(v) for k, v in (stall_at or {}).items()}
        self.echo = echo_token_in_errors
        self.cells = [{"cell_id": c, "cell_type": t} for c, t in cells]
        self.call_times = call_times
        self._durations = load_call_times(call_times) if call_times else {}
        self._call_index = dict.fromkeys(self._durations, 0)
        self._mono, self._sleep = monotonic, sleep     # injectable, for tests on a virtual clock
        self._lock = threading.RLock()
        self.plant: SimPlant | None = None
        self.session: str | None = None
        self.user_token: str = ""
        self.booking: dict[str, Any] = {}
        self.kp: list[float] | None = None
        self.kd: list[float] | None = None
        self.tau = np.zeros(2)
        self.torque_log: list[tuple[float, float, float]] = []   # (session t, tau1, tau2) per set_torque
        self.calls: dict[str, int] = {}
        self.ended: str | None = None       # why the session ended
        self.stopped_by_client = False
        self._zero = np.zeros(2)
        self._t0 = 0.0
        self._last_request = 0.0
        self._n = 0

    @property
    def dry_run_token(self) -> str:
        """The fake account's token: a dry run needs no real one."""
        return self.valid_tokens[0] if self.valid_tokens else VALID_TOKEN

    def _duration(self, name: str) -> float:
        """The replayed duration (s) of this request (0 without ``call_times``); advances."""
        seq = self._durations.get(name)
        if seq is None:
            return 0.0
        i = self._call_index[name]
        self._call_index[name] = i + 1
        return float(seq[i % len(seq)])

    # -------------------------------------------------------- account

    def _check_user(self, user_token: str) -> None:
        ok = bool(user_token) if self.valid_tokens is None else user_token in self.valid_tokens
        if not ok:
            raise RuntimeError(f"invalid user token{' ' + user_token if self.echo else ''}")

    def get_user_info(self, user_token: str) -> dict[str, Any]:
        self._check_user(user_token)
        return {"user_name": "fake", "max_experiment_length": 60, "experiment_types":
                ["DoublePendulum", "Acrobot", "Pendubot"]}

    def get_cells(self, user_token: str) -> list[dict[str, Any]]:
        self._check_user(user_token)
        return [dict(c) for c in self.cells]

    # -------------------------------------------------------- session

    def start_experiment(self, user_token: str, experiment_type: str, experiment_time: float,
                         preparation_time: float = 0.0, record: bool = False, initial_state: Any = None,
                         cell_id: int | None = None) -> tuple[str, str]:
        self._count("start_experiment")
        self._check_user(user_token)
        if cell_id is not None and cell_id not in [c["cell_id"] for c in self.cells]:
            raise RuntimeError(f"unknown cell {cell_id}")
        if not 0 < experiment_time <= 60:
            raise RuntimeError(f"experiment_time {experiment_time} s not in (0, 60]")
        robot = _ROBOTS.get(experiment_type, self.robot)
        x0 = [0.0, 0.0, 0.0, 0.0]
        if initial_state is not None:
            x0[:2] = [float(v) for v in initial_state]
        if self.booking_delay_s:
            self._sleep(self.booking_delay_s)
        with self._lock:
            self.plant = SimPlant(replace(self.plant_config, robot=robot, initial_state=x0))
            self.user_token = user_token
            self._n += 1
            self.session = f"fake-session-{self._n}"
            self.booking = {"experiment_type": experiment_type, "experiment_time": float(experiment_time),
                            "preparation_time": float(preparation_time), "record": bool(record),
                            "initial_state": initial_state, "cell_id": cell_id}
            self.ended = None
            self.tau = np.zeros(2)
            self._t0 = self._last_request = self._mono()
        return self.session, f"https://fake.cloudpendulum/live/{self.session}"

    def _session_time(self) -> float:
        return self._mono() - self._t0

    def _request(self, name: str, session: str, ahead_s: float = 0.0) -> None:
        """Common part of every session request: liveness, fault injection, plant catch-up
        (to ``ahead_s`` after now: where a replayed request acts)."""
        self._count(name)
        now = self._mono()
        with self._lock:
            if self.session is None or session != self.session:
                raise RuntimeError(f"{name}: unknown session")
            if self.ended is None and now - self._last_request > self.session_timeout_s:
                self._end(f"no request for {now - self._last_request:.2f} s")
            self._last_request = now
            self._catch_up(ahead_s)
            if self.ended is not None:
                raise RuntimeError(f"{name}: session ended ({self.ended})"
                                   + (f" for user {self.user_token}" if self.echo else ""))
            t = self._session_time()
            if name in self.fail_at and t >= self.fail_at[name]:
                del self.fail_at[name]
                raise RuntimeError(f"{name}: internal server error"
                                   + (f" (token {self.user_token})" if self.echo else ""))
            stall = self.stall_at.get(name)
        if stall is not None and t >= stall[0]:
            del self.stall_at[name]
            self._sleep(stall[1])
            with self._lock:
                self._last_request = self._mono()  # the server answered late
                self._catch_up()

    def _catch_up(self, ahead_s: float = 0.0) -> None:
        p = self.plant
        if p is None:
            return
        t = self._session_time() + ahead_s
        limit = self.booking["experiment_time"]
        target = min(t, limit) + 1e-9
        h = p.config.period_s
        # Causal, like the cell's own motor loop: only whole periods that have ended are
        # simulated, so a reading shows the latest finished period (never the future) and a
        # torque set now acts from the next period boundary on.
        while p.t + h <= target and self.ended is None:
            p.step(self.tau)
            if p.exception is not None:
                self._end(f"safety exception: {p.exception}")
        if self.ended is None and t >= limit:
            self._end("booked time over")
        if self.ended is not None:
            # the pendulum keeps moving freely with zero torque until the client looks again
            while p.t + h <= min(t, limit + 5.0) + 1e-9:
                p.step(self._zero)

    def _end(self, why: str) -> None:
        if self.ended is None:
            self.ended = why
            self.tau = np.zeros(2)

    def _count(self, name: str) -> None:
        self.calls[name] = self.calls.get(name, 0) + 1

    def set_impedance_controller_params(self, kp: Any, kd: Any, session: str) -> None:
        self._request("set_impedance_controller_params", session)
        self.kp, self.kd = list(np.atleast_1d(kp).astype(float)), list(np.atleast_1d(kd).astype(float))

    def get_position(self, session: str) -> list[float]:
        return self._read("get_position", session, "q")

    def get_velocity(self, session: str) -> list[float]:
        return self._read("get_velocity", session, "dq")

    def get_torque(self, session: str) -> list[float]:
        return self._read("get_torque", session, "effort")

    def _read(self, name: str, session: str, field: str) -> list[float]:
        """One replayed-duration request reading ``field`` of the plant's sample (at its middle)."""
        d = self._duration(name)
        self._request(name, session, ahead_s=0.5 * d)
        out = getattr(self.plant.measure(), field).tolist()
        if d:
            self._sleep(d)
        return out

    def set_torque(self, tau: Any, session: str) -> None:
        d = self._duration("set_torque")
        try:
            self._set_torque(tau, session, 0.5 * d)
        finally:
            if d:
                self._sleep(d)

    def _set_torque(self, tau: Any, session: str, ahead_s: float) -> None:
        self._request("set_torque", session, ahead_s=ahead_s)
        t = np.asarray(tau, dtype=float).reshape(2)
        if self.kp is None or any(self.kp) or any(self.kd or [0.0]):
            raise RuntimeError("set_torque before pure torque mode (kp = kd = 0)")
        with self._lock:
            self.tau = t
            self.torque_log.append((self._session_time(), float(t[0]), float(t[1])))

    def stop_experiment(self, session: str) -> str:
        self._count("stop_experiment")
        with self._lock:
            if self.session is None or session != self.session:
                raise RuntimeError("stop_experiment: unknown session")
            self._catch_up()
            already = self.ended
            self._end("stopped by the client")
            self.stopped_by_client = already is None
        if already is not None and already != "stopped by the client" and "no request" in already:
            raise RuntimeError(f"stop_experiment: session ended ({already})")
        return f"https://fake.cloudpendulum/video/{session}.mp4"


def _env_options() -> tuple[SimPlantConfig, dict[str, Any]]:
    raw = json.loads(os.environ.get("DP_FAKE_CLIENT", "{}") or "{}")
    names = {f.name for f in fields(SimPlantConfig)}
    cfg = SimPlantConfig(**{k: v for k, v in raw.items() if k in names})
    return cfg, {k: v for k, v in raw.items() if k not in names}


#: The name the bridge looks up in ``client_module``.
Client = FakeClient

__all__ = ["CALL_TIME_SETS", "Client", "FakeClient", "VALID_TOKEN", "load_call_times"]
