"""Offline swing-up OCP of the spec (multiple shooting, CasADi SX + IPOPT), no ROS.

    min  sum_k U_k' R_ref U_k dt + w_T |X_N - x*|^2
    s.t. X_0 = 0, X_{k+1} = RK4(X_k, U_k, dt), |U| <= U_bar, |dq_i,k| <= 20 rad/s,
         cos q1_N = -1, sin q1_N = 0, q2_N = 0, dq_N = 0.

In ``compliant`` mode the passive-joint torque is not a decision variable: the dynamics see the
constant 0.0. In ``assisted`` mode it is bounded by ``assist_torque_nm``.

A cold start from a straight-line guess does not always converge (the compliant acrobot at
T = 3 s ends in IPOPT restoration failure), so ``solve_swing_up`` tries warm starts in order
(``WARM_STARTS``) and, when no duration is forced, searches T on a grid for the shortest that
converges. Every attempt is recorded.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import yaml

from dp_model import NU, NX, ROBOTS, BaseParams, rk4_expr
from dp_model.robots import MAIN_TORQUE_LIMIT_NM

X_STAR = np.array([math.pi, 0.0, 0.0, 0.0])
#: IPOPT outcomes accepted (the constraint checks of ``OcpSolution.converged`` apply as well).
CONVERGED_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")

#: Warm-start strategies (``OcpConfig.warm_starts``):
#: linear   - q1 ramp 0 -> pi, dq1 = pi / T, U = 0; solve the OCP directly.
#: relaxed  - same guess; first solve without the terminal constraints (terminal cost only,
#:            always feasible), then the full OCP from that iterate.
#: friction - the same guess, solved with the Coulomb terms cf1, cf2 scaled along
#:            ``friction_homotopy`` (0 = no Coulomb friction) up to the identified values. The
#:            smoothed Coulomb term makes RK4 at 20 ms stiff near dq = 0; without it the NLP is
#:            benign.
#: homotopy - compliant: solve the assisted OCP, shrink the passive bound along
#:            ``homotopy_passive_nm``, then solve the compliant OCP from it. assisted: start from
#:            the compliant solution (feasible for the assisted OCP).
#: seed     - (when given) a solution of a sibling problem, e.g. compliant for assisted.
#: previous_T - (T search only) the last attempt at the previous T, resampled in time.
WARM_STARTS = ("linear", "relaxed", "friction", "homotopy", "seed", "previous_T")


@dataclass(frozen=True)
class OcpConfig:
    """Settings of the swing-up OCP and its solve (SI units; see ``config/ocp.yaml``)."""

    duration_s: float = 3.0
    dt_s: float = 0.02
    hold_s: float = 3.0
    dq_max_rad_s: float = 20.0
    main_torque_nm: float = MAIN_TORQUE_LIMIT_NM
    assist_torque_nm: float = 0.005
    terminal_weight: float = 50.0
    r_ref_acrobot: tuple[float, float] = (5.0, 1.0)
    r_ref_pendubot: tuple[float, float] = (1.0, 1.0)
    rk4_substeps: int = 1
    seed_substeps: int = 0          # >0: solve with this many substeps first, seed the full solve
    duration_grid_s: tuple[float, ...] = (3.0, 3.2, 3.4, 3.6, 3.8, 4.0, 4.5, 5.0, 5.5, 6.0)
    warm_starts: tuple[str, ...] = ("linear", "relaxed", "friction", "homotopy")
    relaxed_terminal_weight: float = 50.0
    relaxed_max_iter: int = 1000
    homotopy_passive_nm: tuple[float, ...] = (0.005, 0.0025, 0.001, 0.0003)
    friction_homotopy: tuple[float, ...] = (0.0, 0.3, 0.5, 0.7, 0.85, 1.0)
    homotopy_max_iter: int = 800
    max_iter: int = 1500
    warm_mu_init: float = 1e-4
    warm_obj_scaling: float = 1000.0
    tol: float = 1e-8
    constr_viol_tol: float = 1e-10
    print_level: int = 5

    def r_ref(self, robot: str) -> np.ndarray:
        """diag(R_ref) (2,) of ``robot``."""
        return np.asarray(self.r_ref_acrobot if robot == "acrobot" else self.r_ref_pendubot, dtype=float)

    def torque_bounds(self, robot: str, mode: str) -> np.ndarray:
        """|U| bounds (2,) N m: main joint ``main_torque_nm``, passive 0 or ``assist_torque_nm``."""
        b = np.zeros(NU)
        r = ROBOTS[robot]
        b[r.active] = self.main_torque_nm
        b[r.passive] = 0.0 if mode == "compliant" else self.assist_torque_nm
        return b

    def nodes(self, duration_s: float) -> int:
        """Number of swing-up intervals N for a duration T."""
        n = int(round(duration_s / self.dt_s))
        if n < 2 or not math.isclose(n * self.dt_s, duration_s, abs_tol=1e-9):
            raise ValueError(f"duration {duration_s} s is not a multiple of dt = {self.dt_s} s")
        return n


def default_config_path() -> Path:
    return Path(str(resources.files("dp_reference") / "config" / "ocp.yaml"))


def load_ocp_config(path: str | Path | None = None, **overrides: Any) -> OcpConfig:
    """OcpConfig from YAML (default: the package's ``config/ocp.yaml``) plus overrides."""
    path = Path(path) if path is not None else default_config_path()
    doc = yaml.safe_load(path.read_text()) or {}
    names = {f.name for f in dataclasses.fields(OcpConfig)}
    unknown = sorted(set(doc) - names)
    if unknown:
        raise ValueError(f"{path}: unknown OCP setting(s) {unknown}; expected some of {sorted(names)}")
    doc.update(overrides)
    for f in dataclasses.fields(OcpConfig):
        if f.name in doc and isinstance(doc[f.name], list):
            doc[f.name] = tuple(doc[f.name])
    return OcpConfig(**doc)


@dataclass
class OcpSolution:
    """One IPOPT solve: X (4, N+1), U (2, N) full torques (passive row 0.0 if compliant)."""

    X: np.ndarray
    U: np.ndarray
    status: str
    success: bool
    iterations: int
    solve_time_s: float
    cost: float
    max_defect: float
    terminal_error: float

    @property
    def converged(self) -> bool:
        """IPOPT success (optimal or acceptable) with dynamics and terminal constraints met to 1e-8."""
        return (self.status in CONVERGED_STATUSES and self.max_defect < 1e-8
                and self.terminal_error < 1e-8)


# Bounded: one solver per (structure, n, IPOPT options) holds the expanded SX graph and exact
# Hessian, close to a gigabyte each; built on first use, at most four kept
# (docs/decisions/0015-ocp-solver-cache.md).
@lru_cache(maxsize=4)
def _solver(robot: str, compliant: bool, n: int, dt: float, r_ref: tuple[float, float],
            substeps: int, max_iter: int, tol: float, constr_viol_tol: float, print_level: int,
            mu_init: float, obj_scaling: float) -> tuple[ca.Function, int]:
    """Build (once per structure) the NLP solver; parameters are [p (12), terminal weight]."""
    active = ROBOTS[robot].active
    nu = 1 if compliant else NU
    p = ca.SX.sym("p", 12)
    w_term = ca.SX.sym("w_term")
    xs = [ca.SX.sym(f"x{k}", NX) for k in range(n + 1)]
    us = [ca.SX.sym(f"u{k}", nu) for k in range(n)]
    h = dt / substeps
    w: list[Any] = []
    g: list[Any] = []
    cost = 0
    for k in range(n):
        if compliant:   # the passive torque is the constant 0, not a bounded variable
            tau = ca.vertcat(us[k], 0) if active == 0 else ca.vertcat(0, us[k])
        else:
            tau = us[k]
        xk = xs[k]
        for _ in range(substeps):
            xk = rk4_expr(xk, tau, h, p)
        g.append(xk - xs[k + 1])
        cost += dt * (r_ref[0] * tau[0] ** 2 + r_ref[1] * tau[1] ** 2)
        w += [xs[k], us[k]]
    w.append(xs[n])
    cost += w_term * ca.sumsqr(xs[n] - X_STAR)
    g += [ca.cos(xs[n][0]) + 1, ca.sin(xs[n][0])]
    nlp = {"x": ca.vertcat(*w), "f": cost, "g": ca.vertcat(*g), "p": ca.vertcat(p, w_term)}
    opts = {"expand": True, "print_time": False,
            "ipopt": {"max_iter": max_iter, "tol": tol, "constr_viol_tol": constr_viol_tol,
                      "print_level": print_level, "sb": "yes", "mu_init": mu_init,
                      "obj_scaling_factor": obj_scaling}}
    return ca.nlpsol(f"swing_up_{robot}_{'c' if compliant else 'a'}_{n}", "ipopt", nlp, opts), nu


class SwingUpOcp:
    """The spec's OCP for one robot, mode structure and N; build once, solve many times.

    ``structure`` 'compliant' removes the passive torque; 'assisted' keeps it bounded by the
    ``passive_nm`` given to ``solve`` (used for the homotopy too).
    """

    def __init__(self, params: BaseParams, robot: str, structure: str, n: int, config: OcpConfig,
                 print_level: int | None = None, max_iter: int | None = None) -> None:
        if robot not in ROBOTS:
            raise ValueError(f"unknown robot {robot!r}; expected one of {sorted(ROBOTS)}")
        if structure not in ("compliant", "assisted"):
            raise ValueError(f"unknown mode {structure!r}; expected 'compliant' or 'assisted'")
        self.params, self.robot, self.structure, self.n, self.config = params, robot, structure, n, config
        self.active = ROBOTS[robot].active
        self.compliant = structure == "compliant"
        self._print_level = config.print_level if print_level is None else print_level
        self._max_iter = max_iter or config.max_iter
        self._key = (robot, self.compliant, n, config.dt_s, tuple(float(v) for v in config.r_ref(robot)),
                     int(config.rk4_substeps), self._max_iter, config.tol, config.constr_viol_tol,
                     self._print_level)
        self.nu = 1 if self.compliant else NU

    @property
    def solver(self) -> ca.Function:
        """IPOPT with its default barrier start and scaling (cold starts, fallback)."""
        return _solver(*self._key, 0.1, 1.0)[0]

    @property
    def warm_solver(self) -> ca.Function:
        """IPOPT with a small initial barrier and the cost scaled to O(1) (warm starts)."""
        return _solver(*self._key, self.config.warm_mu_init, self.config.warm_obj_scaling)[0]

    def _pack(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        u = U[[self.active]] if self.compliant else U
        blocks = [np.concatenate([X[:, k], u[:, k]]) for k in range(self.n)] + [X[:, self.n]]
        return np.concatenate(blocks)

    def _unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = NX + self.nu
        X = np.empty((NX, self.n + 1))
        U = np.zeros((NU, self.n))
        for k in range(self.n + 1):
            X[:, k] = w[k * s:k * s + NX]
            if k < self.n:
                if self.compliant:
                    U[self.active, k] = w[k * s + NX]
                else:
                    U[:, k] = w[k * s + NX:k * s + s]
        return X, U

    def _bounds(self, passive_nm: float, hard_terminal: bool) -> tuple[np.ndarray, ...]:
        c = self.config
        vmax = c.dq_max_rad_s
        xlb = np.array([-np.inf, -np.inf, -vmax, -vmax])
        ub_u = np.full(NU, c.main_torque_nm)
        ub_u[1 - self.active] = passive_nm
        ub_u = ub_u[[self.active]] if self.compliant else ub_u
        lb: list[np.ndarray] = []
        ub: list[np.ndarray] = []
        for k in range(self.n + 1):
            if k == 0:                                     # X_0 = hanging at rest
                lo = hi = np.zeros(NX)
            elif k == self.n and hard_terminal:            # q2_N = 0, dq_N = 0
                lo, hi = np.array([-np.inf, 0.0, 0.0, 0.0]), np.array([np.inf, 0.0, 0.0, 0.0])
            else:
                lo, hi = xlb, -xlb
            lb.append(lo)
            ub.append(hi)
            if k < self.n:
                lb.append(-ub_u)
                ub.append(ub_u)
        ng = NX * self.n + 2
        lbg = np.zeros(ng)
        ubg = np.zeros(ng)
        if not hard_terminal:                              # cos q1_N = -1, sin q1_N = 0 dropped
            lbg[-2:], ubg[-2:] = -np.inf, np.inf
        return np.concatenate(lb), np.concatenate(ub), lbg, ubg

    def solve(self, X0: np.ndarray, U0: np.ndarray, passive_nm: float | None = None,
              hard_terminal: bool = True, terminal_weight: float | None = None,
              warm: bool = False) -> OcpSolution:
        """Solve from the guess X0 (4, N+1), U0 (2, N); returns the (last) iterate and stats.

        ``warm``: the guess is a (near-)solution: start IPOPT with a small barrier
        (``warm_mu_init``) and the cost scaled to O(1) (``warm_obj_scaling``), so it stays near.
        """
        c = self.config
        if passive_nm is None:
            passive_nm = 0.0 if self.compliant else c.assist_torque_nm
        lbx, ubx, lbg, ubg = self._bounds(passive_nm, hard_terminal)
        w0 = np.clip(self._pack(np.asarray(X0, float), np.asarray(U0, float)), lbx, ubx)
        pv = np.concatenate([self.params.to_vector(),
                             [c.terminal_weight if terminal_weight is None else terminal_weight]])
        t0 = time.perf_counter()
        solver = self.warm_solver if warm else self.solver
        res = solver(x0=w0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, p=pv)
        wall = time.perf_counter() - t0
        st = solver.stats()
        X, U = self._unpack(np.asarray(res["x"]).reshape(-1))
        gv = np.asarray(res["g"]).reshape(-1)
        return OcpSolution(
            X=X, U=U, status=str(st["return_status"]), success=bool(st["success"]),
            iterations=int(st["iter_count"]), solve_time_s=float(st.get("t_wall_total", wall)),
            cost=float(res["f"]), max_defect=float(np.abs(gv[:-2]).max()),
            terminal_error=float(np.abs(X[:, -1] - X_STAR).max()))


def _final_solve(ocp: SwingUpOcp, X0: np.ndarray, U0: np.ndarray, attempts: list[dict[str, Any]],
                 T: float, strategy: str, stage: str, log: Log, passive_nm: float | None = None
                 ) -> OcpSolution:
    """Solve from a warm guess with the warm IPOPT settings, then (if needed) the default ones."""
    sol = ocp.solve(X0, U0, passive_nm=passive_nm, warm=True)
    _record(attempts, T, strategy, stage + " (warm IPOPT)", sol, log)
    if not sol.converged:
        sol = ocp.solve(X0, U0, passive_nm=passive_nm, warm=False)
        _record(attempts, T, strategy, stage + " (default IPOPT)", sol, log)
    return sol


def linear_guess(n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Straight line q1: 0 -> pi over N intervals, dq1 = pi / T, q2 = dq2 = 0, U = 0."""
    t = np.arange(n + 1) * dt
    T = n * dt
    X = np.vstack([math.pi * t / T, 0 * t, np.full_like(t, math.pi / T), 0 * t])
    return X, np.zeros((NU, n))


def resample(X: np.ndarray, U: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Stretch a solution to N = ``n`` intervals on normalised time (velocities rescaled)."""
    n0 = U.shape[1]
    s0 = np.linspace(0.0, 1.0, n0 + 1)
    s1 = np.linspace(0.0, 1.0, n + 1)
    Xn = np.vstack([np.interp(s1, s0, X[i]) for i in range(NX)])
    Xn[2:] *= n0 / n
    su0 = (np.arange(n0) + 0.5) / n0
    su1 = (np.arange(n) + 0.5) / n
    Un = np.vstack([np.interp(su1, su0, U[i]) for i in range(NU)])
    return Xn, Un


@dataclass
class SwingUpResult:
    """Outcome of ``solve_swing_up``: the chosen solution, its T and every attempt made."""

    robot: str
    mode: str
    duration_s: float
    solution: OcpSolution | None
    strategy: str | None
    attempts: list[dict[str, Any]] = field(default_factory=list)
    t_search: list[dict[str, Any]] = field(default_factory=list)
    duration_forced: bool = False

    @property
    def converged(self) -> bool:
        return self.solution is not None and self.solution.converged

    @property
    def total_iterations(self) -> int:
        return int(sum(a["iterations"] for a in self.attempts))

    @property
    def total_time_s(self) -> float:
        return float(sum(a["time_s"] for a in self.attempts))


Log = Callable[[str], None]


def _record(attempts: list[dict[str, Any]], T: float, strategy: str, stage: str,
            sol: OcpSolution, log: Log) -> None:
    attempts.append({"T": T, "strategy": strategy, "stage": stage, "status": sol.status,
                     "converged": sol.converged, "iterations": sol.iterations,
                     "time_s": round(sol.solve_time_s, 3), "cost": sol.cost,
                     "max_defect": sol.max_defect, "terminal_error": sol.terminal_error})
    log(f"[dp-reference] T={T:.2f} s {strategy}/{stage}: {sol.status}, {sol.iterations} it, "
        f"{sol.solve_time_s:.2f} s, cost {sol.cost:.6g}, defect {sol.max_defect:.1e}, "
        f"terminal {sol.terminal_error:.1e}")


def _try_at(params: BaseParams, robot: str, mode: str, n: int, config: OcpConfig,
            attempts: list[dict[str, Any]], log: Log, previous: OcpSolution | None,
            seed: OcpSolution | None, print_level: int | None
            ) -> tuple[OcpSolution | None, str | None, OcpSolution | None]:
    """Try the warm starts at one N. Returns (converged solution or None, strategy, last iterate)."""
    T = n * config.dt_s
    dt = config.dt_s
    main = SwingUpOcp(params, robot, mode, n, config, print_level)
    last: OcpSolution | None = None

    def relaxed(ocp: SwingUpOcp, tag: str, passive_nm: float | None = None) -> OcpSolution:
        X0, U0 = linear_guess(n, dt)
        relax = SwingUpOcp(params, robot, ocp.structure, n, config, print_level, config.relaxed_max_iter)
        s1 = relax.solve(X0, U0, passive_nm=passive_nm, hard_terminal=False,
                         terminal_weight=config.relaxed_terminal_weight)
        _record(attempts, T, tag, "terminal relaxed", s1, log)
        return _final_solve(ocp, s1.X, s1.U, attempts, T, tag, "full", log, passive_nm)

    strategies = (["seed"] if seed is not None else []) + list(config.warm_starts)
    if previous is not None and "previous_T" not in strategies:
        strategies.append("previous_T")
    for strategy in strategies:
        if strategy == "linear":
            sol = main.solve(*linear_guess(n, dt))
            _record(attempts, T, strategy, "full", sol, log)
        elif strategy == "relaxed":
            sol = relaxed(main, strategy)
        elif strategy == "friction":
            X, U = linear_guess(n, dt)
            scales = list(config.friction_homotopy) or [1.0]
            if scales[-1] != 1.0:
                scales.append(1.0)
            for f in scales:
                if f == 1.0:
                    sol = _final_solve(main, X, U, attempts, T, strategy, "cf x 1", log)
                    break
                ocp = SwingUpOcp(params.scaled(cf1=f, cf2=f), robot, mode, n, config, print_level,
                                 config.homotopy_max_iter)
                sol = ocp.solve(X, U, warm=f != scales[0])
                _record(attempts, T, strategy, f"cf x {f:g}", sol, log)
                X, U = sol.X, sol.U
        elif strategy == "homotopy" and mode == "compliant":
            assisted = SwingUpOcp(params, robot, "assisted", n, config, print_level)
            steps = list(config.homotopy_passive_nm) or [config.assist_torque_nm]
            s = assisted.solve(*linear_guess(n, dt), passive_nm=steps[0])
            _record(attempts, T, strategy, f"assisted {steps[0] * 1e3:g} mNm (linear)", s, log)
            if not s.converged:
                s = relaxed(assisted, strategy, passive_nm=steps[0])
            step_ocp = SwingUpOcp(params, robot, "assisted", n, config, print_level,
                                  config.homotopy_max_iter)
            for b in steps[1:]:
                s = step_ocp.solve(s.X, s.U, passive_nm=b, warm=True)
                _record(attempts, T, strategy, f"assisted {b * 1e3:g} mNm", s, log)
            U0 = s.U.copy()
            U0[ROBOTS[robot].passive] = 0.0
            sol = _final_solve(main, s.X, U0, attempts, T, strategy, "compliant", log)
        elif strategy == "homotopy":       # assisted from the compliant solution
            sub = dataclasses.replace(config, warm_starts=tuple(w for w in config.warm_starts
                                                                if w != "homotopy"))
            comp, _, _ = _try_at(params, robot, "compliant", n, sub, attempts, log, None, None,
                                 print_level)
            if comp is None:
                continue
            sol = _final_solve(main, comp.X, comp.U, attempts, T, strategy, "assisted", log)
        elif strategy == "seed":
            if seed is None:
                continue
            X0, U0 = resample(seed.X, seed.U, n) if seed.U.shape[1] != n else (seed.X, seed.U)
            U0 = U0.copy()
            if mode == "compliant":
                U0[ROBOTS[robot].passive] = 0.0
            sol = _final_solve(main, X0, U0, attempts, T, strategy, "full", log)
        elif strategy == "previous_T":
            if previous is None:
                continue
            sol = _final_solve(main, *resample(previous.X, previous.U, n), attempts, T, strategy, "full",
                               log)
        else:
            raise ValueError(f"unknown warm start {strategy!r}; expected one of {WARM_STARTS}")
        last = sol
        if sol.converged:
            return sol, strategy, sol
    return None, None, last


def solve_swing_up(params: BaseParams, robot: str, mode: str, config: OcpConfig | None = None,
                   duration_s: float | None = None, log: Log = print,
                   print_level: int | None = None, seed: OcpSolution | None = None
                   ) -> SwingUpResult:
    """Solve the swing-up OCP with warm starts; search T if ``duration_s`` is None.

    With ``duration_s`` given, only that T is tried. Otherwise the grid values of
    ``config.duration_grid_s`` from ``config.duration_s`` upwards are tried in order and the
    shortest converging T is kept. ``print_level`` overrides IPOPT's (0 = silent). ``seed``
    (e.g. the compliant solution when solving the assisted OCP) is tried first at every T.
    """
    config = config or load_ocp_config()
    if mode not in ("compliant", "assisted"):
        raise ValueError(f"unknown mode {mode!r}; expected 'compliant' or 'assisted'")
    if duration_s is not None:
        grid = [float(duration_s)]
    else:
        grid = sorted(t for t in config.duration_grid_s if t >= config.duration_s - 1e-9)
        grid = grid or [config.duration_s]
    result = SwingUpResult(robot, mode, grid[0], None, None, duration_forced=duration_s is not None)
    previous: OcpSolution | None = None
    for T in grid:
        n = config.nodes(T)
        before = len(result.attempts)
        sol, strategy, last = _try_at(params, robot, mode, n, config, result.attempts, log, previous,
                                      seed, print_level)
        tried = result.attempts[before:]
        result.t_search.append({"T": T, "converged": sol is not None, "strategy": strategy,
                                "iterations": int(sum(a["iterations"] for a in tried)),
                                "time_s": round(sum(a["time_s"] for a in tried), 3)})
        if sol is not None:
            result.duration_s, result.solution, result.strategy = T, sol, strategy
            return result
        previous = last
    return result
