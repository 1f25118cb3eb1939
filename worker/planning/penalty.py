"""Transcription of the penalty-based contact model (paper secs. 3.1 and 4.1) into NLP (13).

Decision variables, stage-wise ``[x_0, x̄_0, u_0, x_1, x̄_1, u_1, ..., x_N]`` (all scaled):
states x_k at knots, midpoint states x̄_k, and per interval
u_k = (finger accelerations, f_N, f_T, g_N, ġ_T): the contact forces of the paper's u_k plus
the normal gap and sliding velocity at x̄_k *lifted* into variables of their own. Lifting
lets bounds keep every iterate where the exponentials of eqs. (2) and (5) are moderate
(g_N >= GAP_FLOOR ĝ_N, |ġ_T| <= SLIP_LIMIT), and it cut IPOPT's iterations several-fold on
task A.1.

The midpoint states are variables only on a grid solved from the initial guess (``Layout.
lift_mid``). A grid that starts from a coarser plan (``solver.refine_from_N``) starts near
its optimum, and there x̄_k = (x_k + x_{k+1}) / 2 is an expression: the KKT system is a
quarter smaller and an iteration 20-30 % cheaper (B.1's fine grid over five perturbed
guesses: 52 against 64 ms, ~10 % less time with ~9 % more iterations). From the initial
guess the lifted midpoints take fewer iterations (B.1's coarse grid: median ~500 against
~1000 over coarse grids of 55-70; bench/HISTORY.md, ninth session). Per interval k the stage
function returns the named constraint groups

- ``dynamics``      eq. (6)  x_{k+1} = x_k + h F(x̄_k, u_k)              (= 0)
- ``midpoint``      x̄_k = (x_k + x_{k+1}) / 2, on lifted grids only      (= 0)
- ``gap``           g_N,k = g_N(x̄_k), the midpoint gap of eq. (7)        (= 0)
- ``slip``          ġ_T,k = ġ_T(x̄_k)                                      (= 0)
- ``spring``        eq. (7)  f_N,k = f_N0 (f̂_N/f_N0)^(g_N,k/ĝ_N)        (= 0)
- ``friction_cone`` eq. (3)  ±f_T,k − μ f_N,k <= 0
- ``funnel``        eqs. (4)-(5) in the scaled form
                    (±ġ_T,k − c3) · exp(−c1 (g_N,k + c2)) <= 1,
                    which is eq. (4) multiplied by the positive exp(−c1(g_N + c2)): far from
                    contact the constraint and its derivatives vanish instead of growing
                    like exp(c1 g_N), which keeps IPOPT's Jacobian well scaled.

The spring and funnel parameters enter as NLP parameters, so every homotopy stage reuses
one NLP (paper sec. 4.3: softer spring and wider funnel first); ``transfer`` carries a
solution from one stage to the next and ``resample`` from a coarse grid to this one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import casadi as ca
import numpy as np

from worker.planning import libm, reference
from worker.planning.derivatives import StageMap
from worker.planning.guess import (
    equilibrium_height,
    finger_path_guess,
    object_path_guess,
    reference_path,
    waypoint_path,
)
from worker.planning.result import BodyTrajectory, ContactTrajectory, Trajectory
from worker.planning.scenario import PENALTY_FORCE_LIMIT, PenaltyParams
from worker.planning.system import System
from worker.planning.timestepping import push_clear
from worker.planning.transcription import (
    Group,
    TranscriptionBase,
    fix_boundary_states,
)

PARAM_NAMES = ("f_N0", "f_hat", "g_hat", "c1", "c2", "c3")
FORCE_LIMIT = PENALTY_FORCE_LIMIT  # bound on |f| in units of m g (sec. 4.1), m the heaviest's
FUNNEL_CAP = 20.0  # exponent beyond which the funnel factor continues linearly
GAP_FLOOR = 3.0  # lifted gaps stay above GAP_FLOOR times the softest calibration gap
# task.terminal.rest_on: the end's y within this fraction of |g_hat| of the rest height (the
# exponential spring (2) never lets go: a finger's residual push has to be carried by a
# slightly deeper rest, and at the exact height resting ends had crawled to max_iter)
REST_BAND = 0.1
TRANSFER_RANGE = 0.01  # m: contacts nearer than this are remapped between homotopy stages
SLIP_LIMIT = 10.0  # m/s, bound on the lifted sliding velocity


def capped_exp(z: ca.SX, z_cap) -> ca.SX:
    """exp(z) for z <= z_cap, then its tangent line exp(z_cap) (1 + z - z_cap): C1."""
    return ca.if_else(z <= z_cap, ca.exp(ca.fmin(z, z_cap)), ca.exp(z_cap) * (1 + z - z_cap))


@dataclass
class Layout:
    nx: int
    nu: int
    N: int
    lift_mid: bool = True  # midpoint states x̄_k as variables

    @property
    def nw(self) -> int:
        return (2 if self.lift_mid else 1) * self.nx + self.nu

    @property
    def n(self) -> int:
        return self.N * self.nw + self.nx

    def split(self, v):
        """V -> (X (nx, N+1), X̄ (nx, N), U (nu, N)); works for MX and numpy. X̄ are the
        midpoint variables, or the expressions (x_k + x_{k+1}) / 2 of eq. (6) when they are
        not lifted."""
        N, nx, nw = self.N, self.nx, self.nw
        if isinstance(v, np.ndarray):
            W = v[: N * nw].reshape(N, nw).T
            X = np.hstack([W[:nx, :], v[N * nw :].reshape(nx, 1)])
        else:
            W = ca.reshape(v[: N * nw], nw, N)
            X = ca.horzcat(W[:nx, :], v[N * nw :])
        if not self.lift_mid:
            return X, 0.5 * (X[:, :-1] + X[:, 1:]), W[nx:, :]
        return X, W[nx : 2 * nx, :], W[2 * nx :, :]

    def join(self, X: np.ndarray, U: np.ndarray, Xm: np.ndarray | None = None) -> np.ndarray:
        """(X, U) -> V; lifted midpoints are Xm, by default (x_k + x_{k+1}) / 2."""
        if not self.lift_mid:
            W = np.vstack([X[:, :-1], U])
        else:
            W = np.vstack([X[:, :-1], 0.5 * (X[:, :-1] + X[:, 1:]) if Xm is None else Xm, U])
        return np.concatenate([W.T.ravel(), X[:, -1]])


@dataclass
class PenaltyTranscription(TranscriptionBase):
    system: System
    layout: Layout = field(init=False)
    groups: list[Group] = field(default_factory=list)
    cost_terms: dict[str, ca.MX] = field(default_factory=dict)
    # The resampled plan is near the fine optimum: with the barrier at 1e-3 IPOPT first
    # drifts away from it (A.1-lift: 545 fine iterations against 191 at 1e-5, A.1: 284/234).
    refine_mu_init: ClassVar[float] = 1e-5

    def __post_init__(self) -> None:
        s = self.system
        self.sc = s.scenario
        self.N = self.sc.horizon.N
        self.h = self.sc.horizon.h
        self.nc = s.nc
        refined = bool(self.sc.solver.coarser_grids(self.N))  # starts from a coarse plan
        self.layout = Layout(nx=s.nx, nu=s.n_accel + 4 * s.nc, N=self.N, lift_mid=not refined)
        sc_ = s.scaling
        self.x_scale = s.x_scale()
        self.u_scale = np.concatenate(
            [
                np.full(s.n_accel, sc_.accel),  # finger accelerations, by g
                np.full(2 * s.nc, sc_.force),  # f_N, f_T, by m g
                np.full(2 * s.nc, sc_.length),  # lifted g_N (m) and ġ_T (m/s), by L
            ]
        )
        self.t = np.linspace(0.0, self.sc.horizon.T, self.N + 1)
        self._rest_cache: dict[tuple[float, ...], dict[int, float]] = {}

    @property
    def n(self) -> int:
        return self.layout.n

    @staticmethod
    def param_names() -> tuple[str, ...]:
        return PARAM_NAMES

    # -- parameters and stages ----------------------------------------------------------
    def stage_params(self) -> list[tuple[str, np.ndarray]]:
        cm = self.sc.contact_model
        stages = [*cm.homotopy, PenaltyParams(**{k: getattr(cm, k) for k in PARAM_NAMES})]
        out = []
        for i, p in enumerate(stages):
            name = "calibrated" if i == len(stages) - 1 else f"soft_{i}"
            out.append((name, np.array([getattr(p, k) for k in PARAM_NAMES], dtype=float)))
        return out

    # -- symbolic pieces ------------------------------------------------------------------
    def contact_quantities(self, x_phys: ca.SX, p: ca.SX):
        """Per contact: gap g_N, slip ġ_T, frame (all at the given state)."""
        out = []
        for c in self.system.contacts:
            fr = c.frame(x_phys)
            out.append((fr.gap, c.slip(x_phys, fr), fr))
        return out

    def spring_force(self, gap: ca.SX, p: ca.SX) -> ca.SX:
        """Eq. (2): f_N = f_N0 (f̂_N / f_N0)^(g_N / ĝ_N) = f_N0 exp(ln(f̂_N/f_N0) g_N/ĝ_N).

        Above FORCE_LIMIT m g (the bound on f_N, so never at a feasible point) the
        exponential continues linearly (C1): iterates that pass deep into an object then see
        bounded derivatives instead of exp(10^2)."""
        f0, fhat, ghat = p[0], p[1], p[2]
        z = ca.log(fhat / f0) * gap / ghat
        limit = FORCE_LIMIT * self.system.scenario.weight_ratio()
        z_cap = ca.log(2 * limit * self.system.scaling.force / f0)
        return f0 * capped_exp(z, z_cap)

    @staticmethod
    def funnel_scaled(slip: ca.SX, gap: ca.SX, p: ca.SX) -> ca.SX:
        """Eqs. (4)-(5) as (±ġ_T − c3) exp(−c1 (g_N + c2)) <= 1 (two rows).

        The factor exp(−c1 (g_N + c2)) continues linearly beyond e^FUNNEL_CAP, which is only
        reached at penetrations far beyond any feasible one; there the continuation is
        below the exponential, so the constraint is stricter, never looser, than eq. (4)."""
        c1, c2, c3 = p[3], p[4], p[5]
        damp = capped_exp(-c1 * (gap + c2), FUNNEL_CAP)
        return ca.vertcat((slip - c3) * damp, (-slip - c3) * damp)

    def stage_function(self) -> ca.Function:
        """Rows of one interval, (x_k, x_{k+1}, x̄_k, u_k, p) -> g, in SX (``stage_rows``);
        x̄_k is ignored where the midpoints are not lifted."""
        s = self.system
        nx, nu = s.nx, self.layout.nu
        xk, xk1, xm = ca.SX.sym("x", nx), ca.SX.sym("x_next", nx), ca.SX.sym("x_mid", nx)
        u, p = ca.SX.sym("u", nu), ca.SX.sym("p", len(PARAM_NAMES))
        rows = self.stage_rows(xk, xk1, xm if self.layout.lift_mid else None, u, p)
        return ca.Function(
            "penalty_stage",
            [xk, xk1, xm, u, p],
            [ca.vertcat(*rows)],
            ["x", "x_next", "x_mid", "u", "p"],
            ["g"],
        )

    def stage_rows(self, xk: Any, xk1: Any, xm: Any | None, u: Any, p: Any) -> list[Any]:
        """The constraint rows of one interval, one expression per group of
        ``stage_group_sizes``: dynamics (6) at the midpoint, the midpoint itself (if lifted:
        ``xm`` given), the lifted gap and slip, spring (7), friction cone (3), funnel
        (4)-(5), and the fingers' clearance from the environment if a finger asks for it.
        Works on SX (the engine) and on MX (the benchmark's baseline)."""
        s = self.system
        nc, na = self.nc, s.n_accel
        Sx, Su = ca.DM(self.x_scale), ca.DM(self.u_scale)
        Xm = Sx * (0.5 * (xk + xk1) if xm is None else xm)  # x̄_k of eq. (6)
        U = Su * u
        accel, fN, fT = U[:na], U[na : na + nc], U[na + nc : na + 2 * nc]
        gN, gT = U[na + 2 * nc : na + 3 * nc], U[na + 3 * nc :]  # lifted g_N, ġ_T at x̄_k
        F, L = s.scaling.force, s.scaling.length
        quantities = self.contact_quantities(Xm, p)
        wrenches = []
        lift_gap, lift_slip, spring, cone, funnel = [], [], [], [], []
        for i, (c, (gap, slip, fr)) in enumerate(zip(s.contacts, quantities, strict=True)):
            wrenches.append(_wrench(fr, s.body(c.obj.name).q(Xm)[:2], fN[i], fT[i]))
            lift_gap.append((gN[i] - gap) / L)  # g_N(x̄_k), the midpoint gap of eq. (7)
            lift_slip.append((gT[i] - slip) / L)  # ġ_T(x̄_k)
            spring.append((fN[i] - self.spring_force(gN[i], p)) / F)  # eq. (7)
            cone += [(fT[i] - c.mu * fN[i]) / F, (-fT[i] - c.mu * fN[i]) / F]  # eq. (3)
            funnel.append(self.funnel_scaled(gT[i], gN[i], p))  # eqs. (4)-(5)
        dyn = (Sx * xk1 - Sx * xk - self.h * s.xdot(Xm, accel, wrenches)) / Sx  # eq. (6)
        mid = [] if xm is None else [xm - 0.5 * (xk + xk1)]
        clear = self.clearance_rows(Sx * xk, Sx * xk1)  # fingers off the environment
        return [
            dyn,
            *mid,
            ca.vertcat(*lift_gap),
            ca.vertcat(*lift_slip),
            ca.vertcat(*spring),
            ca.vertcat(*cone),
            ca.vertcat(*funnel),
            *([ca.vertcat(*clear)] if clear else []),
        ]

    def stage_group_sizes(self) -> list[tuple[str, int, float, float]]:
        nx, nc = self.system.nx, self.nc
        return [
            ("dynamics", nx, 0.0, 0.0),
            *([("midpoint", nx, 0.0, 0.0)] if self.layout.lift_mid else []),
            ("gap", nc, 0.0, 0.0),
            ("slip", nc, 0.0, 0.0),
            ("spring", nc, 0.0, 0.0),
            ("friction_cone", 2 * nc, -np.inf, 0.0),
            ("funnel", 2 * nc, -np.inf, 1.0),
            *(
                [("hand_clearance", self.n_clearance_rows, 0.0, np.inf)]
                if self.n_clearance_rows
                else []
            ),
        ]

    def diagnostics_function(self) -> ca.Function:
        """Per-interval physical quantities for decoding: gap, slip, point, normal."""
        s = self.system
        xm = ca.SX.sym("x_mid", s.nx)
        p = ca.SX.sym("p", len(PARAM_NAMES))
        Xm = ca.DM(self.x_scale) * xm
        outs = []
        for gap, slip, fr in self.contact_quantities(Xm, p):
            outs.append(ca.vertcat(gap, slip, fr.point, fr.normal))
        return ca.Function("contact_diag", [xm, p], [ca.vertcat(*outs)])

    # -- NLP --------------------------------------------------------------------------------
    def build(self):
        lay = self.layout
        V = ca.MX.sym("V", lay.n)
        P = ca.MX.sym("P", len(PARAM_NAMES))
        X, Xm, U = lay.split(V)
        stage = self.stage_function().expand()
        args = [X[:, :-1], X[:, 1:], Xm, U]
        G = stage.map(self.N)(*args, ca.repmat(P, 1, self.N))
        iX, iXm, iU = lay.split(np.arange(lay.n, dtype=float))  # variable indices
        index = [iX[:, :-1], iX[:, 1:], iXm if lay.lift_mid else None, iU]
        self.stage_map = StageMap(stage, args, index)
        g_parts = [ca.vec(G)]
        ng_stage = G.shape[0]
        self.groups = []
        offset = 0
        bounds: list[tuple[str, int, float, float]] = self.stage_group_sizes()
        for name, size, lb, ub in bounds:
            idx = (np.arange(self.N)[:, None] * ng_stage + offset + np.arange(size)).ravel()
            self.groups.append(Group(name, idx, np.full(idx.size, lb), np.full(idx.size, ub)))
            offset += size
        m = self.N * ng_stage
        # extra constraints: sums of normal forces >= epsilon (sec. 4.1)
        na = self.system.n_accel
        for name, sel, eps in self.normal_sums():
            expr = ca.sum1(U[[na + i for i in sel], :])  # scaled by m g
            g_parts.append(ca.vec(expr))
            idx = np.arange(m, m + self.N)
            self.groups.append(Group(name, idx, np.full(self.N, eps), np.full(self.N, np.inf)))
            m += self.N
        g = ca.vertcat(*g_parts)
        f = self.build_cost(X, U)
        self.V, self.P, self.g, self.f = V, P, g, f
        lbg = np.zeros(m)
        ubg = np.zeros(m)
        for grp in self.groups:
            lbg[grp.rows] = grp.lb
            ubg[grp.rows] = grp.ub
        self.lbg, self.ubg = lbg, ubg
        self.lbx, self.ubx = self.variable_bounds()
        return {"x": V, "p": P, "f": f, "g": g}

    def build_cost(self, X: ca.MX, U: ca.MX) -> ca.MX:
        """Eq. (11): sum of named, weighted terms, each a time integral (factor h)."""
        s, h = self.system, self.h
        na, nc = s.n_accel, self.nc
        names = [c.name for c in s.contacts]
        self.cost_terms = {}
        for term in self.sc.cost:
            w = term.weight
            if term.kind == "contact_force":
                sel = (
                    range(nc) if term.contacts is None else [names.index(n) for n in term.contacts]
                )
                rows = [na + i for i in sel] + (
                    [na + nc + i for i in sel] if term.tangential else []
                )
                expr = w * h * ca.sumsqr(U[rows, :])
            elif term.kind == "contact_force_rate":
                sel = (
                    range(nc) if term.contacts is None else [names.index(n) for n in term.contacts]
                )
                rows = [na + i for i in sel] + [na + nc + i for i in sel]
                dU = U[rows, 1:] - U[rows, :-1]
                expr = w / h * ca.sumsqr(dU)
            elif term.kind == "acceleration":
                fingers = [b.name for b in s.fingers]
                sel = fingers if term.manipulators is None else term.manipulators
                rows = [2 * fingers.index(n) + j for n in sel for j in range(2)]
                expr = w * h * ca.sumsqr(U[rows, :])
            else:  # tracking
                obj = s.body(term.object or self.sc.task_object().name)
                j = obj.coords.index(term.component)
                ref = reference_path(self.sc, term, self.t) / self.x_scale[obj.q_offset + j]
                expr = w * h * ca.sumsqr(X[obj.q_offset + j, 1:] - ca.DM(ref[1:]).T)
            self.cost_terms[term.name] = expr
        if not self.cost_terms:
            return ca.MX(0)
        return sum(self.cost_terms.values(), ca.MX(0))

    def variable_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        s, lay, sc = self.system, self.layout, self.sc
        nx, N = s.nx, self.N
        xlo, xhi = np.full(nx, -np.inf), np.full(nx, np.inf)
        for b in s.fingers:
            ws = b.spec.workspace
            o = b.q_offset
            xlo[o : o + 2] = [ws.x[0], ws.y[0]]
            xhi[o : o + 2] = [ws.x[1], ws.y[1]]
            xlo[o + 2 : o + 4] = -b.spec.max_velocity
            xhi[o + 2 : o + 4] = b.spec.max_velocity
        for b in s.objects:
            lo, hi = self.object_region(b.spec.radius)
            o = b.q_offset
            xlo[o : o + 2], xhi[o : o + 2] = lo, hi
            vmax, w_max = self.object_speed_limits(b.spec, b.spec.radius)
            xlo[o + 3 : o + 6] = [-vmax, -vmax, -w_max]
            xhi[o + 3 : o + 6] = [vmax, vmax, w_max]
        obj = s.body(sc.task_object().name)
        if sc.task.position_box is not None:
            bx = sc.task.position_box
            o = obj.q_offset
            xlo[o : o + 2] = np.maximum(xlo[o : o + 2], [bx.x[0], bx.y[0]])
            xhi[o : o + 2] = np.minimum(xhi[o : o + 2], [bx.x[1], bx.y[1]])
        xlo, xhi = xlo / self.x_scale, xhi / self.x_scale
        ulo, uhi = np.full(lay.nu, -np.inf), np.full(lay.nu, np.inf)
        for i, b in enumerate(s.fingers):
            amax = b.spec.max_acceleration / s.scaling.accel
            ulo[2 * i : 2 * i + 2], uhi[2 * i : 2 * i + 2] = -amax, amax
        na, nc = s.n_accel, self.nc
        L = s.scaling.length
        f_max = FORCE_LIMIT * sc.weight_ratio()  # in units of the task object's m g
        uhi[na : na + nc] = f_max
        ulo[na + nc : na + 2 * nc], uhi[na + nc : na + 2 * nc] = -f_max, f_max
        # lifted gap: never deeper than GAP_FLOOR times the softest calibration gap, so that
        # no iterate sees the exponentials of eqs. (2) and (5) far outside their range
        g_floor = GAP_FLOOR * min(p[2] for _, p in self.stage_params())
        ulo[na + 2 * nc : na + 3 * nc] = g_floor / L
        ulo[na + 3 * nc :], uhi[na + 3 * nc :] = -SLIP_LIMIT / L, SLIP_LIMIT / L
        Xlo = np.tile(xlo[:, None], (1, N + 1))
        Xhi = np.tile(xhi[:, None], (1, N + 1))
        fix_boundary_states(Xlo, Xhi, s, obj, self.x_scale)
        term = self.sc.task.terminal
        if term.rest_on and term.y is not None:  # settled: a band about the rest height
            i, band = obj.q_offset + 1, REST_BAND * abs(self.sc.contact_model.g_hat)
            Xlo[i, -1], Xhi[i, -1] = (
                (term.y - band) / self.x_scale[i],
                (term.y + band) / self.x_scale[i],
            )
        Xmlo, Xmhi = np.tile(xlo[:, None], (1, N)), np.tile(xhi[:, None], (1, N))
        Ulo, Uhi = np.tile(ulo[:, None], (1, N)), np.tile(uhi[:, None], (1, N))
        return lay.join(Xlo, Ulo, Xmlo), lay.join(Xhi, Uhi, Xmhi)

    # -- initial guess --------------------------------------------------------------------
    def initial_guess(self, params: np.ndarray) -> np.ndarray:
        """The initial state mapped over the horizon (paper sec. 4.3), improved where cheap:
        the object moves along its suggested path (resting on the edges below it, rolling),
        the fingers approach it from their side; forces from the spring at the guessed
        midpoint gaps, lifted gaps and slips from the geometry at the midpoints."""
        tr, sys_ = self, self.system
        t = tr.t
        x0 = sys_.x_initial()
        X = np.tile(x0[:, None], (1, tr.N + 1))
        for b in sys_.objects:
            path = waypoint_path(self.sc, b.name, t)
            if path is None:
                path = object_path_guess(self.sc, b.spec, t)
            else:  # hinted poses lifted clear of the edges (x_0 is the scenario's)
                path[1:, :2] += push_clear(self.sc, b.spec, path[1:])
            X[b.q_offset : b.q_offset + 3, :] = path.T
            vel = np.gradient(path, t, axis=0)
            vel[0] = x0[b.q_offset + 3 : b.q_offset + 6]
            if self.sc.task.terminal.zero_velocity:
                h = self.sc.horizon
                vel[-1 - self.sc.task.terminal.rest_intervals(h.T, h.N) :] = 0.0
            X[b.q_offset + 3 : b.q_offset + 6, :] = vel.T
        obj = sys_.body(self.sc.task_object().name)
        obj_path = X[obj.q_offset : obj.q_offset + 3, :].T
        for b in sys_.fingers:  # fingers approach the object (guess.finger_path_guess)
            path = waypoint_path(self.sc, b.name, t)
            if path is None:
                path = finger_path_guess(self.sc, b.spec, obj_path, obj.spec, t)
            X[b.q_offset : b.q_offset + 2, :] = path.T
            vel = np.gradient(path, t, axis=0)
            vel[0] = x0[b.q_offset + 2 : b.q_offset + 4]
            X[b.q_offset + 2 : b.q_offset + 4, :] = vel.T
        Xs = X / tr.x_scale[:, None]
        lo, hi = self._x_bounds()
        Xs = np.clip(Xs, lo, hi)
        Xm = 0.5 * (Xs[:, :-1] + Xs[:, 1:])
        U = np.zeros((tr.layout.nu, tr.N))
        D = np.array(tr.diagnostics_map(Xm, np.tile(params[:, None], (1, tr.N))))
        na, nc = sys_.n_accel, sys_.nc
        gaps = D[0::6, :][:nc]
        f0, fhat, ghat = params[:3]
        fN = reference.spring_force(gaps, f0, fhat, ghat)  # eq. (2)
        U[na : na + nc, :] = np.minimum(fN / sys_.scaling.force, 50.0)
        U[na + 2 * nc : na + 3 * nc, :] = gaps / sys_.scaling.length
        U[na + 3 * nc :, :] = D[1::6, :][:nc] / sys_.scaling.length
        v = tr.layout.join(Xs, U)
        return np.clip(v, tr.lbx, tr.ubx)

    def resample(self, coarse: Trajectory, params: np.ndarray) -> np.ndarray:
        """Initial point on this grid from a plan on a coarser one (grid refinement).

        Within each coarse interval the acceleration is constant, so velocities are linear
        and positions quadratic in time; sampled that way, the fine knots satisfy the
        midpoint rule (6) exactly wherever the coarse plan did. Accelerations and contact
        forces are held per coarse interval; lifted gaps and slips are re-evaluated at the
        fine midpoints and then made consistent with the forces as in ``transfer``."""
        sys_ = self.system
        tc = np.asarray(coarse.t)
        hc = np.diff(tc)
        tf = self.t
        k = np.clip(np.searchsorted(tc, tf, side="right") - 1, 0, len(hc) - 1)
        tau = tf - tc[k]
        tmid = 0.5 * (tf[:-1] + tf[1:])
        km = np.clip(np.searchsorted(tc, tmid, side="right") - 1, 0, len(hc) - 1)
        X = np.zeros((sys_.nx, self.N + 1))
        U = np.zeros((self.layout.nu, self.N))
        by_name = {b.name: b for b in coarse.bodies}
        ia = 0
        for b in sys_.bodies:
            cb = by_name[b.name]
            q, vel = np.asarray(cb.q), np.asarray(cb.v)
            acc = (vel[1:] - vel[:-1]) / hc[:, None]
            X[b.q_offset : b.q_offset + b.nq] = (
                q[k] + vel[k] * tau[:, None] + 0.5 * acc[k] * tau[:, None] ** 2
            ).T
            X[b.q_offset + b.nq : b.q_offset + 2 * b.nq] = (vel[k] + acc[k] * tau[:, None]).T
            if b.kind == "point_finger":
                U[ia : ia + 2] = np.asarray(cb.u)[km].T / sys_.scaling.accel
                ia += 2
        na, nc = sys_.n_accel, self.nc
        by_contact = {c.name: c for c in coarse.contacts}
        for i, c in enumerate(sys_.contacts):
            cc = by_contact[c.name]
            U[na + i] = np.asarray(cc.normal)[km] / sys_.scaling.force
            U[na + nc + i] = np.asarray(cc.tangential)[km] / sys_.scaling.force
        Xs = X / self.x_scale[:, None]
        Xm = 0.5 * (Xs[:, :-1] + Xs[:, 1:])
        D = np.array(self.diagnostics_map(Xm, np.tile(params[:, None], (1, self.N))))
        U[na + 2 * nc : na + 3 * nc] = D[0::6][:nc] / sys_.scaling.length
        U[na + 3 * nc :] = D[1::6][:nc] / sys_.scaling.length
        v = np.clip(self.layout.join(Xs, U), self.lbx, self.ubx)
        return self.transfer(v, params, params)

    def transfer(self, v: np.ndarray, old: np.ndarray, new: np.ndarray) -> np.ndarray:
        """Warm start for the next homotopy stage (sec. 4.3) from the previous solution.

        Positions, velocities and forces are kept. Where a contact is near (lifted gap below
        TRANSFER_RANGE), its lifted gap moves to the gap at which the new spring, eq. (2),
        gives the same force, and its lifted slip is clipped into the new funnel, eq. (5).
        The stage then starts with a millimetre-sized violation of the ``gap``/``slip``
        groups instead of the new spring's very different forces at the old gaps."""
        X, Xm, U = self.layout.split(np.array(v, dtype=float))
        na, nc = self.system.n_accel, self.nc
        F, L = self.system.scaling.force, self.system.scaling.length
        fN = U[na : na + nc] * F
        gN = U[na + 2 * nc : na + 3 * nc] * L
        gT = U[na + 3 * nc :] * L
        f0, fhat, ghat, c1, c2, c3 = new
        near = gN < TRANSFER_RANGE
        g_same_force = ghat * libm.log(np.maximum(fN, 1e-300) / f0) / libm.log(fhat / f0)
        gN_new = np.where(near, g_same_force, gN)
        # eq. (5); where its exponent passes 50 the bound is far beyond SLIP_LIMIT, so the
        # clip is the same whatever the cap
        bound = reference.funnel_bound(gN_new, c1, c2, c3)
        gT_new = np.where(near, np.clip(gT, -bound, bound), gT)
        fN_new = np.where(near, fN, reference.spring_force(gN_new, f0, fhat, ghat))
        U[na : na + nc] = fN_new / F
        U[na + 2 * nc : na + 3 * nc] = gN_new / L
        U[na + 3 * nc :] = gT_new / L
        return np.clip(self.layout.join(X, U, Xm), self.lbx, self.ubx)

    def stage_bounds(
        self, name: str, params: np.ndarray, v: np.ndarray, solved: bool, resampled: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """The fixed initial state of a softer homotopy stage puts each object other than
        the task's that rests on edges (``rest_on``) at rest under *that stage's* spring,
        eq. (2). Started at the calibrated equilibrium, which is shallower than the soft
        one, such an object oscillates undamped through the whole horizon, nothing driving
        it: beside a 0.2 kg task object a 4 kg one made the soft stage infeasible. The task
        object keeps the scenario's start (fingers act on it from the start; at its soft
        rest A.1 took 484 against 445 iterations, A.1-lift 1260 against 550), but its end
        with ``task.terminal.rest_on`` is that stage's rest height (at the calibrated one,
        shallower, a finger that can only push could not hold it: the soft stage ended
        infeasible). The calibrated stage is the scenario's own start for every object."""
        heights = self._rest_heights(tuple(float(x) for x in params))
        if not heights:
            return self.lbx, self.ubx
        lo, hi = self.lbx.copy(), self.ubx.copy()
        y_scale = self.x_scale[self.system.body(self.sc.task_object().name).q_offset + 1]
        band = REST_BAND * abs(float(params[PARAM_NAMES.index("g_hat")]))
        for i, y in heights.items():  # x_0 leads the stage-wise layout
            if i < len(self.x_scale):
                lo[i] = hi[i] = y / self.x_scale[i]
            else:  # x_N's y (the end): the band about this spring's rest height
                lo[i], hi[i] = (y - band) / y_scale, (y + band) / y_scale
        return lo, hi

    def _rest_heights(self, params: tuple[float, ...]) -> dict[int, float]:
        """{index of y in x_0: rest height under the spring ``params``}, for the objects
        with ``rest_on`` whose height differs from the scenario's (settled) start."""
        cached = self._rest_cache.get(params)
        if cached is not None:
            return cached
        if params == tuple(float(x) for x in self.stage_params()[-1][1]):
            return {}  # the calibrated spring: the scenario's start (settled by it)
        p = PenaltyParams(**dict(zip(PARAM_NAMES, params, strict=True)))
        x0 = self.system.x_initial()
        task = self.sc.task_object().name
        out = {}
        for b in self.system.bodies:
            spec = b.spec
            if b.kind == "disk" and b.name != task and getattr(spec, "rest_on", None):
                i = b.q_offset + 1
                try:
                    y = equilibrium_height(self.sc, spec, p, submitted=False)
                except ValueError:  # no rest on all its edges under this spring: as given
                    continue  # (the scenario's own spring was checked by guess.settle)
                if y != x0[i]:
                    out[i] = y
        if (at_goal := self.sc.terminal_rest_object()) is not None:  # the end, at rest too
            obj = self.system.body(task)
            try:
                y = equilibrium_height(self.sc, at_goal, p, submitted=False)
            except ValueError:  # as settled
                y = None
            if y is not None:
                iX = self.layout.split(np.arange(self.layout.n, dtype=float))[0]
                out[int(iX[obj.q_offset + 1, -1])] = y
        self._rest_cache[params] = out
        return out

    def _x_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        X_lo, _, _ = self.layout.split(self.lbx)
        X_hi, _, _ = self.layout.split(self.ubx)
        return X_lo, X_hi

    # -- decoding -------------------------------------------------------------------------
    def decode(self, v: np.ndarray, params: np.ndarray) -> Trajectory:
        tr, sys_ = self, self.system
        Xs, _, Us = tr.layout.split(np.asarray(v, dtype=float).ravel())
        X = Xs * tr.x_scale[:, None]
        U = Us * tr.u_scale[:, None]
        # the contact values at the knots' midpoints (6), as the result's q have them: a
        # plan that did not converge can hold lifted midpoints x̄_k off them (its midpoint
        # group violated), which had failed reported_contact_values besides that group
        Xms = 0.5 * (Xs[:, :-1] + Xs[:, 1:])
        D = np.array(tr.diagnostics_map(Xms, np.tile(params[:, None], (1, tr.N))))
        na, nc = sys_.n_accel, sys_.nc
        bodies = []
        ia = 0
        for b in sys_.bodies:
            q = X[b.q_offset : b.q_offset + b.nq, :].T
            vel = X[b.q_offset + b.nq : b.q_offset + 2 * b.nq, :].T
            u = None
            if b.kind == "point_finger":
                u = U[ia : ia + 2, :].T.tolist()
                ia += 2
            bodies.append(
                BodyTrajectory(
                    name=b.name,
                    kind=b.kind,
                    coordinates=b.coords,
                    q=q.tolist(),
                    v=vel.tolist(),
                    u=u,
                )
            )
        contacts = []
        for i, c in enumerate(sys_.contacts):
            d = D[6 * i : 6 * i + 6, :]
            contacts.append(
                ContactTrajectory(
                    name=c.name,
                    a=c.a,
                    b=c.b,
                    kind=c.kind,
                    mu=c.mu,
                    quantity="force",
                    normal=U[na + i, :].tolist(),
                    tangential=U[na + nc + i, :].tolist(),
                    gap=d[0].tolist(),
                    sliding_velocity=d[1].tolist(),
                    point=d[2:4].T.tolist(),
                    normal_direction=d[4:6].T.tolist(),
                )
            )
        return Trajectory(
            t=tr.t.tolist(), bodies=bodies, contacts=contacts, suggested=self.suggested_paths()
        )


def _wrench(frame, center, f_n, f_t):
    from worker.planning.geometry import wrench_on_object

    return wrench_on_object(frame, center, f_n, f_t)
