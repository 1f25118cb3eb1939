"""The baseline: the engine's NLP written the way a newcomer would write it.

``casadi.Opti``, one MX decision variable per knot, (lifted) midpoint and control, constraints added
one time step at a time from MX expressions (``opti.subject_to``), no ``expand``, no
``map``. The equations are the engine's own: the transcription's symbolic helpers (contact
frames and slips, the spring law, the scaled funnel, the system's xdot and wrenches, the
cost terms) are called on MX here, so the baseline follows the engine as it evolves. For
both models the engine's ``stage_rows`` (the rows of one time step: eqs. 3-7 of the penalty
model, 8-9 of the time-stepping model) are called on MX, one time step at a time.
``equivalence`` evaluates both NLPs at the same points and is asserted by the smoke test; a
constraint group the baseline does not know makes it raise.

Everything else is the engine's: ``BaselinePlanner`` is a ``Planner`` whose NLP is the Opti
problem (``opti.x``, ``opti.p``, ``opti.f``, ``opti.g``), solved by the engine's own solve
loop, so initial guess, variable bounds (as IPOPT bounds, like Opti's
``detect_simple_bounds``), homotopy stages, stage transfer, warm starts, grid refinement and
IPOPT options are identical by construction and only the formulation differs. Where the
scenario takes the cone rows' absolute curvature on a grid (``solver.cone_curvature``,
``fine_cone_curvature``: the algorithm's steps, not the NLP), the baseline's Hessian on that
grid is CasADi's of the Opti problem plus the engine's correction
(``BaselinePlanner.absolute_hessian``). (Opti's own
``solve`` wrapper, which re-bakes the problem on each call, is not timed: that would make the
baseline slower still, so the measured ratio is conservative.)
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from worker.planning.derivatives import pair_curvature_correction
from worker.planning.penalty import PARAM_NAMES
from worker.planning.solve import Planner, with_free_variable


def _subject_to(opti: ca.Opti, expr: ca.MX, lb: np.ndarray, ub: np.ndarray) -> None:
    """lb <= expr <= ub, written as the newcomer would: ==, <=, >= or bounded."""
    if expr.shape[0] == 0:
        return
    if np.array_equal(lb, ub):
        opti.subject_to(expr == ca.DM(lb))
    elif np.all(np.isinf(lb)):
        opti.subject_to(expr <= ca.DM(ub))
    elif np.all(np.isinf(ub)):
        opti.subject_to(expr >= ca.DM(lb))
    else:
        opti.subject_to(opti.bounded(ca.DM(lb), expr, ca.DM(ub)))


def _add_step(opti: ca.Opti, rows: list[ca.MX], groups: list[tuple[str, Any, Any]]) -> None:
    """One time step's rows (the engine's ``stage_rows`` on MX) with its groups' bounds."""
    if len(rows) != len(groups):
        raise RuntimeError("baseline out of date: the engine's stage groups changed")
    for expr, (name, lb, ub) in zip(rows, groups, strict=True):
        if expr.shape[0] != np.size(lb):
            raise RuntimeError(f"baseline out of date: size of group '{name}'")
        _subject_to(opti, expr, np.asarray(lb, float), np.asarray(ub, float))


def _add_normal_sums(opti: ca.Opti, tr: Any, normal: list[ca.MX]) -> None:
    """The scenario's sums of normal forces or impulses (sec. 4.1), step by step; ``normal``
    holds each step's normal components (scaled by m g), one per contact."""
    for _, sel, eps in tr.normal_sums():
        lb, ub = np.array([eps]), np.array([np.inf])
        for fn in normal:
            _subject_to(opti, sum((fn[i] for i in sel), ca.MX(0)), lb, ub)


def opti_problem(tr: Any) -> ca.Opti:
    """The penalty transcription's NLP in Opti, time step by time step (bounds of the
    variables not included)."""
    s = tr.system
    nx, nu, N, na, nc = s.nx, tr.layout.nu, tr.N, s.n_accel, tr.nc
    opti = ca.Opti()
    P = opti.parameter(len(PARAM_NAMES))
    lift = tr.layout.lift_mid
    xs, xms, us = [], [], []
    for _ in range(N):  # declaration order = the engine's layout [x_k, (x̄_k), u_k, ...]
        xs.append(opti.variable(nx))
        xms.append(opti.variable(nx) if lift else None)
        us.append(opti.variable(nu))
    xs.append(opti.variable(nx))
    groups = [(n, np.full(k, lb), np.full(k, ub)) for n, k, lb, ub in tr.stage_group_sizes()]
    for k in range(N):
        _add_step(opti, tr.stage_rows(xs[k], xs[k + 1], xms[k], us[k], P), groups)
    _add_normal_sums(opti, tr, [u[na : na + nc] for u in us])
    # the engine's cost terms, on the Opti variables (they are stored on ``tr``, so the
    # engine's report of cost terms then refers to these variables)
    opti.minimize(tr.build_cost(ca.horzcat(*xs), ca.horzcat(*us)))
    return opti


def opti_problem_ts(tr: Any) -> ca.Opti:
    """The time-stepping transcription's NLP in Opti, time step by time step: variables
    x_0, then (x_{k+1}, c_{k+1}) per step (the engine's layout), the rows of
    ``tr.stage_rows`` on MX with the bounds of ``tr.stage_groups``, the normal-impulse sums
    and the engine's cost terms (bounds of the variables not included)."""
    s = tr.system
    nx, ncv, N = s.nx, tr.layout.ncv, tr.N
    opti = ca.Opti()
    xs, cs = [opti.variable(nx)], []
    for _ in range(N):  # declaration order = the engine's layout
        xs.append(opti.variable(nx))
        cs.append(opti.variable(ncv))
    P = opti.parameter(len(tr.param_names()))  # (σ, ε)
    groups = tr.stage_groups()
    for k in range(N):
        _add_step(opti, tr.stage_rows(xs[k], xs[k + 1], cs[k], P), groups)
    _add_normal_sums(opti, tr, [c[tr.sl["lam_N"]] for c in cs])
    opti.minimize(tr.build_cost(ca.horzcat(*xs), ca.horzcat(*cs), P))
    return opti


class BaselineUnavailable(RuntimeError):
    """No baseline for this problem: a transcription the baseline does not know."""


class BaselinePlanner(Planner):
    """A ``Planner`` whose NLP is the Opti formulation (see the module docstring)."""

    # The engine asks ``nlpsol`` to expand its whole NLP to SX; the newcomer's MX problem
    # stays MX, everything else as the engine passes it.
    expand_nlp = False

    def __init__(self, scenario: Any, screened: Any = ()):
        # the engine's problem: bounds, guess, stages, groups (and screened contacts)
        super().__init__(scenario, screened)
        kind = type(self.tr).__name__
        if kind not in ("PenaltyTranscription", "TimeSteppingTranscription"):
            raise BaselineUnavailable(f"no baseline for the transcription {kind}")
        self.engine_nlp = self.nlp
        self.engine_build_time = self.build_time
        t0 = time.perf_counter()
        self.opti = (opti_problem if kind == "PenaltyTranscription" else opti_problem_ts)(self.tr)
        o = self.opti
        self.nlp = {"x": o.x, "p": o.p, "f": o.f, "g": o.g}
        self.baseline_lbg = np.array(o.value(o.lbg)).ravel()
        self.baseline_ubg = np.array(o.value(o.ubg)).ravel()
        self.build_time = time.perf_counter() - t0
        if self.baseline_lbg.size != self.m:
            raise RuntimeError(f"baseline has {self.baseline_lbg.size} rows, engine {self.m}")

    def derivative_functions(self, defer_compile: bool = False) -> dict[str, Any]:
        """CasADi generates the derivatives of the Opti problem in the first IPOPT instance
        (the later ones reuse them, as the engine's do), whatever ``solver.derivatives``.
        ``solver.hessian_regularization`` "carry" (or "carry_warm") is IPOPT's regularisation
        policy, so the baseline's problem gets the same free variable (``with_free_variable``).
        Nothing is compiled, so nothing is deferred (``defer_compile``).

        Where the scenario's solve takes the cone rows' absolute curvature on this grid
        (``solver.cone_curvature`` / ``fine_cone_curvature`` "absolute": a change of the
        algorithm's steps, not of the NLP), the baseline takes it too: CasADi's Hessian of
        the Opti problem, generated as nlpsol would (the oracle's factory), plus the
        engine's ``pair_curvature_correction``. The correction is evaluated the engine's way
        (its stage function mapped), which keeps the baseline's Hessian cheaper than a
        newcomer's own version would be, so the measured ratio stays conservative."""
        out: dict[str, Any] = {}
        if self.scenario.solver.cone_curvature_on(self.tr.N) == "absolute":
            out["hess_lag"] = self.absolute_hessian()
        if self.n_aux:
            nlp, out = with_free_variable(self.nlp, out)
            out["nlp"] = nlp
        return out

    def absolute_hessian(self) -> ca.Function:
        """nlpsol's ``hess_lag`` with the cone rows' absolute curvature: CasADi's exact
        Hessian of the Opti problem plus the engine's correction (same variable layout, the
        stage rows first in the same order: ``equivalence``)."""
        x, p, f, g = self.nlp["x"], self.nlp["p"], self.nlp["f"], self.nlp["g"]
        oracle = ca.Function("nlp", [x, p], [f, g], ["x", "p"], ["f", "g"])
        exact = oracle.factory(
            "nlp_hess_l",
            ["x", "p", "lam:f", "lam:g"],
            ["triu:hess:gamma:x:x"],
            {"gamma": ["f", "g"]},
        )
        correction = pair_curvature_correction(self.tr.stage_map, self.engine_nlp)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", g.shape[0])
        return ca.Function(
            "nlp_hess_l",
            [x, p, lam_f, lam_g],
            [exact(x, p, lam_f, lam_g) + correction(x, p, lam_g)],
            ["x", "p", "lam_f", "lam_g"],
            ["triu_hess_gamma_x_x"],
        )


def equivalence(bp: BaselinePlanner, seed: int = 0) -> dict[str, float]:
    """Engine and baseline NLPs at the engine's initial guess and at a perturbed point:
    objective, largest violation (constraints with each side's bounds, and variable
    bounds), largest |g| difference."""
    tr = bp.tr
    p0 = tr.stage_params()[0][1]
    v0 = tr.initial_guess(p0)
    v1 = v0 + 0.01 * np.random.default_rng(seed).standard_normal(v0.size)
    e, b = bp.engine_nlp, bp.nlp
    eng = ca.Function("engine_fg", [e["x"], e["p"]], [e["f"], e["g"]])
    base = ca.Function("baseline_fg", [b["x"], b["p"]], [b["f"], b["g"]])
    out: dict[str, float] = {
        "bounds_max_abs_diff": max(_diff(bp.baseline_lbg, tr.lbg), _diff(bp.baseline_ubg, tr.ubg))
    }

    def viol(g: np.ndarray, lb: np.ndarray, ub: np.ndarray, v: np.ndarray) -> float:
        return max(
            float(np.max(np.maximum(lb - g, g - ub), initial=0.0)),
            float(np.max(np.maximum(tr.lbx - v, v - tr.ubx), initial=0.0)),
            0.0,
        )

    for tag, v in (("guess", v0), ("perturbed", v1)):
        fe, ge = (np.array(a).ravel() for a in eng(v, p0))
        fb, gb = (np.array(a).ravel() for a in base(v, p0))
        out[f"{tag}_f_engine"] = float(fe[0])
        out[f"{tag}_f_baseline"] = float(fb[0])
        out[f"{tag}_violation_engine"] = viol(ge, tr.lbg, tr.ubg, v)
        out[f"{tag}_violation_baseline"] = viol(gb, bp.baseline_lbg, bp.baseline_ubg, v)
        out[f"{tag}_g_max_abs_diff"] = float(np.max(np.abs(gb - ge), initial=0.0))
    return out


def _diff(a: np.ndarray, b: np.ndarray) -> float:
    """Largest |a - b|, with equal infinities counting as equal."""
    with np.errstate(invalid="ignore"):
        d = np.where(a == b, 0.0, np.abs(a - b))
    return float(np.max(d, initial=0.0))
