"""Transcription of the velocity-based time-stepping scheme (paper secs. 3.2 and 4.2).

Decision variables, stage-wise ``[x_0, (x_1, c_1), ..., (x_N, c_N)]`` (all scaled), with
x_k = (q_k, v_k) of every body (x_0 fixed by bounds) and, per contact i at t_{k+1},
c_{k+1} = (λ_N, λ_T+, λ_T−, γ, s_N, s_T+, s_T−, s_F): the paper's (λ_{k+1}, γ_{k+1}) and
the lifted left-hand sides of the complementarity conditions (bounded below by 0):

- ``kinematics``  (8a)  q_{k+1} − q_k − h v_{k+1} = 0                       (all bodies)
- ``dynamics``    (8b)  M Δv − h κ − G_{k+1} λ_{k+1} = 0                    (objects)
                        κ = M g (planar rigid bodies have no Coriolis terms in (x, y, θ));
                        hands are velocity controlled: no dynamics, v^(l) are the controls.
- ``gap``         s_N = g_N(q_{k+1})                                         (9a)
- ``slip``        s_T± = ±ġ_T(q_{k+1}, v_{k+1}) + γ                         (9b)
                  with ġ_T the object's contact-point velocity relative to the other body
                  along t (d = 2 directions t_1 = t, t_2 = −t; E = [1 1]^T per contact).
- ``cone``        s_F = μ λ_N − ‖λ_T‖_H                                      (9c)
- ``complementarity_*``  Scholtes relaxation λ_N s_N <= σ, λ_T± s_T± <= σ, γ s_F <= σ,
                  σ the NLP parameter; the homotopy solves σ = σ_0 > ... > σ_end.
- ``hand_acceleration``  a_min h <= Δv^(l) <= a_max h (sec. 4.2).

The metric form of the tangent basis (footnote 4) is H = [[t1·t1, t1·t2], [t2·t1, t2·t2]]
= [[1, −1], [−1, 1]] = c c^T with c = (1, −1), so (λ_T^T H λ_T)^(1/2) = |λ_T+ − λ_T−|, the
magnitude of the net friction impulse (not E^T λ_T = λ_T+ + λ_T−). It is made
differentiable at λ_T = 0 by ``smooth_magnitude``: exact for |f| >= ε, the C2 quartic
ε (3u² − 3u³ + u⁴), u = |f|/ε, below (value 0 and slope 0 at f = 0); it never exceeds |f|
and falls short by at most 0.11 ε, only where the net friction impulse is below ε
(``contact_model.cone_epsilon``, in units of m g h).

Scaling: lengths by L (the task object's size), impulses by Λ = m g h, velocities by L / h
(angles by 1, angular velocities by 1 / h), so that (8a) reads q̃_{k+1} = q̃_k + ṽ_{k+1} and
each complementarity product is in units of m g h times L (or L / h).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from worker.planning import reference as ref
from worker.planning.derivatives import StageMap
from worker.planning.geometry import wrench_on_object
from worker.planning.guess import (
    arrival_time,
    reference_path,
    smootherstep,
    smoothstep,
    waypoint_path,
)
from worker.planning.result import BodyTrajectory, ContactTrajectory, Trajectory
from worker.planning.scenario import Scenario, TrackingCost
from worker.planning.system import HAND_KINDS, System
from worker.planning.transcription import (
    OBJECT_SPEED_LIMIT,
    Group,
    TranscriptionBase,
    fix_boundary_states,
)

POLISH = "polish"  # the exact-complementarity stage (``polish_bounds``)
CLEAR_FACTOR = 1e-3  # scaled: a pair's larger factor must reach this for its mode to be clear
POLISH_SIGMA = 1.0  # σ there: products are 0 by the bounds, their constraints inactive
# Scholtes relaxation's σ (the penalty homotopy's is "rho") and (9c)'s smoothing ε
PARAM_NAMES = ("sigma", "cone_epsilon")
GAMMA_LIMIT = 10.0  # m/s, bound on γ and on the lifted s_T
NEAR_CONTACT = 1e-3  # m: contacts this close carry the weight in the initial guess
APPROACH = 0.15  # fraction of the horizon over which a gripper's guess closes on the object
PUSH_TOL = 1e-6  # m: guess poses deeper in an edge are pushed clear, shallower ones lifted
ROLLOUT_PASSES = 3  # contact linearisations per step of a free object's rolled-out guess
ROLLOUT_SWEEPS = 30  # projected Gauss-Seidel sweeps over its contacts per linearisation
CARRY_BAND = 0.02  # m: a hand with waypoints this close to the object moves with it
PINNED_GAP_TOL = 1e-9  # relative to L: a gap fixed by the boundary conditions this small is 0
CV = 8  # contact variables per contact: λ_N, λ_T+, λ_T−, γ, s_N, s_T+, s_T−, s_F
COMPLEMENTARY = (("lam_N", "s_N"), ("lam_Tp", "s_Tp"), ("lam_Tm", "s_Tm"), ("gamma", "s_F"))


def smooth_magnitude(f: ca.SX, eps: float) -> ca.SX:
    """|f| for |f| >= eps; ε (3u² − 3u³ + u⁴), u = |f|/ε, below: C2, 0 at 0, <= |f|."""
    u = ca.fabs(f) / eps
    return ca.if_else(u >= 1, ca.fabs(f), eps * u**2 * (3 - 3 * u + u**2))


def smooth_magnitude_np(f: np.ndarray, eps: float) -> np.ndarray:
    u = np.abs(f) / eps
    return np.where(u >= 1, np.abs(f), eps * u**2 * (3 - 3 * u + u**2))


@dataclass
class Layout:
    nx: int
    nc: int
    N: int

    @property
    def ncv(self) -> int:
        return CV * self.nc

    @property
    def nw(self) -> int:
        return self.nx + self.ncv

    @property
    def n(self) -> int:
        return self.nx + self.N * self.nw

    def split(self, v):
        """V -> (X (nx, N+1), C (8 nc, N)); works for MX and numpy."""
        nx, N, nw = self.nx, self.N, self.nw
        if isinstance(v, np.ndarray):
            W = v[nx:].reshape(N, nw).T
            return np.hstack([v[:nx].reshape(nx, 1), W[:nx]]), W[nx:]
        W = ca.reshape(v[nx:], nw, N)
        return ca.horzcat(v[:nx], W[:nx, :]), W[nx:, :]

    def join(self, X: np.ndarray, C: np.ndarray) -> np.ndarray:
        return np.concatenate([X[:, 0], np.vstack([X[:, 1:], C]).T.ravel()])


def contact_slices(nc: int) -> dict[str, slice]:
    names = ("lam_N", "lam_Tp", "lam_Tm", "gamma", "s_N", "s_Tp", "s_Tm", "s_F")
    return {k: slice(i * nc, (i + 1) * nc) for i, k in enumerate(names)}


@dataclass
class TimeSteppingTranscription(TranscriptionBase):
    system: System
    layout: Layout = field(init=False)
    groups: list[Group] = field(default_factory=list)
    cost_terms: dict[str, ca.MX] = field(default_factory=dict)

    def __post_init__(self) -> None:
        s = self.system
        self.sc: Scenario = s.scenario
        self.cm = self.sc.contact_model
        self.N = self.sc.horizon.N
        self.h = self.sc.horizon.h
        self.nc = s.nc
        self.layout = Layout(nx=s.nx, nc=self.nc, N=self.N)
        # (nc, 1): the frictionless environment pairs (μ = 0), whose γ and λ_T± are fixed at
        # 0 by bounds. A frictionless finger pair keeps the general rows and bounds: fixed,
        # a finger pushing a disk over a frictionless floor had ended infeasible (the
        # general form: 281 iterations), and over a floor of μ = 0.5 its plan had failed
        # the checks (666 iterations; 240, passing, in the general form)
        self.frictionless = np.array(
            [cb.mu == 0.0 and cb.kind == "environment" for cb in s.contacts], dtype=bool
        )[:, None]
        L, h = s.scaling.length, self.h
        self.impulse = s.scaling.force * h  # Λ = m g h
        q_scale = []
        for b in s.bodies:
            q_scale += [L if c in ("x", "y", "w") else 1.0 for c in b.coords]
        self.q_scale = np.array(q_scale)
        x_scale = []
        for b in s.bodies:
            qs = self.q_scale[self._q_index(b)]
            x_scale += [*qs, *(qs / h)]
        self.x_scale = np.array(x_scale)
        nc, lam, vel = self.nc, self.impulse, L / h
        self.c_scale = np.concatenate(
            [np.full(3 * nc, lam), np.full(nc, vel), np.full(nc, L), np.full(2 * nc, vel)]
            + [np.full(nc, lam)]
        )
        self.sl = contact_slices(nc)
        self.t = np.linspace(0.0, self.sc.horizon.T, self.N + 1)
        self.relax = self.sc.solver.relaxation
        self.penalty = self.relax.kind == "penalty"

    def _q_index(self, b) -> np.ndarray:
        """Indices of body b's coordinates in the stacked q of all bodies."""
        start = sum(len(o.coords) for o in self.system.bodies[: self.system.bodies.index(b)])
        return np.arange(start, start + b.nq)

    @property
    def n(self) -> int:
        return self.layout.n

    def param_names(self) -> tuple[str, ...]:
        return ("rho", PARAM_NAMES[1]) if self.penalty else PARAM_NAMES

    # -- hooks for the solve loop ----------------------------------------------------------
    def ipopt_options(self) -> dict[str, object]:
        """IPOPT options this model needs: exact bounds (λ >= 0 and s >= 0 must hold; the
        default bound_relax_factor 1e-8 loosens them)."""
        return {"bound_relax_factor": 0.0}

    def stage_params(self) -> list[tuple[str, np.ndarray]]:
        """One stage per σ of the relaxation schedule, or per ρ of the penalty schedule
        (``solver.relaxation``)."""
        eps = self.cm.cone_epsilon
        if self.penalty:
            return [(f"rho={r:.0e}", np.array([r, eps])) for r in self.relax.rhos()]
        sig = self.relax.sigmas()
        out = [(f"sigma={s:.0e}", np.array([s, self.smoothing(s)])) for s in sig]
        if self.relax.polish == "always":
            out.append((POLISH, np.array([POLISH_SIGMA, eps])))
        return out

    def smoothing(self, sigma: float) -> float:
        """(9c)'s ε at a σ stage: ``cone_epsilon_start`` at the first σ, proportional to
        σ^``cone_epsilon_exponent`` after it, never below ``cone_epsilon``, and
        ``cone_epsilon`` at the last σ (without a start: cone_epsilon throughout)."""
        eps, start = self.cm.cone_epsilon, self.cm.cone_epsilon_start
        if start is None:
            return eps
        sigmas = self.relax.sigmas()
        if sigma <= sigmas[-1] * (1 + 1e-9):  # the last σ stage: the model's own ε
            return eps
        ratio = (sigma / sigmas[0]) ** self.cm.cone_epsilon_exponent
        return float(min(start, max(eps, start * ratio)))

    def rescue_stage(self) -> tuple[str, np.ndarray] | None:
        """The stage that replaces the rest of the homotopy when a σ stage fails (solved from
        the latest stage that succeeded): polishing, with ``polish = "on_failure"``."""
        if self.penalty or self.relax.polish != "on_failure":
            return None
        return POLISH, np.array([POLISH_SIGMA, self.cm.cone_epsilon])

    @property
    def min_refine_stages(self) -> int:
        """Grid refinement re-solves the last σ before polishing: the fixed factors must be
        identified at a solution on the fine grid, not at the resampled point."""
        return 2 if not self.penalty and self.relax.polish == "always" else 1

    def stage_bounds(
        self,
        name: str,
        params: np.ndarray,
        v: np.ndarray,
        solved: bool = True,
        resampled: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Polish: every pair fixed. σ stages at or below ``relaxation.fix_from``, started
        from a solved stage (``solved``; not a guess): the pairs whose mode is already clear
        at v (one factor ``fix_ratio`` times the other) fixed, the rest relaxed by σ (an
        active-set homotopy: fewer degenerate products each σ). A stage started from a
        coarser grid's plan resampled onto this one (``resampled``): the same with
        ``fix_resampled_ratio``, at any σ, if that is set; otherwise every pair relaxed."""
        if name == POLISH:
            return self.polish_bounds(v)
        relax = self.relax
        if self.penalty:
            return self.lbx, self.ubx
        if resampled:
            ratio = relax.fix_resampled_ratio
            if ratio is not None:
                return self.polish_bounds(v, ratio)
            return self.lbx, self.ubx
        fix_from = relax.fix_from
        if solved and fix_from is not None and params[0] <= fix_from * (1 + 1e-9):
            return self.polish_bounds(v, relax.fix_ratio)
        return self.lbx, self.ubx

    def stage_multipliers(self, name: str, lam_g: np.ndarray) -> np.ndarray:
        """The polish starts with the relaxed products' multipliers at 0: every product is 0
        by the bounds there and its row inactive (σ = POLISH_SIGMA), and the fixed factors
        take over what those multipliers did at the relaxed point. Carried over, they were
        large (~ 1/σ) on inactive rows, and IPOPT began A.2's rescue polish at dual
        infeasibility ~7e3 and took 2-7x the iterations (bench/HISTORY.md, twenty-second
        session)."""
        if name != POLISH:
            return lam_g
        out = np.array(lam_g, dtype=float, copy=True)
        for grp in self.groups:
            if grp.name.startswith("complementarity"):
                out[grp.rows] = 0.0
        return out

    def reported_params(self, name: str, params: np.ndarray) -> dict[str, float]:
        """The polishing stage is at exact complementarity: reported as σ = 0."""
        if name == POLISH:
            return {"sigma": 0.0}
        out = super().reported_params(name, params)
        if self.cm.cone_epsilon_start is None:  # ε is the constant cone_epsilon
            out.pop(PARAM_NAMES[1])
        return out

    def polish_bounds(self, v: np.ndarray, ratio: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Variable bounds of the polishing stage (the tightened NLP of the MPCC): per
        contact and step one factor of each complementary pair of (9a)-(9c) gets the upper
        bound 0, chosen from the contact's mode at v (scaled), so that every product is 0 and
        the relaxed product constraints are inactive (the stage runs at σ = POLISH_SIGMA).
        Fixings the equalities already imply are left out (they would make the constraints
        rank deficient):

        - apart (λ_N <= s_N): λ_N = 0 and λ_T± = 0; (9c) then forces s_F = 0, and γ and
          s_T± stay free (the bodies may slide past each other);
        - sticking (γ <= s_F, or both λ_T± above their s_T±): s_N = 0 and γ = 0; (9b) with
          s_T± >= 0 then forces ġ_T = 0 and s_T± = 0, and λ_T± stay free inside the cone;
        - sliding: s_N = 0, s_F = 0 (on the cone) and, per direction, the smaller of λ_T± and
          s_T± (never both s_T±: that would be sticking);
        - a frictionless object–edge pair (μ = 0) touching: s_N = 0 only (a frictionless
          finger pair keeps the general rows and is fixed as any pair).
        """
        _, C = self.layout.split(np.asarray(v, dtype=float).ravel())
        sl = self.sl
        c = {k: C[sl[k]] for k in sl}
        fix = {k: np.zeros_like(c[k], dtype=bool) for k in sl}

        def clear(a: str, b: str) -> np.ndarray:
            """The pair's mode is clear: one factor ``ratio`` times the other (and >= 1e-3)."""
            hi, lo = np.maximum(c[a], c[b]), np.minimum(c[a], c[b])
            return (
                (hi >= ratio * lo) & (hi >= CLEAR_FACTOR) if ratio > 1 else np.ones_like(hi, bool)
            )

        apart = (c["lam_N"] <= c["s_N"]) & clear("lam_N", "s_N")
        touching = (c["lam_N"] > c["s_N"]) & clear("lam_N", "s_N")
        both = (c["lam_Tp"] > c["s_Tp"]) & (c["lam_Tm"] > c["s_Tm"])
        sticking = touching & (((c["gamma"] <= c["s_F"]) & clear("gamma", "s_F")) | both)
        sliding = touching & ~sticking & clear("gamma", "s_F")
        fix["lam_N"], fix["s_N"] = apart, touching
        # a frictionless pair has nothing tangential to fix (λ_T± and γ are 0 by bounds,
        # s_T± = ±ġ_T unbounded): only its normal pair
        rubbing = ~self.frictionless
        for lam, slack in (("lam_Tp", "s_Tp"), ("lam_Tm", "s_Tm")):
            ok = sliding & clear(lam, slack) & rubbing
            fix[lam] = apart | (ok & (c[lam] <= c[slack]))
            fix[slack] = ok & (c[lam] > c[slack])
        fix["gamma"], fix["s_F"] = sticking & rubbing, sliding & rubbing
        nx, nw = self.layout.nx, self.layout.nw
        ub = self.ubx.copy()
        for key, f in fix.items():
            i, k = np.nonzero(f)  # contact, step
            ub[nx + k * nw + nx + sl[key].start + i] = 0.0
        return self.lbx, np.maximum(ub, self.lbx)

    def transfer(self, v: np.ndarray, old: np.ndarray, new: np.ndarray) -> np.ndarray:
        """Warm start for the next σ: the previous solution as it is (every product of the
        previous stage is <= the old σ; IPOPT restores <= the new σ in a few steps)."""
        return np.clip(np.asarray(v, dtype=float), self.lbx, self.ubx)

    # -- symbolic pieces ------------------------------------------------------------------
    def stage_function(self) -> ca.Function:
        """Rows of one time step k, (x_k, x_{k+1}, c_{k+1}, (σ, ε)) -> g, in SX
        (``stage_rows``)."""
        s = self.system
        xk, xk1 = ca.SX.sym("x", s.nx), ca.SX.sym("x_next", s.nx)
        c, p = ca.SX.sym("c", CV * self.nc), ca.SX.sym("p", len(PARAM_NAMES))
        outs = self.stage_rows(xk, xk1, c, p)
        self._stage_sizes = [int(o.shape[0]) for o in outs]
        return ca.Function(
            "timestepping_stage",
            [xk, xk1, c, p],
            [ca.vertcat(*outs)],
            ["x", "x_next", "c", "p"],
            ["g"],
        )

    def stage_rows(self, xk: Any, xk1: Any, c: Any, p: Any) -> list[Any]:
        """The constraint rows of one time step, one expression per group of
        ``stage_groups``: (8a), (8b), the lifted (9a)-(9c) slacks, the relaxed products, the
        hand's Δv, and the hands' clearance from the environment if a hand asks for it.
        Works on SX (the engine) and on MX (the benchmark's baseline)."""
        s = self.system
        sigma = p[0]
        Sx, Sc = ca.DM(self.x_scale), ca.DM(self.c_scale)
        X0, X1, C = Sx * xk, Sx * xk1, Sc * c
        sl = self.sl
        lamN, lamP, lamM, gam = C[sl["lam_N"]], C[sl["lam_Tp"]], C[sl["lam_Tm"]], C[sl["gamma"]]
        sN, sP, sM, sF = C[sl["s_N"]], C[sl["s_Tp"]], C[sl["s_Tm"]], C[sl["s_F"]]
        L, h, lam = s.scaling.length, self.h, self.impulse
        vel = L / h
        # (9c)'s smoothing: the stage's ε in a smoothing homotopy, else the constant (the
        # same expression graph, so the same round-off, as without the parameter)
        eps = p[1] if self.cm.cone_epsilon_start is not None else self.cm.cone_epsilon
        impulses = {b.name: ca.DM.zeros(3) for b in s.objects}
        gap_rows, slip_rows_p, slip_rows_m, cone_rows = [], [], [], []
        for i, cb in enumerate(s.contacts):
            fr = cb.frame(X1)  # geometry at q_{k+1}
            center = cb.obj.q(X1)[:2]
            f_net = lamP[i] - lamM[i]  # impulse along +t
            impulses[cb.obj.name] += wrench_on_object(fr, center, lamN[i], f_net)  # G λ
            D = -cb.slip(X1, fr)  # ġ_T(q_{k+1}, v_{k+1}): object relative to the other body
            gap_rows.append((sN[i] - fr.gap) / L)  # (9a)
            slip_rows_p.append((sP[i] - (D + gam[i])) / vel)  # (9b), t_1 = +t
            slip_rows_m.append((sM[i] - (-D + gam[i])) / vel)  # (9b), t_2 = −t
            form = self.cm.friction_cone
            if form == "polyhedral" and self.frictionless[i, 0]:
                # frictionless: s_F = 0 as the one row (λ_T± are fixed at 0 by bounds; the
                # three rows would pin s_F between two inequalities, with no interior); the
                # other two are free rows (row_bounds)
                cone_rows += [sF[i] / lam, f_net / lam, (lamP[i] + lamM[i]) / lam]
                continue
            if form == "polyhedral":  # (9c) as |f| <= μ λ_N − s_F <= λ_T+ + λ_T−, all >= 0
                a = (cb.mu * lamN[i] - sF[i]) / lam  # the lifted magnitude
                cone_rows += [a - f_net / lam, a + f_net / lam, (lamP[i] + lamM[i]) / lam - a]
                continue
            if form == "linear":  # E^T λ_T (footnote 4's common form)
                mag = (lamP[i] + lamM[i]) / lam
            else:
                mag = smooth_magnitude(f_net / lam, eps)  # (λ_T^T H λ_T)^(1/2), scaled
            cone_rows.append(sF[i] / lam - (cb.mu * lamN[i] / lam - mag))  # (9c)
        kin, dyn, hand = [], [], []
        g = ca.DM(s.gravity())
        for b in s.bodies:
            q0, q1, v0, v1 = b.q(X0), b.q(X1), b.v(X0), b.v(X1)
            qs = ca.DM(self.q_scale[self._q_index(b)])
            kin.append((q1 - q0 - h * v1) / qs)  # (8a)
            if b.kind in HAND_KINDS:
                hand.append((v1 - v0) * h / qs)  # Δv, scaled as ṽ: bounds a h² / q_scale
                continue
            m, inertia = b.spec.mass, b.spec.inertia_value
            P = impulses[b.name]
            dyn.append((m * (v1[:2] - v0[:2]) - h * m * g - P[:2]) / lam)  # (8b) translation
            dyn.append((inertia * (v1[2] - v0[2]) - P[2]) / (lam * L))  # (8b) rotation
        c_scaled = c  # products in scaled units
        compl_N = c_scaled[sl["lam_N"]] * c_scaled[sl["s_N"]] - sigma
        compl_T = ca.vertcat(
            c_scaled[sl["lam_Tp"]] * c_scaled[sl["s_Tp"]] - sigma,
            c_scaled[sl["lam_Tm"]] * c_scaled[sl["s_Tm"]] - sigma,
        )
        compl_F = c_scaled[sl["gamma"]] * c_scaled[sl["s_F"]] - sigma
        midstep = []
        if self.cm.midstep_penetration is not None:  # g_N at t_k + h/2: (8a) moves q linearly
            X_mid = 0.5 * (X0 + X1)
            midstep = [cb.frame(X_mid).gap / L for cb in s.contacts]
        clear = self.clearance_rows(X0, X1)  # hands off the environment
        # screened contacts (solver.screen_distance): no impulse, only (9a)'s g_N >= 0 at
        # q_{k+1}, and the mid-step gap's bound
        screened = [cb.frame(X1).gap / L for cb in s.screened]
        if s.screened and self.cm.midstep_penetration is not None:
            screened += [cb.frame(0.5 * (X0 + X1)).gap / L for cb in s.screened]
        return [
            ca.vertcat(*kin),
            ca.vertcat(*dyn),
            ca.vertcat(*gap_rows),
            ca.vertcat(*slip_rows_p, *slip_rows_m),
            ca.vertcat(*cone_rows),
            *([] if self.penalty else [compl_N, compl_T, compl_F]),  # penalty: in the cost
            ca.vertcat(*hand) if hand else type(xk)(0, 1),
            *([ca.vertcat(*midstep)] if midstep else []),
            *([ca.vertcat(*clear)] if clear else []),
            *([ca.vertcat(*screened)] if screened else []),
        ]

    def stage_groups(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(name, lb, ub) per stage group, in the order of ``stage_function``."""
        s, nc = self.system, self.nc
        sizes = self._stage_sizes
        inf = np.inf
        hand_lo, hand_hi = [], []
        for b in s.hands:
            qs = self.q_scale[self._q_index(b)]
            amax = np.array(_hand_limits(b.spec)[1], dtype=float)
            hand_lo += list(-amax * self.h**2 / qs)
            hand_hi += list(amax * self.h**2 / qs)
        eq = [("kinematics", sizes[0]), ("dynamics", sizes[1]), ("gap", nc), ("slip", 2 * nc)]
        out = [(n, np.zeros(k), np.zeros(k)) for n, k in eq]
        if self.cm.friction_cone == "polyhedral":
            lo, hi = np.zeros(3 * nc), np.full(3 * nc, inf)
            for i in np.flatnonzero(self.frictionless):  # (stage rows): s_F = 0, two free
                hi[3 * i] = 0.0
                lo[3 * i + 1 : 3 * i + 3] = -inf
            out.append(("cone", lo, hi))
        else:
            out.append(("cone", np.zeros(nc), np.zeros(nc)))
        if not self.penalty:
            out.append(("complementarity_normal", np.full(nc, -inf), np.zeros(nc)))
            out.append(("complementarity_tangential", np.full(2 * nc, -inf), np.zeros(2 * nc)))
            out.append(("complementarity_cone", np.full(nc, -inf), np.zeros(nc)))
        out.append(("hand_acceleration", np.array(hand_lo), np.array(hand_hi)))
        if self.cm.midstep_penetration is not None:
            lo = -self.cm.midstep_penetration / s.scaling.length
            out.append(("gap_midstep", np.full(nc, lo), np.full(nc, inf)))
        if self.n_clearance_rows:
            k = self.n_clearance_rows
            out.append(("hand_clearance", np.zeros(k), np.full(k, inf)))
        if s.screened:
            lo = [0.0] * len(s.screened)
            if self.cm.midstep_penetration is not None:
                lo += [-self.cm.midstep_penetration / s.scaling.length] * len(s.screened)
            out.append(("gap_screened", np.array(lo), np.full(len(lo), inf)))
        return out

    def diagnostics_function(self) -> ca.Function:
        """Per contact at a knot: gap, ġ_T (other body relative to the object, the result
        convention), contact point, normal."""
        s = self.system
        x = ca.SX.sym("x", s.nx)
        X = ca.DM(self.x_scale) * x
        outs = []
        for cb in [*s.contacts, *s.screened]:  # the screened ones last
            fr = cb.frame(X)
            outs.append(ca.vertcat(fr.gap, cb.slip(X, fr), fr.point, fr.normal))
        return ca.Function("ts_contact_diag", [x], [ca.vertcat(*outs)])

    # -- NLP --------------------------------------------------------------------------------
    def build(self) -> dict[str, ca.MX]:
        lay = self.layout
        V = ca.MX.sym("V", lay.n)
        P = ca.MX.sym("P", len(PARAM_NAMES))
        X, C = lay.split(V)
        stage = self.stage_function().expand()
        args = [X[:, :-1], X[:, 1:], C]
        G = stage.map(self.N)(*args, ca.repmat(P, 1, self.N))
        iX, iC = lay.split(np.arange(lay.n, dtype=float))  # variable indices
        ng = G.shape[0]
        g_parts = [ca.vec(G)]
        self.groups = []
        offset = 0
        cone_rows: list[int] = []  # rows of (9c) in the stage function
        for name, lb, ub in self.stage_groups():
            k = lb.size
            if name == "cone" and self.cm.friction_cone == "metric":  # the curved rows
                cone_rows = list(range(offset, offset + k))
            idx = (np.arange(self.N)[:, None] * ng + offset + np.arange(k)).ravel()
            self.groups.append(Group(name, idx, np.tile(lb, self.N), np.tile(ub, self.N)))
            offset += k
        self.stage_map = StageMap(stage, args, [iX[:, :-1], iX[:, 1:], iC], cone_rows)
        m = self.N * ng
        # sums of normal impulses / h >= ε (sec. 4.1); Λ-scaled impulse = mean force / (m g)
        for name, sel, eps in self.normal_sums():
            expr = ca.sum1(C[[self.sl["lam_N"].start + i for i in sel], :])
            g_parts.append(ca.vec(expr))
            idx = np.arange(m, m + self.N)
            self.groups.append(Group(name, idx, np.full(self.N, eps), np.full(self.N, np.inf)))
            m += self.N
        g = ca.vertcat(*g_parts)
        self.lbg, self.ubg = np.zeros(m), np.zeros(m)
        for grp in self.groups:
            self.lbg[grp.rows], self.ubg[grp.rows] = grp.lb, grp.ub
        f = self.build_cost(X, C, P)
        self.lbx, self.ubx = self.variable_bounds()
        self.V, self.P, self.g, self.f = V, P, g, f
        return {"x": V, "p": P, "f": f, "g": g}

    def build_cost(self, X: ca.MX, C: ca.MX, P: ca.MX, X_next: ca.MX | None = None) -> ca.MX:
        """Eq. (12): named weighted terms. Impulses enter scaled by m g h (the mean force over
        the interval in units of m g), hand accelerations Δv/h by g (angles: g / L).

        ``X_next`` (default ``X[:, 1:]``): x_{k+1} as step k sees it. A stage-wise
        formulation (bench/fatrop_ts.py) passes x_{k+1} as a function of step k's variables,
        so that no term couples two steps."""
        s, h, sl = self.system, self.h, self.sl
        Xn = X[:, 1:] if X_next is None else X_next
        names = [cb.name for cb in s.contacts]
        g0 = s.scaling.accel

        def selected(term) -> list[int]:  # noqa: ANN001 - a cost term
            """The term's contacts in this NLP (a screened contact's impulse is 0)."""
            return [names.index(n) for n in self.sc.resolve_contacts(term.contacts) if n in names]

        self.cost_terms = {}
        for term in self.sc.cost:
            w = term.weight
            if term.kind in ("contact_force", "contact_force_rate"):
                sel = selected(term)
                rows = [sl["lam_N"].start + i for i in sel]
                if term.kind == "contact_force_rate" or term.tangential:
                    rows += [sl["lam_Tp"].start + i for i in sel]
                    rows += [sl["lam_Tm"].start + i for i in sel]
                if term.kind == "contact_force":
                    expr = w * h * ca.sumsqr(C[rows, :])
                else:
                    expr = w / h * ca.sumsqr(C[rows, 1:] - C[rows, :-1])
            elif term.kind == "friction_work":  # μ λ_N γ = |λ_T| |ġ_T| when sliding (9b)-(9c)
                sel = selected(term)
                mu = ca.DM([s.contacts[i].mu for i in sel])
                lam_N = C[[sl["lam_N"].start + i for i in sel], :]
                gamma = C[[sl["gamma"].start + i for i in sel], :]
                expr = w * h * ca.dot(mu, ca.sum2(lam_N * gamma)) if sel else ca.MX(0)
            elif term.kind == "acceleration":
                hands = (
                    s.hands if term.manipulators is None else [s.body(n) for n in term.manipulators]
                )
                parts = []
                for b in hands:
                    o = b.q_offset + b.nq
                    acc = (Xn[o : o + b.nq, :] - X[o : o + b.nq, :-1]) / h  # ṽ per time
                    lin = [g0 if c in ("x", "y", "w") else g0 / s.scaling.length for c in b.coords]
                    a_scale = ca.DM(self.x_scale[o : o + b.nq] / np.array(lin))
                    parts.append(ca.sumsqr(a_scale * acc))
                expr = w * h * sum(parts, ca.MX(0))
            else:  # tracking
                obj = s.body(term.object or self.sc.task_object().name)
                j = obj.coords.index(term.component)
                sc_j = self.x_scale[obj.q_offset + j]
                r = reference_path(self.sc, term, self.t) / sc_j
                expr = w * h * ca.sumsqr(Xn[obj.q_offset + j, :] - ca.DM(r[1:]).T)
            self.cost_terms[term.name] = expr
        if self.cm.gamma_weight > 0:  # γ is arbitrary where no impulse acts (footnote 3)
            self.cost_terms["gamma_regularisation"] = (
                self.cm.gamma_weight * h * ca.sumsqr(C[sl["gamma"], :])
            )
            # with the H metric only λ_T+ − λ_T− enters (8b) and (9c): where a contact sticks
            # (s_T± = 0) both could grow together up to the impulse limit; this gives that
            # direction curvature (the NLP's Hessian is otherwise singular along it)
            lam_T = C[sl["lam_Tp"].start : sl["lam_Tm"].stop, :]
            self.cost_terms["friction_split_regularisation"] = (
                self.cm.gamma_weight * h * ca.sumsqr(lam_T)
            )
        if self.penalty:  # ρ Σ λ s over (9a)-(9c), every factor bounded below by 0
            products = sum(
                (ca.sum1(ca.sum2(C[sl[a], :] * C[sl[b], :])) for a, b in COMPLEMENTARY),
                ca.MX(0),
            )
            self.cost_terms["complementarity_penalty"] = P[0] * products
        return sum(self.cost_terms.values(), ca.MX(0))

    def variable_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        s, sc, N = self.system, self.sc, self.N
        xlo, xhi = np.full(s.nx, -np.inf), np.full(s.nx, np.inf)
        for b in s.hands:
            o, spec = b.q_offset, b.spec
            ws = spec.workspace
            xlo[o : o + 2], xhi[o : o + 2] = [ws.x[0], ws.y[0]], [ws.x[1], ws.y[1]]
            if b.kind == "parallel_gripper":
                xlo[o + 3], xhi[o + 3] = spec.opening_range
                if spec.orientation_range is not None:
                    xlo[o + 2], xhi[o + 2] = spec.orientation_range
            vmax = np.array(_hand_limits(spec)[0], dtype=float)
            xlo[o + b.nq : o + 2 * b.nq], xhi[o + b.nq : o + 2 * b.nq] = -vmax, vmax
        for b in s.objects:
            o = b.q_offset
            lo, hi = self.object_region(b.spec.size)
            xlo[o : o + 2], xhi[o : o + 2] = lo, hi
            vmax, w_max = self.object_speed_limits(b.spec, b.spec.size)
            xlo[o + 3 : o + 6], xhi[o + 3 : o + 6] = [-vmax, -vmax, -w_max], [vmax, vmax, w_max]
        obj = s.body(sc.task_object().name)
        if sc.task.position_box is not None:
            bx, o = sc.task.position_box, obj.q_offset
            xlo[o : o + 2] = np.maximum(xlo[o : o + 2], [bx.x[0], bx.y[0]])
            xhi[o : o + 2] = np.minimum(xhi[o : o + 2], [bx.x[1], bx.y[1]])
        xlo, xhi = xlo / self.x_scale, xhi / self.x_scale
        Xlo, Xhi = np.tile(xlo[:, None], (1, N + 1)), np.tile(xhi[:, None], (1, N + 1))
        fix_boundary_states(Xlo, Xhi, s, obj, self.x_scale)
        nc, sl = self.nc, self.sl
        clo, chi = np.zeros(CV * nc), np.full(CV * nc, np.inf)
        lim = self.cm.impulse_limit * s.scenario.weight_ratio()  # carries a heavier weight too
        for k in ("lam_N", "lam_Tp", "lam_Tm", "s_F"):
            chi[sl[k]] = (
                lim if k != "s_F" else lim * (1 + max((c.mu for c in s.contacts), default=0))
            )
        gam = GAMMA_LIMIT / (s.scaling.length / self.h)
        for k in ("gamma", "s_Tp", "s_Tm"):
            chi[sl[k]] = gam if k == "gamma" else 2 * gam + 2 * OBJECT_SPEED_LIMIT
        # a frictionless pair (μ = 0): (9c) holds λ_T at 0 and s_F = −‖λ_T‖ at its bound, a
        # point with no interior (every σ stage had crawled, the polish rescuing the plan);
        # λ_T± are fixed at 0 by bounds and s_F keeps no bound, (9c) itself (the polyhedral
        # form: its one row s_F = 0) holding it at 0. γ then enters no other row: (9b) only
        # bounded it below by |ġ_T|, leaving it anywhere above (a capsule at rest reported
        # 0.25 m/s); it is fixed at 0 and s_T± = ±ġ_T keep no bound (the result reports
        # γ = |ġ_T|, the least (9b) admits, as for a screened contact)
        for i in np.flatnonzero(self.frictionless):  # environment pairs: see __post_init__
            chi[sl["lam_Tp"].start + i] = chi[sl["lam_Tm"].start + i] = 0.0
            chi[sl["gamma"].start + i] = 0.0
            clo[sl["s_F"].start + i] = -np.inf
            clo[sl["s_Tp"].start + i] = clo[sl["s_Tm"].start + i] = -np.inf
        Clo, Chi = np.tile(clo[:, None], (1, N)), np.tile(chi[:, None], (1, N))
        for i, k in self.pinned_gaps(Xlo, Xhi):
            Clo[sl["s_N"].start + i, k - 1] = -np.inf
        return self.layout.join(Xlo, Clo), self.layout.join(Xhi, Chi)

    def pinned_gaps(self, Xlo: np.ndarray, Xhi: np.ndarray) -> list[tuple[int, int]]:
        """(contact, knot) of the environment contacts whose gap the boundary conditions
        fix: the object's pose at the knot is fixed by bounds (x_N with every terminal
        coordinate given) or by (8a) from fixed ones (x_{N-1} = q_N - h v_N with a zero
        terminal velocity too, and further back over ``task.terminal.rest_for``). There
        s_N = g_N is a constant >= 0, and its bound s_N >= 0 is left out where that constant
        is 0: an interior point method needs the bounds' interior, and an equality holding
        s_N at its bound has none (the barrier drives the bound's multiplier, and with it
        IPOPT's Hessian regularisation, without limit)."""
        out: list[tuple[int, int]] = []
        gaps = None  # g_N of every contact at the fixed terminal pose, when first needed
        for i, cb in enumerate(self.system.contacts):
            if cb.kind != "environment":
                continue
            o, nq = cb.obj.q_offset, cb.obj.nq
            q, v = slice(o, o + nq), slice(o + nq, o + 2 * nq)
            if not np.array_equal(Xlo[q, -1], Xhi[q, -1]):
                continue
            knots = [self.N]  # and back through (8a) while the velocity is fixed at 0
            while knots[-1] > 1 and np.array_equal(Xlo[v, knots[-1]], Xhi[v, knots[-1]]):
                if np.any(Xlo[v, knots[-1]]):
                    break
                knots.append(knots[-1] - 1)
            if gaps is None:
                x = np.where(np.isfinite(Xlo[:, -1]), Xlo[:, -1], 0.0)  # scaled
                gaps = np.array(self.diagnostics_function()(x)).ravel()[0::6]
            if abs(gaps[i]) <= PINNED_GAP_TOL * self.system.scaling.length:
                out += [(i, k) for k in knots]
        return out

    # -- initial guess --------------------------------------------------------------------
    def object_guess(self) -> np.ndarray:
        """Physical X: objects along a smooth blend to the terminal values (tracking
        references where given) or through their ``guess.waypoints``, moved clear of the
        environment (``push_clear``); grippers close on the task object and turn with it,
        point fingers wait (bodies with waypoints follow them instead, moved with the task
        object where they hold it)."""
        s, sc, t = self.system, self.sc, self.t
        X = np.tile(s.x_initial()[:, None], (1, self.N + 1))
        unmoved = moved = None  # the task object's hinted path and its shift clear of edges
        for b in s.objects:
            spec = b.spec
            q = waypoint_path(sc, b.name, t)
            if q is None:
                q = self._default_object_path(b)
            dq = np.vstack([[0.0, 0.0], push_clear(sc, spec, q[1:])])
            if b.name == sc.task_object().name:
                unmoved, moved = q.copy(), dq
            q[:, :2] += dq
            X[b.q_offset : b.q_offset + 3] = q.T
        obj = s.body(sc.task_object().name)
        qo = X[obj.q_offset : obj.q_offset + 3]
        approach = np.clip(t / (APPROACH * sc.horizon.T), 0.0, 1.0)
        approach = smoothstep(approach)[None, :]
        for b in s.hands:
            hinted = waypoint_path(sc, b.name, t)
            if hinted is not None and unmoved is not None:
                # a hand holding the object where it was moved clear moves with it
                # (continuously: fully where a fingertip touches, not from CARRY_BAND on)
                gap = _tip_gaps(b, obj.spec, unmoved, hinted)
                hinted[:, :2] += moved * np.clip(1.0 - gap / CARRY_BAND, 0.0, 1.0)[:, None]
            if hinted is not None:
                X[b.q_offset : b.q_offset + b.nq] = hinted.T
                continue
            if b.kind != "parallel_gripper":
                continue  # point fingers wait where they start
            spec, o = b.spec, b.q_offset
            # pinch the object across its length (capsule: the end caps), turning with it
            w = min(obj.spec.size, spec.opening_range[1])
            target = np.vstack([qo[:2], spec.orientation + qo[2] - qo[2, 0], np.full_like(t, w)])
            target[0] = np.clip(target[0], *spec.workspace.x)
            target[1] = np.clip(target[1], *spec.workspace.y)
            if spec.orientation_range is not None:
                target[2] = np.clip(target[2], *spec.orientation_range)
            start = X[o : o + 4, :1]
            X[o : o + 4] = (1 - approach) * start + approach * target
        for b in s.bodies:  # backward Euler velocities, consistent with (8a)
            o = b.q_offset
            X[o + b.nq : o + 2 * b.nq, 1:] = np.diff(X[o : o + b.nq], axis=1) / self.h
        return X

    def _default_object_path(self, b) -> np.ndarray:  # noqa: ANN001 - a BodyBlock
        """(N+1, 3): a smooth blend to the terminal values, tracking references where given;
        a free object (no terminal pose or rest, no tracking term) is rolled out under
        gravity and its environment contacts (``_rollout_path``): held at its start pose it
        had been a guess far from a capsule sliding off a ledge and falling. (An object
        brought to rest keeps its start pose: rolled out, the metric cone's slide to rest had
        taken 278 iterations instead of 99.)"""
        sc, t = self.sc, self.t
        posed = b.name == sc.task_object().name and any(
            getattr(sc.task.terminal, k) is not None for k in ("x", "y", "theta")
        )
        free = not posed and not self.comes_to_rest(b.spec)
        if free and not any(
            isinstance(c, TrackingCost) and (c.object or sc.task_object().name) == b.name
            for c in sc.cost
        ):
            return self._rollout_path(b)
        blend = smootherstep(np.clip(t / arrival_time(sc), 0.0, 1.0))
        q = np.empty((self.N + 1, 3))
        for j, comp in enumerate(("x", "y", "theta")):
            start = getattr(b.spec.pose, comp)
            goal = getattr(sc.task.terminal, comp) if b.name == sc.task_object().name else None
            q[:, j] = start + (0.0 if goal is None else (goal - start) * blend)
        for c in sc.cost:
            if isinstance(c, TrackingCost) and (c.object or sc.task_object().name) == b.name:
                q[:, ("x", "y", "theta").index(c.component)] = reference_path(sc, c, t)
        return q

    def _rollout_path(self, b) -> np.ndarray:  # noqa: ANN001 - a BodyBlock
        """(N+1, 3): the object's motion under gravity and its environment contacts alone,
        (8a)-(9c) rolled out one step at a time from its initial state: each step's impulses
        by projected Gauss-Seidel on the contacts' gaps at q_{k+1}, linearised (λ_N >= 0
        keeps g_N(q_{k+1}) >= 0) and Coulomb's |λ_T| <= μ λ_N against the contact point's
        sliding at v_{k+1}, relinearised ``ROLLOUT_PASSES`` times (first at q_k, where the
        gaps are >= 0: from a predicted pose past an edge the normal had pointed through it,
        and a fast disk tunnelled the floor); hands are ignored (they are not in the
        object's contacts)."""
        s, h, spec = self.system, self.h, b.spec
        mine = [
            (i, cb)
            for i, cb in enumerate([*s.contacts, *s.screened])
            if cb.obj is b and cb.kind == "environment"
        ]
        o = b.q_offset
        x = s.x_initial().astype(float)
        qk, vk = x[o : o + 3].copy(), x[o + 3 : o + 6].copy()
        out = np.empty((self.N + 1, 3))
        out[0] = qk
        grav = np.r_[s.gravity(), 0.0]
        if not mine:
            for k in range(self.N):
                vk = vk + h * grav
                qk = qk + h * vk
                out[k + 1] = qk
            return out
        diag = self.diagnostics_function()
        minv = 1.0 / np.array([spec.mass, spec.mass, spec.inertia_value])
        lam = np.zeros((len(mine), 2))
        for k in range(self.N):
            vfree = vk + h * grav
            v = vfree.copy()
            for p in range(ROLLOUT_PASSES):
                vlin = np.zeros(3) if p == 0 else v.copy()
                x[o : o + 3], x[o + 3 : o + 6] = qk + h * vlin, v
                D = np.array(diag(x / self.x_scale)).ravel()
                rows = []
                for i, cb in mine:
                    gap, point, n = D[6 * i], D[6 * i + 2 : 6 * i + 4], D[6 * i + 4 : 6 * i + 6]
                    r = point - (qk[:2] + h * vlin[:2])
                    t = np.array([-n[1], n[0]])
                    jn = np.array([n[0], n[1], r[0] * n[1] - r[1] * n[0]])
                    jt = np.array([t[0], t[1], r[0] * t[1] - r[1] * t[0]])
                    rows.append((gap, jn, jt, cb.mu))
                # v anew from the impulses on these frames
                v = vfree + sum(
                    minv * (jn * lam[j, 0] + jt * lam[j, 1])
                    for j, (_, jn, jt, _) in enumerate(rows)
                )
                for _ in range(ROLLOUT_SWEEPS):
                    before = lam.copy()
                    for j, (gap, jn, jt, mu) in enumerate(rows):
                        w = gap + h * _dot(jn, v - vlin)
                        new = max(0.0, lam[j, 0] - w / (h * _dot(jn, minv * jn)))
                        v = v + minv * jn * (new - lam[j, 0])
                        lam[j, 0] = new
                        cap = mu * lam[j, 0]
                        slip = _dot(jt, v) / _dot(jt, minv * jt)
                        new = min(max(lam[j, 1] - slip, -cap), cap)
                        v = v + minv * jt * (new - lam[j, 1])
                        lam[j, 1] = new
                    if np.array_equal(lam, before):  # a sweep that changed nothing, bit for
                        break  # bit, leaves v as it was: every later one would repeat it
            vk = v
            qk = qk + h * vk
            out[k + 1] = qk
        return out

    def initial_guess(self, params: np.ndarray) -> np.ndarray:
        s, sl, nc = self.system, self.sl, self.nc
        X = self.object_guess()
        Xs = X / self.x_scale[:, None]
        D = np.array(self.diagnostics_map(Xs[:, 1:]))
        gap, normal = D[0::6][:nc], np.stack([D[4::6][:nc], D[5::6][:nc]])
        C = np.zeros((CV * nc, self.N))
        gdir = s.gravity() / max(np.linalg.norm(s.gravity()), 1e-12)
        near = gap < NEAR_CONTACT
        for i, cb in enumerate(s.contacts):  # weight shared by the near contacts
            count = np.maximum(
                sum(near[j] for j, c2 in enumerate(s.contacts) if c2.obj is cb.obj), 1
            )
            support = np.maximum(-(gdir[0] * normal[0, i] + gdir[1] * normal[1, i]), 0.0)
            C[sl["lam_N"].start + i] = np.where(near[i], support / count, 0.0)
        self._fill_lifted(Xs, C, self._eps(params), D)  # γ = |ġ_T|, the slacks from (9a)-(9c)
        return np.clip(self.layout.join(Xs, C), self.lbx, self.ubx)

    def guess_gaps(self) -> dict[str, np.ndarray]:
        """Each contact's gap (m) at the knots t_1 .. t_N of the initial guess's motion
        (``object_guess``: what ``initial_guess`` starts from, without its impulses)."""
        X = self.object_guess()
        D = np.array(self.diagnostics_map((X / self.x_scale[:, None])[:, 1:]))
        s = self.system
        return {cb.name: D[6 * i] for i, cb in enumerate([*s.contacts, *s.screened])}

    def resample(self, coarse: Trajectory, params: np.ndarray) -> np.ndarray:
        """Initial point on this grid from a plan on a coarser one (grid refinement).

        Under (8a) v_{k+1} is the constant velocity over (t_k, t_{k+1}]: coarse step
        velocities are interpolated linearly between the coarse interval midpoints and
        integrated with (8a) from q_0, so the fine kinematics hold exactly and the velocity
        changes are spread over the fine steps (as the acceleration bounds need). Each fine
        step carries the impulse of its coarse interval times h_f / h_c (the same mean
        force); the lifted s_N, s_T±, s_F are re-evaluated from their defining equalities."""
        s, sl, nc = self.system, self.sl, self.nc
        tc = np.asarray(coarse.t)
        hc = np.diff(tc)
        tmid_c = 0.5 * (tc[:-1] + tc[1:])
        tf = self.t
        tmid = 0.5 * (tf[:-1] + tf[1:])
        km = np.clip(np.searchsorted(tc, tmid, side="right") - 1, 0, len(hc) - 1)
        X = np.zeros((s.nx, self.N + 1))
        by_name = {b.name: b for b in coarse.bodies}
        for b in s.bodies:
            q, vel = np.asarray(by_name[b.name].q), np.asarray(by_name[b.name].v)
            vs = np.column_stack(
                [
                    np.interp(tmid, np.r_[tc[0], tmid_c, tc[-1]], np.r_[v[0], v[1:], v[-1]])
                    for v in vel.T
                ]
            )
            qs = q[0] + np.vstack([np.zeros(b.nq), np.cumsum(vs * np.diff(tf)[:, None], axis=0)])
            X[b.q_offset : b.q_offset + b.nq] = qs.T
            X[b.q_offset + b.nq : b.q_offset + 2 * b.nq] = np.vstack([vel[0], vs]).T
        x_lo, x_hi = self.layout.split(self.lbx)[0], self.layout.split(self.ubx)[0]
        Xs = np.clip(X / self.x_scale[:, None], x_lo, x_hi)
        ratio = (np.diff(tf) / hc[km])[None, :]
        by_contact = {c.name: c for c in coarse.contacts}
        C = np.zeros((CV * nc, self.N))
        for i, cb in enumerate(s.contacts):
            cc = by_contact[cb.name]
            pm = np.asarray(cc.tangential_pm, dtype=float).reshape(-1, 2)
            C[sl["lam_N"].start + i] = np.asarray(cc.normal)[km]
            C[sl["lam_Tp"].start + i] = pm[km, 0]
            C[sl["lam_Tm"].start + i] = pm[km, 1]
            C[sl["gamma"].start + i] = np.asarray(cc.gamma)[km]
        C[: 3 * nc] *= ratio / self.impulse
        C[sl["gamma"]] /= s.scaling.length / self.h
        self._rebalance_impulses(coarse, X, C, km)
        self._fill_lifted(Xs, C, self._eps(params))
        return np.clip(self.layout.join(Xs, C), self.lbx, self.ubx)

    def _rebalance_impulses(
        self, coarse: Trajectory, X: np.ndarray, C: np.ndarray, km: np.ndarray
    ) -> None:
        """Fit the fine steps' impulses to the fine velocities: the interpolated velocities
        spread a coarse step's velocity change over its neighbours, the mean-force impulses
        do not (on A.2 the resampled point violated (8b) by 1.4 m g h). Per object and fine
        step k, the contact wrenches of the coarse intervals km-1, km, km+1 (coarse
        geometry) are weighted by w >= 0 to match M Δv − h M g of (8b) in least squares,
        with a pull towards the mean-force weights, where that fits better than the mean
        force; each contact's impulse (normal and friction alike, so the cone holds) is its
        weighted sum."""
        s, nc = self.system, self.nc
        hc = np.diff(np.asarray(coarse.t))
        hf = np.diff(self.t)
        nk = len(hc)
        g = s.gravity()
        by_name = {c.name: c for c in coarse.contacts}
        centres = {b.name: np.asarray(b.q)[1:, :2] for b in coarse.bodies}
        wrench, lam = {}, {}
        for i, cb in enumerate(s.contacts):
            cc = by_name[cb.name]
            n = np.asarray(cc.normal_direction, float)
            pt = np.asarray(cc.point, float)
            lN = np.asarray(cc.normal, float)
            pm = np.asarray(cc.tangential_pm, float).reshape(-1, 2)
            f = lN[:, None] * n + (pm[:, 0] - pm[:, 1])[:, None] * ref.perp(n)
            r = pt - centres[cb.obj.name]
            wrench[i] = np.column_stack([f, r[:, 0] * f[:, 1] - r[:, 1] * f[:, 0]])
            lam[i] = np.column_stack([lN, pm])  # physical coarse impulses (nk, 3)
        fine = C[: 3 * nc].reshape(3, nc, -1) * self.impulse  # (λ_N, λ_T+, λ_T−) physical
        for b in s.objects:
            mass = np.array([b.spec.mass, b.spec.mass, b.spec.inertia_value])
            vel = X[b.q_offset + 3 : b.q_offset + 6]
            P = mass[:, None] * np.diff(vel, axis=1)
            P[:2] -= hf[None, :] * b.spec.mass * g[:, None]
            unit = b.spec.mass * max(float(np.linalg.norm(g)), 1e-12) * hf
            rows = np.array([1.0, 1.0, 1.0 / s.scaling.length])
            mine = [i for i, cb in enumerate(s.contacts) if cb.obj is b]
            for k in range(self.N):
                cols, keys, w0 = [], [], []
                for kc in (km[k] - 1, km[k], km[k] + 1):
                    if not 0 <= kc < nk:
                        continue
                    for i in mine:
                        if np.any(lam[i][kc] > 0):
                            cols.append(wrench[i][kc] * rows / unit[k])
                            keys.append((i, kc))
                            w0.append(hf[k] / hc[kc] if kc == km[k] else 0.0)
                if not cols:
                    continue
                w = _pulled_fit(np.array(cols).T, P[:, k] * rows / unit[k], np.array(w0))
                if w is None:
                    continue  # no better than the mean force: keep it
                fine[:, mine, k] = 0.0
                for (i, kc), wi in zip(keys, w, strict=True):
                    fine[:, i, k] += wi * lam[i][kc]
        C[: 3 * nc] = fine.reshape(3 * nc, -1) / self.impulse

    @staticmethod
    def _eps(params: np.ndarray) -> float:
        """(9c)'s smoothing in a stage's parameters (σ, ε)."""
        return float(np.asarray(params, dtype=float).ravel()[1])

    def _fill_lifted(
        self, Xs: np.ndarray, C: np.ndarray, eps: float, D: np.ndarray | None = None
    ) -> None:
        """s_N = g_N, s_T± = ±ġ_T + γ with γ >= |ġ_T| (0 for a frictionless edge pair),
        s_F = μ λ_N − |λ_T+ − λ_T−| >= 0 (by shrinking the friction impulse into the cone):
        the equalities of (9a)-(9c) at Xs (``D``: the contact diagnostics at Xs[:, 1:], when
        already evaluated)."""
        s, sl, nc = self.system, self.sl, self.nc
        if D is None:
            D = np.array(self.diagnostics_map(Xs[:, 1:]))
        vel = s.scaling.length / self.h
        gap, Dt = D[0::6][:nc], -D[1::6][:nc] / vel
        gam = np.where(self.frictionless, 0.0, np.maximum(C[sl["gamma"]], np.abs(Dt)))  # (bounds)
        C[sl["gamma"]] = gam
        C[sl["s_N"]] = np.maximum(gap, 0.0) / s.scaling.length
        C[sl["s_Tp"]] = Dt + gam
        C[sl["s_Tm"]] = gam - Dt
        mu = np.array([cb.mu for cb in s.contacts])[:, None]
        lam_N = C[sl["lam_N"]]
        f = C[sl["lam_Tp"]] - C[sl["lam_Tm"]]
        if self.cm.friction_cone == "linear":  # the same net impulse, one direction each
            C[sl["lam_Tp"]], C[sl["lam_Tm"]] = np.maximum(f, 0.0), np.maximum(-f, 0.0)
        scale = np.minimum(1.0, mu * lam_N / np.maximum(np.abs(f), 1e-300))
        C[sl["lam_Tp"]] *= scale
        C[sl["lam_Tm"]] *= scale
        f = C[sl["lam_Tp"]] - C[sl["lam_Tm"]]
        if self.cm.friction_cone == "linear":
            mag = C[sl["lam_Tp"]] + C[sl["lam_Tm"]]
        elif self.cm.friction_cone == "polyhedral":
            mag = np.abs(f)
        else:
            mag = smooth_magnitude_np(f, eps)
        C[sl["s_F"]] = np.maximum(mu * lam_N - mag, 0.0)

    # -- results ----------------------------------------------------------------------------
    def complementarity_residual(self, v: np.ndarray) -> float:
        """Largest complementarity product at v, scaled units (impulse / m g h times gap / L
        or velocity / (L / h)); the relaxation guarantees <= σ."""
        _, C = self.layout.split(np.asarray(v, dtype=float).ravel())
        sl = self.sl
        return float(
            max(np.max(np.abs(C[sl[a]] * C[sl[b]]), initial=0.0) for a, b in COMPLEMENTARY)
        )

    def decode(self, v: np.ndarray, params: np.ndarray) -> Trajectory:
        s, sl = self.system, self.sl
        Xs, Cs = self.layout.split(np.asarray(v, dtype=float).ravel())
        X = Xs * self.x_scale[:, None]
        C = Cs * self.c_scale[:, None]
        D = np.array(self.diagnostics_map(Xs[:, 1:]))
        bodies = []
        for b in s.bodies:
            q = X[b.q_offset : b.q_offset + b.nq].T
            vel = X[b.q_offset + b.nq : b.q_offset + 2 * b.nq].T
            u = (np.diff(vel, axis=0) / self.h).tolist() if b.kind in HAND_KINDS else None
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
        contacts = {}
        zero = np.zeros(self.N)
        for i, cb in enumerate([*s.contacts, *s.screened]):
            d = D[6 * i : 6 * i + 6]
            if i < self.nc:
                lp, lm = C[sl["lam_Tp"].start + i], C[sl["lam_Tm"].start + i]
                lam_N, gamma = C[sl["lam_N"].start + i], C[sl["gamma"].start + i]
                if cb.mu == 0.0:  # γ fixed at 0 (an edge's), or free above |ġ_T| with s_F
                    gamma = np.abs(d[1])  # pinned at 0 (a finger's): the least (9b) admits
            else:  # screened: no impulse, and γ = |ġ_T|, the least (9b) admits
                lp, lm, lam_N, gamma = zero, zero, zero, np.abs(d[1])
            contacts[cb.name] = ContactTrajectory(
                name=cb.name,
                a=cb.a,
                b=cb.b,
                kind=cb.kind,
                mu=cb.mu,
                quantity="impulse",
                normal=lam_N.tolist(),
                tangential=(lp - lm).tolist(),
                gap=d[0].tolist(),
                sliding_velocity=d[1].tolist(),
                point=d[2:4].T.tolist(),
                normal_direction=d[4:6].T.tolist(),
                tangential_pm=np.column_stack([lp, lm]).tolist(),
                gamma=gamma.tolist(),
                feature=cb.tip if cb.kind == "finger" else cb.cap,
            )
        return Trajectory(
            t=self.t.tolist(),
            bodies=bodies,
            contacts=[contacts[cb.name] for cb in s.all_contacts],
            suggested=self.suggested_paths(),
        )


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """a · b of 3-vectors in scalar arithmetic (numpy's dot goes through its BLAS, whose
    kernels round by the CPU: ``_pulled_fit``)."""
    return float(a[0] * b[0] + a[1] * b[1] + a[2] * b[2])


def _hand_limits(spec) -> tuple[list[float], list[float]]:
    """(velocity bounds, acceleration bounds) per coordinate of a hand."""
    if spec.type == "parallel_gripper":
        v = [spec.max_velocity] * 2 + [spec.max_angular_velocity, spec.max_opening_velocity]
        a = [spec.max_acceleration] * 2 + [
            spec.max_angular_acceleration,
            spec.max_opening_acceleration,
        ]
        return v, a
    return [spec.max_velocity] * 2, [spec.max_acceleration] * 2


def _pulled_fit(
    A: np.ndarray, rhs: np.ndarray, w0: np.ndarray, pull: float = 1e-2
) -> np.ndarray | None:
    """argmin |A w - rhs|^2 + pull |w - w0|^2, clipped to w >= 0; None where the clipped w
    fits no better than w0.

    In CasADi's dense arithmetic, not numpy's: numpy's products and solves go through its
    OpenBLAS, whose kernels it picks by the CPU (SkylakeX, Haswell, ...) and which round
    differently, and A.2's resampled point followed them. CasADi's own loops are the same on
    every CPU (tests/planning/test_libm.py)."""
    Ad, r = ca.DM(A), ca.DM(rhs)
    normal = ca.mtimes(Ad.T, Ad) + pull * ca.DM.eye(A.shape[1])
    w = np.maximum(np.array(ca.solve(normal, ca.mtimes(Ad.T, r) + pull * ca.DM(w0))).ravel(), 0.0)

    def misfit(x: np.ndarray) -> float:
        return float(ca.norm_2(ca.mtimes(Ad, ca.DM(x)) - r))

    return None if misfit(w) >= misfit(w0) else w


def _exact_gap(sc: Scenario, spec, q: np.ndarray) -> np.ndarray:
    """Smallest exact gap to any edge of poses q (K, 3), numpy (inf without edges)."""
    gaps = [np.full(len(q), np.inf)]
    for e in sc.edges():
        if spec.type == "capsule":
            gaps.append(
                ref.capsule_segment_gap(q[:, :2], q[:, 2], spec.half_length, spec.radius, e.a, e.b)
            )
        else:
            gaps.append(ref.disk_segment(q[:, :2], spec.radius, e.a, e.b)[0])
    return np.min(gaps, axis=0)


def _tip_gaps(hand, spec, qo: np.ndarray, qh: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """Per knot: the smallest exact gap between the hand's fingertips at qh (K, nq) and the
    object at qo (K, 3)."""
    if hand.kind == "parallel_gripper":
        tips = [ref.gripper_fingertip(qh, j) for j in (0, 1)]
    else:
        tips = [qh[:, :2]]

    def gap(p: np.ndarray) -> np.ndarray:
        if spec.type == "capsule":
            d = ref.capsule_point_distance(qo[:, :2], qo[:, 2], spec.half_length, p)
            return d - spec.radius
        return ref.disk_point(qo[:, :2], spec.radius, p)[0]

    return np.min([gap(p) for p in tips], axis=0)


def push_clear(sc: Scenario, spec, q: np.ndarray) -> np.ndarray:
    """Per pose of q (K, 3): a small translation (K, 2) that clears the object of every
    edge (0 where already clear): Newton steps on the smallest exact gap along its gradient
    in (x, y) (finite differences), all poses at once, for poses deeper than PUSH_TOL;
    shallower ones are lifted straight up (``_lift_clear``)."""
    q = np.asarray(q, dtype=float)
    shift = np.zeros((len(q), 2))
    eps = 1e-7
    pushed = np.zeros(len(q), dtype=bool)
    for _ in range(30):
        p = q.copy()
        p[:, :2] += shift
        g = _exact_gap(sc, spec, p)
        inside = (g < -PUSH_TOL) | (pushed & (g < 0))  # pushed poses: until clear
        if not inside.any():
            break
        pushed |= inside
        grad = np.empty((len(q), 2))
        for j in range(2):
            d = p.copy()
            d[:, j] += eps
            grad[:, j] = (_exact_gap(sc, spec, d) - g) / eps
        step = -g / np.maximum(np.sum(grad**2, axis=1), 1e-12)
        step = step * (1 + 1e-3) + 1e-12  # a hair beyond the surface, not on it
        shift += np.where(inside, step, 0.0)[:, None] * grad
    p = q.copy()
    p[:, :2] += shift
    shift[:, 1] += np.where(pushed, 0.0, _lift_clear(sc, spec, p))
    return shift


def _lift_clear(sc: Scenario, spec, q: np.ndarray) -> np.ndarray:
    """Per pose of q (K, 3): the smallest upward shift that clears the object of every edge
    (0 where already clear), by bisection on all poses at once."""
    q = np.asarray(q, dtype=float)
    touching = _exact_gap(sc, spec, q) < 0
    lo, hi = np.zeros(len(q)), np.full(len(q), 2 * spec.size)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        clear = _exact_gap(sc, spec, q + mid[:, None] * np.array([0.0, 1.0, 0.0])) >= 0
        hi, lo = np.where(clear, mid, hi), np.where(clear, lo, mid)
    return np.where(touching, hi, 0.0)
