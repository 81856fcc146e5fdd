"""SQP-RTI NMPC (one Gauss-Newton QP per update) tracking an offline swing-up reference.

Per update: ``feedback(t, x)`` (state in -> command out: one compiled call that sets up the QP
from the measurement, one DAQP solve) and then ``prepare()`` (iterate update, shift, one
compiled call that linearises all stages and condenses).  ``step`` does both.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from dp_model import (
    RK4_STABLE_Z_MAX,
    BaseParams,
    BufferedFunction,
    load_params,
    multi_step_function,
    stable_rk4_substeps,
)
from dp_model.robots import get_robot

from .codegen import compiled
from .condensing import QpLayout, build_feedback_setup, build_preparation, qp_structure
from .config import NmpcConfig, load_config
from .interface import ControllerBase, Diagnostics, Mode, RunRecord, Status
from .terminal import hold_start_index, tracking_lqr_costs, upright_lqr_cost


@functools.lru_cache(maxsize=8)
def _rti_functions(N: int, active: tuple[int, ...], node_substeps: int, latency_substeps: int,
                   eps: float, single: bool, m: int, codegen: bool, flags: tuple[str, ...]
                   ) -> tuple[ca.Function, ca.Function, QpLayout]:
    """The preparation and feedback functions of one NMPC structure (the model's parameters are
    their input), built and compiled once per process. A rebuild after an identification then
    costs about 8 instead of 143 ms of CPU (decision 0060), in a thread beside the loop; each
    controller calls them on its own buffers (``BufferedFunction``)."""
    prep, layout = build_preparation(N, list(active), node_substeps, eps, single, m)
    fb = build_feedback_setup(N, list(active), eps, m, latency_substeps)
    if codegen:
        tag = f"rti_N{N}_s{node_substeps}_l{latency_substeps}_m{m}_{'_'.join(map(str, active))}"
        prep, fb = compiled([prep, fb], list(flags), name=tag)
    return prep, fb, layout


#: The terminal weight (4 x 4, column-major) inside the preparation's weight vector ``w``:
#: [Q (4), W_terminal (16), R (nu), Z, z, vmax, dt] (``condensing.build_preparation``).
_W_TERMINAL = slice(4, 20)


class RtiController(ControllerBase):
    """SQP-RTI tracking controller.

    Parameters
    ----------
    params : BaseParams
        Controller model.
    X_ref : (4, n) reference states on the ``dt`` grid, U_ref : (2, n-1) reference torques.
    config : NmpcConfig
        Horizon, weights, bounds, solver options (``dt`` must equal ``config.node_dt_s``).
    """

    def __init__(self, params: BaseParams, X_ref: np.ndarray, U_ref: np.ndarray, dt: float,
                 config: NmpcConfig) -> None:
        if not math.isclose(dt, config.node_dt_s, rel_tol=1e-9):
            raise ValueError(f"reference dt {dt} s differs from the NMPC node_dt_s "
                             f"{config.node_dt_s} s")
        X_ref = np.asarray(X_ref, dtype=float)
        U_ref = np.asarray(U_ref, dtype=float)
        if X_ref.shape[0] != 4 or U_ref.shape != (2, X_ref.shape[1] - 1):
            raise ValueError(f"reference shapes X {X_ref.shape}, U {U_ref.shape}: "
                             "expected (4, n) and (2, n-1)")
        if not (np.isfinite(X_ref).all() and np.isfinite(U_ref).all()):
            raise ValueError("reference contains non-finite values")
        self.config = config
        self.params = params
        N = config.horizon
        self.N = N
        self.active = config.active_joints
        nu = len(self.active)
        self.nu = nu

        eps = config.model_coulomb_eps_rad_s
        m = min(int(config.soft_rows), 2 * N)
        # RK4 steps within the stability limit of the model's stiff friction at rest (README,
        # "Integration per 20 ms node").
        self.node_substeps = stable_rk4_substeps(config.node_dt_s, params, eps,
                                                 minimum=config.rk4_substeps)
        self.latency_substeps = stable_rk4_substeps(config.latency_compensation_s, params, eps)
        # The next-update prediction (spec model, eps 0.05) only needs to stay stable.
        self.predict_substeps = stable_rk4_substeps(config.control_period_s, params,
                                                    z_max=RK4_STABLE_Z_MAX)
        prep, fb, layout = _rti_functions(N, tuple(self.active), self.node_substeps,
                                          self.latency_substeps, eps, config.shooting == "single",
                                          m, config.codegen, tuple(config.codegen_flags))
        self.layout: QpLayout = layout
        Hs, As, self._H_const, self._A_const = qp_structure(layout, config.slack_Z)
        opts: dict[str, Any] = {"error_on_fail": False}
        if config.qp_solver == "qpoases":
            opts.update({"printLevel": "none"})
        self._qp_fn = ca.conic("rti_qp", config.qp_solver, {"h": Hs, "a": As}, opts)
        self._prep = BufferedFunction(prep)
        self._fb = BufferedFunction(fb)
        self._qp = BufferedFunction(self._qp_fn)
        self._single = config.shooting == "single"
        self._wire_buffers()

        # Padded reference (hold the last node) so any window is one slice.
        n = X_ref.shape[1]
        self.n_ref = n
        Ua = U_ref[self.active, :]
        self._Xpad = np.concatenate([X_ref, np.repeat(X_ref[:, -1:], N + 2, axis=1)], axis=1)
        self._Upad = np.concatenate([Ua, np.zeros((nu, N + 2))], axis=1)
        self._Xdiff = np.diff(self._Xpad, axis=1)   # node-to-node increments (interpolation)
        self._Udiff = np.diff(self._Upad, axis=1)
        self.X_ref, self.U_ref, self.dt = X_ref, U_ref, dt

        # Stall hedge: node weights of a torque held stall_hedge_s, int_0^H 2 (H - s) ds per node.
        H = config.stall_hedge_s
        edges = np.minimum(np.arange(N + 1) * dt, H)
        w = (H - edges[:-1]) ** 2 - (H - edges[1:]) ** 2
        self._hedge_w = w[:max(1, int(np.count_nonzero(w > 0)))] / w.sum() if H > 0 else np.ones(1)
        self._burst = (math.inf, -math.inf)     # (first stall, end) of the last burst, stamps s
        self.stall_hedged_updates = 0

        self._ub_full = np.asarray(config.torque_upper(), dtype=float)
        ub = self._ub_full[self.active]
        self._ubu, self._lbu = ub, -ub
        slew = np.asarray(config.slew_rate_nm_s, dtype=float) if config.slew_rate_nm_s else None
        self._slew = (slew[self.active] * config.control_period_s if slew is not None
                      else np.full(nu, 1e20))
        R_a = np.asarray(config.R, dtype=float)[self.active]
        tail = [config.slack_Z, config.slack_z, config.velocity_max_rad_s, dt]
        Qf_diag = np.diag(np.asarray(config.Qf, dtype=float))
        self._w_track = np.concatenate([config.Q, Qf_diag.ravel(order="F"), R_a, tail])
        self.hold_start = hold_start_index(X_ref)
        self._P_track: np.ndarray | None = None    # (n + N + 2, 16) terminal weights ("tvlqr")
        if config.terminal_cost_hold in ("lqr", "lqr_always", "tvlqr"):
            Q = np.asarray(config.Q, dtype=float)
            P = upright_lqr_cost(params, self.active, Q, R_a, dt, self.node_substeps)
            self._w_hold = np.concatenate([config.Q, P.ravel(order="F"), R_a, tail])
            if config.terminal_cost_hold == "tvlqr":
                Ps = tracking_lqr_costs(params, self.active, Q, R_a, dt, self.node_substeps, X_ref,
                                        U_ref, P, self.hold_start)
                flat = Ps.transpose(0, 2, 1).reshape(n, 16)      # column-major per node
                self._P_track = np.concatenate([flat, np.repeat(flat[-1:], N + 2, axis=0)])
                self._P_diff = np.diff(self._P_track, axis=0)    # as _Xdiff (interpolation)
        else:
            self._w_hold = self._w_track.copy()
        if config.terminal_cost_hold in ("lqr_always", "tvlqr"):
            self._w_track = self._w_hold
        self._weights[...] = self._w_track
        self._hold_weights = False
        pv = params.to_vector()
        self._prep.input("p")[...] = pv
        fb = self._fb
        fb.input("p")[...] = pv
        fb.input("vmax")[...] = config.velocity_max_rad_s
        fb.input("z")[...] = config.slack_z
        fb.input("lbu")[...] = self._lbu
        fb.input("ubu")[...] = self._ubu
        fb.input("slew")[...] = self._slew
        fb.input("tau_lat")[...] = config.latency_compensation_s
        self._predict = BufferedFunction(multi_step_function(self.predict_substeps))
        self._predict.input("p")[...] = pv
        self.reset()

    # ------------------------------------------------------------------ construction helpers

    @classmethod
    def from_files(cls, params_path: str | Path, reference_path: str | Path, robot: str,
                   mode: str = "compliant", config: NmpcConfig | None = None) -> RtiController:
        """Controller for ``robot``/``mode`` from a parameter YAML and a reference ``.npz``.

        The reference must have been computed for exactly these parameters (sha256), this robot
        and this mode; otherwise a ValueError names the file and the mismatching field.
        """
        from dp_reference.reference_file import load_reference

        params = load_params(params_path)
        ref = load_reference(reference_path, params=params, robot=robot, mode=mode)
        cfg = config or load_config(robot, mode)
        if cfg.robot != robot or cfg.mode != mode:
            raise ValueError(f"config is for {cfg.robot}/{cfg.mode}, not {robot}/{mode}")
        return cls(params, ref.X, ref.U, ref.dt, cfg)

    def _wire_buffers(self) -> None:
        """Share memory between producer outputs and consumer inputs (no copies in the loop)."""
        P, Fb, Qp = self._prep, self._fb, self._qp
        for name in ("g0", "F"):
            Fb.bind_input(name, P.output(name))
        for name in ("g", "lba", "uba", "lbx", "ubx"):
            Qp.bind_input(name, Fb.output(name))
        # The feedback reads ubar straight from the preparation's input.
        Fb.bind_input("ubar", P.input("ubar"))
        L = self.layout
        N, nu = L.N, L.nu
        # QP matrices: constant slack blocks once, torque blocks copied after each preparation.
        self._qp_h = Qp.input("h").reshape((L.nv, L.nv), order="F")
        self._qp_a = Qp.input("a").reshape((L.nc, L.nv), order="F")
        self._qp_h[...] = self._H_const
        self._qp_a[...] = self._A_const
        self._Huu = P.output("H").reshape((L.n_du, L.n_du), order="F")
        self._Gv = P.output("Gv").reshape((L.n_vel, L.n_du), order="F")
        self._Vc = P.output("Vc")
        self._CV = P.output("CV").reshape((L.n_vel, 4), order="F")
        self._Vs = Fb.input("Vs")
        self._CVs = Fb.input("CVs").reshape((L.m, 4), order="F")
        self.soft_rows = np.arange(L.m)
        self._qp_x = Qp.output("x")
        self._qp_cost = Qp.output("cost")
        self._d = Fb.output("d")
        self._x0 = Fb.output("x0")
        self._Phi = P.output("Phi")
        self._Gam = P.output("Gam")
        self._c = P.output("c")
        self._xbar_sim = P.output("xbar_sim").reshape((4, N + 1), order="F")
        self._Phi_m = self._Phi.reshape((4 * N, 4), order="F")
        self._Gam_m = self._Gam.reshape((4 * N, L.n_du), order="F")
        # Views of the preparation inputs (column-major (4, N+1) etc.).
        self._xbar = P.input("xbar").reshape((4, N + 1), order="F")
        self._ubar = P.input("ubar").reshape((nu, N), order="F")
        self._xref = P.input("xref").reshape((4, N + 1), order="F")
        self._uref = P.input("uref").reshape((nu, N), order="F")
        self._weights = P.input("w")
        self._fb_xmeas = Fb.input("x_meas")
        self._fb_uprev = Fb.input("u_prev")
        self._fb_xbar0 = Fb.input("xbar0")

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Forget the start time and the iterate; the next ``step`` starts the reference clock."""
        self.t0: float | None = None
        self.ref_index = 0
        self._tau_prep = math.nan   # reference time (s since t0) the current QP was prepared for
        self.u_prev = np.zeros(2)
        self.failures = 0
        self.consecutive_failures = 0
        self.late_preparations = 0
        self.iterate_resets = 0
        self.updates = 0
        self._initialised = False
        self._last_ok = False
        self._last_t = 0.0
        self._t_prev: float | None = None    # the last update's stamp (stall detection)

    def reference_index(self, t: float) -> int:
        """floor((t - t0) / dt), clipped to the last node (the hold)."""
        return 0 if self.t0 is None else self._node_of(t - self.t0)

    def _node_of(self, tau: float) -> int:
        """Reference node at ``tau`` s after t0: floor(tau / dt), in [0, n - 1]."""
        return min(int(math.floor(max(tau, 0.0) / self.dt + 1e-9)), self.n_ref - 1)

    def _window_at(self, tau: float, out_x: np.ndarray, out_u: np.ndarray) -> None:
        """Reference nodes for a horizon starting ``tau`` s after t0 (floor or interpolated)."""
        N = self.N
        f = max(tau, 0.0) / self.dt
        i = self._node_of(tau)
        floor = self.config.reference_timing == "floor"
        fr = 0.0 if floor else min(max(f - i, 0.0), 1.0)
        if self._P_track is not None:      # the cost-to-go where the horizon ends (decision 0052)
            w = self._weights[_W_TERMINAL]
            np.multiply(self._P_diff[i + N], fr, out=w)
            w += self._P_track[i + N]
        else:
            self._set_terminal_weight((i if floor else f) + N >= self.hold_start)
        if floor:
            out_x[...] = self._Xpad[:, i:i + N + 1]
            out_u[...] = self._Upad[:, i:i + N]
            return
        np.multiply(self._Xdiff[:, i:i + N + 1], fr, out=out_x)
        out_x += self._Xpad[:, i:i + N + 1]
        np.multiply(self._Udiff[:, i:i + N], fr, out=out_u)
        out_u += self._Upad[:, i:i + N]

    def horizon_reference(self, tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The OCP data for a horizon starting ``tau`` s after t0, as the next preparation
        would use it: (x_ref (4, N+1), u_ref (nu, N), terminal weight (4, 4)). Copies."""
        xr, ur = np.empty_like(self._xref), np.empty_like(self._uref)
        saved, w_saved = self._hold_weights, self._weights.copy()
        self._window_at(tau, xr, ur)
        W = self._weights[_W_TERMINAL].reshape((4, 4), order="F").copy()
        self._hold_weights = saved
        self._weights[...] = w_saved
        return xr, ur, W

    def _set_terminal_weight(self, hold: bool) -> None:
        """LQR terminal cost once the horizon ends inside the upright hold (see terminal.py)."""
        if hold != self._hold_weights:
            self._weights[...] = self._w_hold if hold else self._w_track
            self._hold_weights = hold

    def _init_iterate(self, tau: float) -> None:
        self._window_at(tau, self._xref, self._uref)
        self._xbar[...] = self._xref
        self._ubar[...] = self._uref
        self._tau_prep = tau

    def _advance(self, tau: float) -> None:
        """Move the iterate and the reference window from the prepared time to ``tau``.

        The iterate is shifted by the elapsed fraction of a node (interpolated between nodes,
        the tail following the reference), so a 400 Hz update on a 20 ms grid warm-starts
        from a time-consistent guess.  In ``floor`` timing it moves by whole nodes only.
        """
        N = self.N
        if self.config.reference_timing == "floor":
            s = self._node_of(tau) - self._node_of(self._tau_prep)
        else:
            s = (tau - self._tau_prep) / self.dt
        if s <= 0:
            if s < 0:
                self._init_iterate(tau)
            self._tau_prep = tau
            return
        if s >= N:
            self._init_iterate(tau)
            return
        old_tail_x = self._xref[:, N].copy()
        old_tail_u = self._uref[:, N - 1].copy()
        j = int(math.floor(s))
        fr = s - j
        if j:
            self._xbar[:, :N + 1 - j] = self._xbar[:, j:].copy()
            self._ubar[:, :N - j] = self._ubar[:, j:].copy()
        self._window_at(tau, self._xref, self._uref)
        if j:
            self._xbar[:, N + 1 - j:] = self._xref[:, N + 1 - j:]
            self._ubar[:, N - j:] = self._uref[:, N - j:]
        if fr > 0:
            xb, ub = self._xbar, self._ubar
            last_x = xb[:, N] + (self._xref[:, N] - old_tail_x if not j else 0.0)
            last_u = ub[:, N - 1] + (self._uref[:, N - 1] - old_tail_u if not j else 0.0)
            xb[:, :N] += fr * (xb[:, 1:] - xb[:, :N])
            ub[:, :N - 1] += fr * (ub[:, 1:] - ub[:, :N - 1])
            xb[:, N] = last_x
            ub[:, N - 1] = last_u
        self._tau_prep = tau

    def _run_preparation(self) -> None:
        if not self._single:
            # Multiple shooting: an iterate whose node velocities left the physical range (the
            # linear prediction of the unstable upright followed past the platform limit) would
            # be linearised far from anything reachable: restart nodes 1..N from the reference.
            if np.abs(self._xbar[2:, 1:]).max() > self.config.iterate_reset_velocity_rad_s:
                self._xbar[:, 1:] = self._xref[:, 1:]
                self._ubar[...] = self._uref
                self.iterate_resets += 1
            # Multiple shooting: the gaps f(xbar_k) - xbar_{k+1} are ordinary differences, so
            # nodes 1..N must be on the angle branch of node 0 (the measurement's): after a
            # (re-)initialisation from the reference they may differ by whole turns.
            turns = np.round((self._xbar[:2, 1] - self._xbar[:2, 0]) / (2 * np.pi))
            if turns.any():
                self._xbar[:2, 1:] -= 2 * np.pi * turns[:, None]
        self._prep()
        if self._single:
            self._xbar[:, 1:] = self._xbar_sim[:, 1:]
        self._fb_xbar0[...] = self._xbar[:, 0]
        # QP assembly: torque block of H, and the m node velocities closest to the bound as
        # soft rows (the rest are at least that far below it at the linearisation point).
        L = self.layout
        self._qp_h[:L.n_du, :L.n_du] = self._Huu
        if L.m < L.n_vel:
            rows = np.argpartition(-np.abs(self._Vc), L.m - 1)[:L.m]
        else:
            rows = self.soft_rows
        self.soft_rows = rows
        G = self._Gv[rows]
        self._qp_a[:L.m, :L.n_du] = G
        self._qp_a[L.m:, :L.n_du] = G
        self._Vs[...] = self._Vc[rows]
        self._CVs[...] = self._CV[rows]

    # ------------------------------------------------------------------ the loop

    def feedback(self, t: float, x: np.ndarray) -> tuple[np.ndarray, Diagnostics]:
        """State in, command out: (u (2,) N m, diagnostics). Runs only the feedback QP when prepared."""
        x = np.asarray(x, dtype=float)
        # Scalar checks: numpy reductions on 4 numbers cost microseconds each in this path.
        if x.shape != (4,) or not math.isfinite(x[0] + x[1] + x[2] + x[3]):
            self.failures += 1
            self._last_ok = False
            return np.zeros(2), Diagnostics(Status.NAN_STATE, ref_index=self.ref_index, qp_iterations=0)
        if self.t0 is None:
            self.t0 = t
        tau = t - self.t0
        late_prep = False
        if not self._initialised:
            self._init_iterate(tau)
            self._xbar[:, 0] = x
            self._run_preparation()
            self._initialised = True
            late_prep = True
        elif abs(tau - self._tau_prep) > 0.25 * self.config.control_period_s:
            # The update came at another time than the preparation assumed (jitter, a gap).
            self._advance(tau)
            self._run_preparation()
            late_prep = True
            self.late_preparations += 1
        i = self.reference_index(t)
        self.ref_index = i
        self._fb_xmeas[...] = x
        self._fb_uprev[...] = self.u_prev
        self._fb()
        try:
            self._qp()
            ok = math.isfinite(float(self._qp_x.sum()))
        except RuntimeError:
            # The QP solver rejects ill-posed data (huge bounds from a diverged iterate): a failed
            # QP, not a dead loop; the preparation restarts the iterate after repeated failures.
            ok = False
        du = self._qp_x
        u = np.zeros(2)
        if ok:
            for c, j in enumerate(self.active):   # nu <= 2 scalars: cheaper than array ops
                ua = float(self._ubar[c, 0] + du[c])
                lo, hi = float(self._lbu[c]), float(self._ubu[c])
                if not lo - 1e-9 <= ua <= hi + 1e-9:
                    ok = False
                u[j] = min(max(ua, lo), hi)
        # A burst outlives reset() (it is the platform's, not the plan's): an interval of stamps.
        if self._t_prev is not None and t - self._t_prev > self.config.stall_gap_s:
            start = self._burst[0] if self._burst[0] <= t <= self._burst[1] else t
            self._burst = (start, t + self.config.stall_burst_s)
        self._t_prev = t
        if ok and self._burst[0] <= t <= self._burst[1] and self._hedge_w.size > 1:
            self._hedge(u)
        status = Status.OK
        if not ok:
            u[:] = 0.0
            status = Status.QP_FAILED
            self.failures += 1
            self.consecutive_failures += 1
        else:
            self.consecutive_failures = 0
        in_hold = tau >= self.hold_start * self.dt
        if ok and in_hold and self.config.hold_dither_nm > 0.0:
            # Square-wave dither on the driven joint in the upright hold: keeps the passive
            # joint's Coulomb friction from sticking it off upright (classic friction
            # compensation, Armstrong-Helouvry et al. 1994), which the Gauss-Newton model,
            # linearised at rest, cannot plan through.
            phase = math.sin(2 * math.pi * self.config.hold_dither_hz * tau)
            j = self.active[0] if self.nu == 1 else get_robot(self.config.robot).active
            u[j] = min(max(u[j] + math.copysign(self.config.hold_dither_nm, phase),
                           -self._ub_full[j]), self._ub_full[j])
        self._last_t = t
        self._last_ok = ok
        self.u_prev = u
        self.updates += 1
        return u, Diagnostics(status, Mode.HOLD if in_hold else Mode.SWING_UP, i,
                              float(self._qp_cost[0]), -1, late_prep)

    def _hedge(self, u: np.ndarray) -> None:
        """In a stall burst: ``u`` (in place) the plan's torque averaged over a hold of
        ``stall_hedge_s``, within the bounds and the slew limit around the previous command.
        A stall holds the sent torque 40-75 ms; the plan's first torque is meant for one period."""
        avg = self.planned_torques()[:, :self._hedge_w.size] @ self._hedge_w
        for c, j in enumerate(self.active):
            prev = float(self.u_prev[j])
            lo = max(float(self._lbu[c]), prev - float(self._slew[c]))
            hi = min(float(self._ubu[c]), prev + float(self._slew[c]))
            u[j] = min(max(float(avg[c]), lo), hi) if lo <= hi else u[j]
        self.stall_hedged_updates += 1

    def prepare(self) -> None:
        """Iterate update, shift to the expected next update time, linearise + condense."""
        N, nu = self.N, self.nu
        if self._last_ok:
            du = self._qp_x[:self.layout.n_du]
            dx = self._Phi_m @ self._d + self._Gam_m @ du + self._c
            self._xbar[:, 1:] += dx.reshape((N, 4)).T
            self._xbar[:, 0] = self._x0
            self._ubar += du.reshape((N, nu)).T
        if self.consecutive_failures >= self.config.max_consecutive_failures:
            self._init_iterate(self._tau_prep)
            self.consecutive_failures = 0
        tau_next = self._last_t + self.config.control_period_s - (self.t0 or 0.0)
        self._advance(tau_next)
        # Linearise the first stage at the state expected at the next update.
        pr = self._predict
        pr.input("x")[...] = self._x0
        pr.input("tau")[...] = self.u_prev
        pr.input("h")[...] = self.config.control_period_s / self.predict_substeps
        pr()
        self._xbar[:, 0] = pr.output("x_next")
        self._run_preparation()

    def record(self) -> RunRecord:
        return RunRecord(stall_hedged_updates=self.stall_hedged_updates)

    def planned_torques(self) -> np.ndarray:
        """(nu, N) driven-joint torques (N m) of the plan the last ``feedback`` solved, node by
        node (before the next ``prepare``)."""
        nu = self.nu
        return self._ubar + self._qp_x[:self.N * nu].reshape((self.N, nu)).T

    def predicted_trajectory(self) -> np.ndarray:
        """The current iterate xbar (4, N+1) (node 0 = linearisation state)."""
        return self._xbar.copy()
