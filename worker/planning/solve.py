"""Solve a scenario: build the NLP, run the homotopy with IPOPT, decode, report, check."""

from __future__ import annotations

import atexit
import contextlib
import functools
import importlib.metadata
import logging
import math
import multiprocessing
import os
import platform
import queue
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Collection, Iterator
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from worker.planning import env
from worker.planning.allocator import retained_heap
from worker.planning.blas import use_native_blas
from worker.planning.checks import check_result
from worker.planning.derivatives import stage_derivatives
from worker.planning.guess import settle
from worker.planning.result import (
    ConstraintGroup,
    GuessOutcome,
    HomotopyStage,
    IterationInfo,
    PlanResult,
    SolveReport,
    Trajectory,
)
from worker.planning.scenario import PENALTY_FORCE_LIMIT, Scenario
from worker.planning.system import System
from worker.planning.transcription import make_transcription

OnIteration = Callable[[IterationInfo, Trajectory | None], bool | None]
EVAL_STATS = ("nlp_f", "nlp_g", "nlp_grad", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l")
# nlpsol's options for the derivative functions, and their names inside an instance
DERIVATIVES = {"grad_f": "nlp_grad_f", "jac_g": "nlp_jac_g", "hess_lag": "nlp_hess_l"}
# a coarse grid with finer grids to prepare compiles its own stage functions beside its first
# stage only below this size (instructions of a stage's Jacobian and Hessian): above it the
# compile (A.2: ~44 000, 9-20 s of gcc) would delay the finer grids' preparation, below it
# (A.1, A.1-lift, B.1: 3 200-5 200, ~1 s) it is done in time and repays itself
COMPILE_FIRST_MAX = 20_000
# IPOPT statuses of a call that stopped before its first iteration (CasADi's iteration count
# is then not set), and of one that no later stage can end otherwise: IPOPT rejected its
# options (e.g. a linear solver whose library does not load), ran out of memory, or an
# exception ended its call (in an evaluation; CasADi's own check for Ctrl-C), which leaves no
# point to go on from, so the homotopy stops there. A stage's own problem (its bounds, its
# degrees of freedom) is not among them: a later stage has other bounds.
NOT_STARTED = frozenset(
    {"Invalid_Option", "Invalid_Problem_Definition", "Not_Enough_Degrees_Of_Freedom"}
)
PATIENT_MU_INIT = 1e-6  # IPOPT's mu_init when a failed warm relaxation stage runs again
# the failures that run again so: IPOPT lost its way (not a budget of iterations or time)
PATIENT_STATUSES = frozenset(
    {"Infeasible_Problem_Detected", "Restoration_Failed", "Error_In_Step_Computation"}
)
# a time-stepping relaxation's cold first stage that failed runs once more from the same
# guess with IPOPT's adaptive barrier capped here (it had climbed to mu ~ 2e4 and the stage
# spent its iterations in restoration: a capsule tipping off a ledge)
CAPPED_MU_MAX = 1.0
# a warm relaxation stage that failed (and whose other reruns did not help) is approached
# again from the latest good stage through this many geometric midpoints of sigma at most
MAX_SIGMA_BISECTIONS = 2
ABORTING = frozenset({"Invalid_Option", "Insufficient_Memory", "NonIpopt_Exception_Thrown"})
log = logging.getLogger(__name__)

# set by SIGINT while ``solve_scenario`` runs in the main thread (``_interruptible``): every
# stage stops at its next iteration, and solve_scenario then raises KeyboardInterrupt
_INTERRUPT = threading.Event()


@contextlib.contextmanager
def _interruptible() -> Iterator[None]:
    """While the body runs, Ctrl-C (SIGINT) stops the solve cleanly instead of raising
    inside IPOPT's call, where CasADi turns the KeyboardInterrupt into a failed stage and
    the homotopy went on from its broken point; KeyboardInterrupt is raised when the solve
    has stopped. Only where SIGINT would raise KeyboardInterrupt anyway (Python's default
    handler, in the main thread): a service worker's own handling is left alone."""
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield
        return
    _INTERRUPT.clear()
    previous = signal.signal(signal.SIGINT, lambda *_: _INTERRUPT.set())
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if _INTERRUPT.is_set():
        _INTERRUPT.clear()
        raise KeyboardInterrupt("the solve was interrupted (SIGINT) and stopped")


def ipopt_error(options: dict[str, Any]) -> str:
    """IPOPT's own words for what it rejects in ``options`` (IPOPT's names), e.g. a linear
    solver whose library does not load: a one-variable NLP with the same options, IPOPT's
    error messages written to a file (at print level 0 IPOPT prints none)."""
    x = ca.SX.sym("x")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "ipopt.txt"
        opts = {**options, "print_level": 0, "sb": "yes"}
        opts.update(output_file=str(path), file_print_level=1)
        try:
            probe = ca.nlpsol(
                "probe", "ipopt", {"x": x, "f": x**2}, {"ipopt": opts, "print_time": False}
            )
            probe(x0=1.0)
        except RuntimeError as exc:  # CasADi's own check (e.g. an unknown name)
            return str(exc).strip().splitlines()[-1]
        lines = [ln.strip() for ln in path.read_text().splitlines()] if path.exists() else []
    said = [ln.removeprefix("Exception message:").strip() for ln in lines if "message:" in ln]
    return "; ".join(said or [ln for ln in lines if ln]) or "IPOPT gave no reason"


def work_ahead_enabled() -> bool:
    """Whether ``beside_stages`` may use a thread: ``ECPLAN_WORK_AHEAD`` is not 0, this
    CasADi's symbolics are thread-safe (``CASADI_WITH_THREADSAFE_SYMBOLICS``; the PyPI
    wheel's are) and the process may run on two cores or more (on one core the thread would
    only take turns with IPOPT)."""
    if not env.flag("ECPLAN_WORK_AHEAD", True):
        return False
    if "CASADI_WITH_THREADSAFE_SYMBOLICS" not in ca.CasadiMeta.compiler_flags():
        return False
    return usable_cores() >= 2


def usable_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


@contextlib.contextmanager
def beside_stages(
    jobs: list[Callable[[], None]], skip: threading.Event | None = None
) -> Iterator[Callable[[], None]]:
    """Run ``jobs`` in a thread while the body (the coarsest grid's homotopy stages) runs;
    wait for them when it ends, or earlier when the body calls the ``wait`` it is given
    (before it constructs anything).

    CasADi releases the GIL inside its calls, so IPOPT and the jobs run on two cores. The
    window is deliberately narrow: beside the jobs only IPOPT runs, on instances built
    before, the iteration callback's numerical evaluations of functions built before, and
    numpy between the stages (the caller builds everything they use first and calls
    ``wait`` before it builds a solver for a stage it adds). Never two constructions of
    CasADi functions at once: two ``nlpsol`` calls in two threads corrupted the heap
    (bench/HISTORY.md, fifteenth session). A job only prepares what later code would do anyway,
    so one that fails is logged and left to that code, which redoes it and meets the error
    itself.

    A stopped solve (``skip`` set) or a body that raised does not wait: jobs not started are
    dropped, and the one running (a CasADi construction cannot be interrupted) is left to
    finish while the stopped solve reports without constructing anything; the next
    ``Planner`` waits for it before it builds (``wait_for_work_ahead``), and so does the
    interpreter's exit."""
    if not jobs or not work_ahead_enabled():
        yield lambda: None
        return
    skip = skip if skip is not None else threading.Event()

    def run() -> None:
        for job in jobs:
            if skip.is_set():
                return
            try:
                job()
            except Exception:
                log.warning("work ahead failed; it is redone when needed", exc_info=True)

    thread = threading.Thread(target=run, name="ecplan-work-ahead", daemon=True)
    thread.start()
    try:
        yield thread.join
    except BaseException:
        skip.set()
        _leave_running(thread)
        raise
    if skip.is_set():
        _leave_running(thread)
    else:
        thread.join()


@contextlib.contextmanager
def _released(swapped: threading.Event, hooks: list[Callable[[Any], None]]) -> Iterator[None]:
    """On leaving a stage loop, however it ends: ``swapped`` set (the work ahead waiting
    for the compiled instances goes on) and the first-plan hooks not called yet given None."""
    try:
        yield
    finally:
        swapped.set()
        for hook in hooks:
            hook(None)
        hooks.clear()


_running: list[threading.Thread] = []  # work ahead of stopped solves, still constructing
_running_lock = threading.Lock()


def _leave_running(thread: threading.Thread) -> None:
    with _running_lock:
        _running.append(thread)


@atexit.register
def wait_for_work_ahead() -> None:
    """Wait for the work ahead that stopped solves left running: before anything else
    constructs CasADi functions (``Planner`` calls it first) and at the interpreter's exit."""
    me = threading.current_thread()  # the work ahead builds a planner itself (screening)
    with _running_lock:
        threads = [t for t in _running if t is not me]
        _running[:] = [t for t in _running if t is me]
    for thread in threads:
        thread.join()


class _IterationCallback(ca.Callback):
    """IPOPT iteration callback: progress to ``handler``; a True return stops the solve."""

    def __init__(
        self, nx: int, ng: int, handler: Callable[[np.ndarray, float], bool], n_aux: int = 0
    ):
        ca.Callback.__init__(self)
        # IPOPT's x ends with n_aux auxiliary variables (``with_free_variable``), not passed on
        self.n, self.nx, self.ng, self.handler = nx, nx + n_aux, ng, handler
        self.raised: BaseException | None = None  # what the handler raised, for the caller
        self.construct("ecplan_iteration", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        n = ca.nlpsol_out(i)
        if n == "f":
            return ca.Sparsity.scalar()
        if n in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if n in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    # CasADi's buffers directly (memoryviews): converting the DM x of a fine grid to numpy
    # element by element took ~0.5 ms a call, 0.2 s over an A.1 solve
    def has_eval_buffer(self) -> bool:
        return True

    def eval_buffer(self, arg: list[Any], res: list[Any]) -> int:
        x = np.frombuffer(arg[0], dtype=np.float64, count=self.n).copy()  # valid only now
        f = float(np.frombuffer(arg[1], dtype=np.float64, count=1)[0])
        try:
            stop = self.handler(x, f)
        except BaseException as exc:  # e.g. the user's on_iteration: stop IPOPT, raise it after
            self.raised = self.raised or exc
            stop = True
        np.frombuffer(res[0], dtype=np.float64, count=1)[0] = 1.0 if stop else 0.0
        return 0


def with_free_variable(
    nlp: dict[str, ca.MX], functions: dict[str, ca.Function]
) -> tuple[dict[str, ca.MX], dict[str, ca.Function]]:
    """The NLP with one more decision variable z, last, that neither its objective nor its
    rows depend on (``solver.hessian_regularization`` "carry", "carry_warm"), and nlpsol's
    derivative functions among ``functions`` extended by z's empty column (and row).
    Unbounded, z keeps the value 0 it starts from: its step solves (W + δ_w) dz = 0.

    With δ_w = 0 the KKT matrix then has a zero row and is singular, with δ_c > 0 too; with
    δ_w > 0 it is not. After three such iterations IPOPT's PDPerturbationHandler marks the
    Hessian "structurally degenerate" and from then on starts every iteration's inertia
    correction from δ_w,last / 3 instead of a factorisation with δ_w = 0, which on these
    problems fails in most iterations."""
    x, p = nlp["x"], nlp["p"]
    m = nlp["g"].shape[0]
    z = ca.MX.sym("z_free")
    xz = ca.vertcat(x, z)
    out = dict(functions)
    if "grad_f" in functions:
        f, gf = functions["grad_f"](x, p)
        out["grad_f"] = ca.Function(
            "nlp_grad_f", [xz, p], [f, ca.vertcat(gf, 0)], ["x", "p"], ["f", "grad_f_x"]
        )
    if "jac_g" in functions:
        g, J = functions["jac_g"](x, p)
        out["jac_g"] = ca.Function(
            "nlp_jac_g", [xz, p], [g, ca.horzcat(J, ca.MX(m, 1))], ["x", "p"], ["g", "jac_g_x"]
        )
    if "hess_lag" in functions:
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", m)
        H = functions["hess_lag"](x, p, lam_f, lam_g)
        out["hess_lag"] = ca.Function(
            "nlp_hess_l",
            [xz, p, lam_f, lam_g],
            [ca.diagcat(H, ca.MX(1, 1))],
            ["x", "p", "lam_f", "lam_g"],
            ["triu_hess_gamma_x_x"],
        )
    return {"x": xz, "p": p, "f": nlp["f"], "g": nlp["g"]}, out


@functools.cache
def _versions() -> tuple[tuple[str, str], ...]:
    """The versions a plan's bits depend on (read once a process: the package metadata is on
    disk)."""
    try:
        ecplan = importlib.metadata.version("ecplan")
    except importlib.metadata.PackageNotFoundError:  # a checkout that is not installed
        ecplan = "unknown"
    return (
        ("ecplan", ecplan),
        ("casadi", ca.__version__),
        ("numpy", np.__version__),
        ("python", platform.python_version()),
    )


def software(blas: str) -> dict[str, str]:
    """``SolveReport.software``: the versions a plan's bits depend on, the BLAS and its
    threads (``OPENBLAS_NUM_THREADS``: a threaded BLAS takes other paths)."""
    threads = os.environ.get("OPENBLAS_NUM_THREADS") or os.environ.get("OMP_NUM_THREADS") or "?"
    return {**dict(_versions()), "blas": blas, "blas_threads": threads}


class Planner:
    """One scenario's NLP, built once and solved over the homotopy stages."""

    #: ``nlpsol``'s ``expand``: the whole NLP as one SX graph (the benchmark's baseline: MX)
    expand_nlp = True

    def __init__(self, scenario: Scenario, screened: Collection[str] = ()):
        wait_for_work_ahead()  # no construction beside a stopped solve's work ahead
        #: the BLAS under MUMPS in this process (chosen before the first IPOPT instance)
        self.blas = use_native_blas()
        t0 = time.perf_counter()
        self.scenario = settle(scenario) if scenario.contact_model.type == "penalty" else scenario
        #: environment contacts left out of this NLP (``solver.screen_distance``)
        self.screened = frozenset(screened)
        self.system = System.of(self.scenario, self.screened)
        self.tr = make_transcription(self.system)
        self.nlp = self.tr.build()
        self.n = self.tr.n
        self.m = int(self.tr.lbg.size)
        #: variables IPOPT's NLP has beyond the transcription's (``with_free_variable``)
        self.n_aux = int(self.scenario.solver.hessian_regularization != "zero_first")
        # nlpsol options shared by every instance (and "nlp": the NLP they solve, if not self.nlp)
        self._derivatives: dict[str, Any] | None = None
        # finer grids' preparation, run beside this planner's homotopy stages
        self._work_ahead: list[Callable[[], None]] = []
        # the next coarser grid's planner (solver.refine_from_N), kept for further guesses
        self._coarse: Planner | None = None
        # this grid's planners without the contacts screened on a coarse plan, by that set
        self._screening: dict[frozenset[str], Planner] = {}
        # called with the first stage's plan by the planner that runs the first stage (handed
        # down with the work ahead), or with None if it ends without one
        self._first_plan_hooks: list[Callable[[Trajectory | None], None]] = []
        self.build_time = time.perf_counter() - t0

    # -- report helpers -------------------------------------------------------------------
    def constraint_groups(self, g: np.ndarray, v: np.ndarray) -> list[ConstraintGroup]:
        out = []
        for grp in self.tr.groups:
            gv = g[grp.rows]
            viol = np.maximum(np.maximum(grp.lb - gv, gv - grp.ub), 0.0)
            out.append(
                ConstraintGroup(
                    name=grp.name,
                    size=int(grp.rows.size),
                    max_violation=float(viol.max(initial=0.0)),
                )
            )
        bviol = np.maximum(np.maximum(self.tr.lbx - v, v - self.tr.ubx), 0.0)
        out.append(
            ConstraintGroup(
                name="variable_bounds", size=self.n, max_violation=float(bviol.max(initial=0.0))
            )
        )
        return out

    # -- solve ----------------------------------------------------------------------------
    def solver(
        self, callback: ca.Callback | None, mode: str = "cold", final: bool = True
    ) -> ca.Function:
        """IPOPT on the NLP.

        ``cold``: the first homotopy stage, adaptive barrier. ``warm``: later stages, started
        from the previous stage's primal-dual point with a small, monotone barrier parameter.
        ``refined``: the fine grid after a coarse solve (a good primal point without
        multipliers): small monotone barrier, no multiplier warm start. Stages before the
        final one (``final=False``) stop at ``solver.stage_tol`` (and ``solver.stage_max_iter``):
        they only warm-start."""
        ipopt = self.ipopt_options(mode, final)
        # The stage functions are SX, expanded and mapped; expanding the whole NLP to SX as
        # well makes its evaluation ~4x faster than the MX map (measured on A.1, N = 60).
        # no_nlp_grad: CasADi would build the Lagrangian's gradient for every instance (a
        # third of a second on B.1) only to report multipliers of the parameters, unused here
        opts: dict[str, Any] = {
            "ipopt": ipopt,
            "print_time": False,
            "expand": self.expand_nlp,
            "no_nlp_grad": True,
            "calc_lam_p": False,
        }
        if callback is not None:
            opts["iteration_callback"] = callback
        # The stages need IPOPT instances with different options, all on the same NLP: the
        # first one generates the gradient, Jacobian and Lagrangian Hessian (unless they are
        # built stage by stage, ``derivative_functions``) and the others reuse them
        # (generating them is most of an instance's cost: 7-10 s of 8-11 s on A.2).
        if self._derivatives is None:
            self._derivatives = self.derivative_functions()
        functions = dict(self._derivatives)
        # the NLP IPOPT solves, if not self.nlp (compiled stage functions, an auxiliary variable)
        nlp = functions.pop("nlp", self.nlp)
        opts.update(functions)
        solver = ca.nlpsol("ecplan", "ipopt", nlp, opts)
        for key, name in DERIVATIVES.items():
            self._derivatives.setdefault(key, solver.get_function(name))
        return solver

    def ipopt_options(self, mode: str = "cold", final: bool = True) -> dict[str, Any]:
        """IPOPT's options of a stage of kind ``mode`` (``solver``): ecplan's, the model's,
        then the scenario's own (``solver.ipopt``, then the stage kind's)."""
        s = self.scenario.solver
        ipopt: dict[str, Any] = {
            "tol": s.tol if final else max(s.tol, s.stage_tol),
            "acceptable_tol": s.acceptable_tol,
            "max_iter": s.max_iter if final or s.stage_max_iter is None else s.stage_max_iter,
            "linear_solver": s.linear_solver,
            "print_level": s.print_level,
            "mu_strategy": "adaptive",
            "mu_oracle": "quality-function",
            "nlp_scaling_method": "gradient-based",
            "sb": "yes",
        }
        if mode in ("warm", "patient"):
            ipopt.update(
                {
                    "warm_start_init_point": "yes",
                    "mu_strategy": "monotone",
                    "mu_init": 1e-4,
                    "warm_start_bound_push": 1e-6,
                    "warm_start_mult_bound_push": 1e-6,
                }
            )
        elif mode == "refined":
            mu_init = s.refine_mu_init or self.tr.refine_mu_init
            ipopt.update(
                {
                    "mu_strategy": "monotone",
                    "mu_init": mu_init,
                    "bound_push": 1e-6,
                    "bound_frac": 1e-6,
                }
            )
        ipopt.update(self.tr.ipopt_options())  # model-specific
        ipopt.update(s.ipopt)
        kind = {"patient": "warm", "capped": "cold"}.get(mode, mode)
        ipopt.update(s.stage_ipopt(kind, fine=bool(s.coarser_grids(self.tr.N))))
        if mode == "capped":  # a failed cold stage once more: the barrier kept <= CAPPED_MU_MAX
            ipopt["mu_max"] = min(float(ipopt.get("mu_max", CAPPED_MU_MAX)), CAPPED_MU_MAX)
        if mode == "patient":  # a failed warm stage once more: a barrier closer to 0
            ipopt["mu_init"] = min(float(ipopt.get("mu_init", PATIENT_MU_INIT)), PATIENT_MU_INIT)
        if s.max_wall_time_s:
            ipopt["max_wall_time"] = s.max_wall_time_s
        return ipopt

    def derivative_functions(self, defer_compile: bool = False) -> dict[str, Any]:
        """nlpsol's ``jac_g`` and ``hess_lag``, built stage by stage with
        ``solver.derivatives`` = "stages" or "compiled"; whatever is missing here (all of it
        with "nlp") the first IPOPT instance generates and the later ones reuse. Besides
        nlpsol options (``grad_f``, ``expand``) it may hold "nlp", the NLP IPOPT solves
        instead of ``self.nlp`` (rows from compiled code, a free auxiliary variable).
        ``defer_compile``: stage functions still to compile are interim ones (the quick
        compiler's, or CasADi's VM without one: ``quickly_compiled``), and
        "deferred" in the result says so, with their size (``stage_derivatives``)."""
        sv = self.scenario.solver
        out: dict[str, Any] = {}
        if sv.derivatives in ("stages", "compiled"):
            out = stage_derivatives(
                self.tr.stage_map,
                self.nlp,
                absolute_curvature=sv.cone_curvature_on(self.tr.N) == "absolute",
                compile_stages=sv.derivatives == "compiled",
                defer_compile=defer_compile,
            )
        deferred = out.pop("deferred", 0)
        if "nlp" in out:
            out["expand"] = False  # its rows call compiled code
        if self.n_aux:
            nlp = out.pop("nlp", self.nlp)
            nlp, functions = with_free_variable(nlp, out)
            out = {**functions, "nlp": nlp}
        if deferred:
            out["deferred"] = deferred
        return out

    def defer_compile(self) -> int:
        """Before the first stage, if nothing prepared this grid's derivatives: those with
        interim stage functions (tcc's build, else CasADi's VM) where their optimising
        compilation is still to be done (A.2's coarse grid: ~10-20 s of gcc, which would come
        before its first iteration). If so, the compilation then runs beside the first stage
        (``_run_stages``), and the later stages' instances get the compiled functions. The
        values are bit-identical, so is the path.
        Returns the size left to compile (instructions a stage), 0 if nothing is deferred."""
        if (
            self._derivatives is not None
            or self.scenario.solver.derivatives != "compiled"
            or not work_ahead_enabled()
        ):
            return 0
        self._derivatives = self.derivative_functions(defer_compile=True)
        return int(self._derivatives.pop("deferred", 0))

    def prepare_derivatives(self) -> None:
        """Generate the gradient, constraint Jacobian and Lagrangian Hessian now, by an IPOPT
        instance that is thrown away (generating them is most of the first instance's cost:
        2-3 s on A.1's fine grid, ~25 s on A.2's); every instance of ``solve`` reuses them.
        They do not depend on the instance's options: the numbers are the same either way."""
        if self._derivatives is None or not DERIVATIVES.keys() <= self._derivatives.keys():
            self.solver(None)

    def initial_guess(self, params: np.ndarray, guess: int = 0) -> np.ndarray:
        """The transcription's initial guess (guess 0), or guess k of ``solver.guesses``: it
        multiplied elementwise by 1 + guess_perturbation N(0, 1), seeded with k."""
        v = self.tr.initial_guess(params)
        if guess == 0:
            return v
        eps = self.scenario.solver.guess_perturbation
        return v * (1.0 + eps * np.random.default_rng(guess).standard_normal(v.size))

    def solve(
        self,
        on_iteration: OnIteration | None = None,
        stage_offset: int = 0,
        guess: int | None = None,
        processes: int = 1,
    ) -> PlanResult:
        """Run the homotopy stages; with ``solver.refine_from_N``, first on the coarse grid.
        From every guess of ``solver.guesses`` in turn (``best_guess`` picks the plan), or
        from ``guess`` alone. ``processes`` > 1: that many guesses at a time, each in a
        process of its own (``_GuessProcesses``; not from a daemonic process, e.g. a service
        worker, which cannot have children: there in turn).

        Freed memory stays in the process meanwhile (``allocator``: MUMPS's workspace is
        not faulted in afresh for every factorisation)."""
        with retained_heap():
            if guess is not None or self.scenario.solver.guesses == 1:
                return self._solve(on_iteration, stage_offset, guess or 0)
            return self._solve_guesses(on_iteration, stage_offset, processes)

    def _solve_guesses(
        self, on_iteration: OnIteration | None, stage_offset: int, processes: int = 1
    ) -> PlanResult:
        """The homotopy from each of ``solver.guesses`` guesses; the best plan, with every
        guess's outcome in its report. A stop request (cancel, time limit) ends the loop: the
        best plan among the guesses before it that converged with every check passing, or,
        if there is none, the stopped solve (its status says so). With ``processes`` > 1 the
        guesses run that many at a time; a stop then stops every guess running."""
        t_start = time.perf_counter()
        runs: list[tuple[int, PlanResult, float]] = []  # (guess, result, wall)
        if processes > 1 and not multiprocessing.current_process().daemon:
            runs = _GuessProcesses(self.scenario, processes, stage_offset).run(on_iteration)
        else:
            for k in range(self.scenario.solver.guesses):
                t0 = time.perf_counter()
                res = self._solve(on_iteration, stage_offset, k)
                runs.append((k, res, time.perf_counter() - t0))
                if res.report.status == "User_Requested_Stop":
                    break
        results = [res for _, res, _ in runs]
        outcomes = [
            GuessOutcome(
                index=k,
                success=res.report.success,
                status=res.report.status,
                checks_passed=res.checks.passed,
                objective=res.report.objective,
                max_constraint_violation=res.report.max_constraint_violation,
                iterations=res.report.iterations,
                wall_time_s=wall,
                time_in_function_evaluations_s=res.report.time_in_function_evaluations_s,
            )
            for k, res, wall in runs
        ]
        stops = [o.index for o in outcomes if o.status == "User_Requested_Stop"]
        n_ok = sum(o.accepted for o in outcomes)
        best = stops[-1] if stops and not n_ok else best_guess(outcomes)
        res = results[best]
        during = " and ".join(str(k) for k in stops)
        asked, n = self.scenario.solver.guesses, len(outcomes)
        solved = f"{n}" if n == asked else f"the {n} solved of {asked} (numbered from 0)"
        message = (
            f"{res.report.message}; guess {best} of {solved} "
            f"({n_ok} converged with every check passing"
            + (f"; stopped during guess {during})" if stops else ")")
        )
        report = res.report.model_copy(
            update={
                "guesses": outcomes,
                "chosen_guess": best,
                "message": message,
                "wall_time_s": time.perf_counter() - t_start + self.build_time,
            }
        )
        return res.model_copy(update={"report": report})

    def coarse_planner(self) -> Planner | None:
        """The planner of the next coarser grid (``solver.refine_from_N``), built on first use
        and kept; None without one. Its scenario is this one on that grid, solved to the
        stage tolerance throughout (its plan only warm-starts this grid), with the grids
        coarser still as its own refinement."""
        grids = self.scenario.solver.coarser_grids(self.tr.N)
        if not grids:
            return None
        if self._coarse is None:
            sv = self.scenario.solver
            coarse_sc = self.scenario.model_copy(
                update={
                    "horizon": self.scenario.horizon.model_copy(update={"N": grids[-1]}),
                    "solver": sv.model_copy(
                        update={
                            "refine_from_N": grids[:-1] or None,
                            "tol": max(sv.tol, sv.stage_tol),
                            # screening needs a grid coarser still
                            "screen_distance": sv.screen_distance if grids[:-1] else None,
                        }
                    ),
                }
            )
            self._coarse = type(self)(coarse_sc)
        return self._coarse

    def _solve(self, on_iteration: OnIteration | None, stage_offset: int, guess: int) -> PlanResult:
        t_start = time.perf_counter()
        stages = self.tr.stage_params()
        prior: list[HomotopyStage] = []
        totals = {"iterations": 0, "t_eval": 0.0, "t_ipopt": 0.0}
        v = None
        runner, built = self, self.build_time  # the planner of this grid's stages, its builds
        modes = ["cold"] + ["warm"] * (len(stages) - 1)
        coarse_planner = self.coarse_planner()  # the next coarser grid's, if there is one
        if coarse_planner is not None:
            # this grid's derivatives (and those of the finer grids above) are generated on
            # the other core while the coarsest grid's homotopy stages solve
            ahead = self.prepare_derivatives
            if self.scenario.solver.screen_distance is not None:
                ahead = self._screen_ahead()
            coarse_planner._work_ahead = [ahead, *self._work_ahead]
            coarse_planner._first_plan_hooks = [*self._first_plan_hooks]
            self._work_ahead, self._first_plan_hooks = [], []
            coarse = coarse_planner.solve(on_iteration, stage_offset, guess)
            r = coarse.report
            prior = [
                st.model_copy(update={"name": f"coarse_N{coarse_planner.tr.N}/{st.name}"})
                for st in r.stages
            ]
            totals = {
                "iterations": r.iterations,
                "t_eval": r.time_in_function_evaluations_s,
                "t_ipopt": r.time_in_function_evaluations_s + r.time_in_solver_s,
            }
            if r.status == "User_Requested_Stop" or r.status in ABORTING:
                return coarse  # stopped, or IPOPT could not solve at all: no finer grid
            # e.g. the polishing stage needs a solved σ stage on the fine grid first
            k_min = self.tr.min_refine_stages
            k = min(max(self.scenario.solver.refine_stages, k_min), len(stages))
            final = stages[-1][1]  # the coarse plan's parameters
            stages = stages[-k:]
            modes = ["refined"] + ["warm"] * (k - 1)
            stage_offset += len(prior)
            fine = self.screening_planner(coarse.trajectory)
            v = fine.tr.resample(coarse.trajectory, final)  # grid refinement
            v = fine.tr.transfer(v, final, stages[0][1])
            if fine is not self:  # its build is the fine grid's too
                runner, built = fine, self.build_time + fine.build_time
        return runner._run_stages(
            on_iteration,
            stage_offset,
            guess,
            stages,
            modes,
            v,
            prior,
            totals,
            t_start - self.build_time,
            built,
        )

    def screen(self, coarse: Trajectory) -> frozenset[str]:
        """The environment contacts to screen out of this grid's NLP given a coarser grid's
        plan (``solver.screen_distance``): those whose gap exceeds the distance at every
        knot, except the contacts of a scenario constraint (sec. 4.1's impulse sums)."""
        return self._screened_by({c.name: min(c.gap) for c in coarse.contacts})

    def screen_guess(self) -> frozenset[str]:
        """``screen``'s rule on the initial guess's motion (its gaps at this grid's knots):
        the contacts a first plan is expected to screen, known before any stage runs (none
        without ``solver.screen_distance``, which only the time-stepping model has)."""
        if self.scenario.solver.screen_distance is None:
            return frozenset()
        return self._screened_by({k: float(np.min(g)) for k, g in self.tr.guess_gaps().items()})

    def _screened_by(self, min_gap: dict[str, float]) -> frozenset[str]:
        d = self.scenario.solver.screen_distance
        if d is None:
            return frozenset()
        kept: set[str] = set()
        for con in self.scenario.constraints:
            kept.update(self.scenario.resolve_contacts(con.contacts))
        environment = {c.name for c in self.system.all_contacts if c.kind == "environment"}
        return frozenset(
            name
            for name, gap in min_gap.items()
            if name in environment and name not in kept and gap > d
        )

    def _screen_ahead(self) -> Callable[[], None]:
        """Work ahead with contact screening, on the other core while the coarse stages go
        on: first the planner for the contacts the initial guess's motion screens
        (``screen_guess``) is built and its derivatives prepared (this planner's, if none is
        screened); then, once the first grid's first stage has a plan, the planner for the
        contacts that plan screens, if they differ. The coarse plan moves little after its
        first stage; a prepared planner is used only if the final coarse plan screens its
        contacts too (``screening_planner``). On A.2 the guess and the first plan screen the
        same seven contacts, and the fine grid's compile, which began after the first stage,
        no longer delays the fine grid's start (by ~3.5 s, thirty-third session)."""
        first = threading.Event()
        plan: dict[str, Trajectory | None] = {}

        def hook(traj: Trajectory | None) -> None:
            plan["first"] = traj
            first.set()

        self._first_plan_hooks.append(hook)

        def job() -> None:
            expected = self.screen_guess()  # here, not before the first stage: ~0.2 s on A.2
            self._screened_planner(expected).prepare_derivatives()
            first.wait()  # set after the first stage, or when the stages end without one
            traj = plan.get("first")
            if traj is None:
                return
            screened = self.screen(traj)
            if screened != expected:
                self._screened_planner(screened).prepare_derivatives()

        return job

    def screening_planner(self, coarse: Trajectory) -> Planner:
        """This planner, or one on the same grid without the contacts ``screen`` picks on the
        coarse plan: of the planners whose derivatives are prepared (``_screen_ahead``), the
        one that screens most of those contacts and no others; without one, a planner for
        exactly those (built on first use and kept for further guesses)."""
        screened = self.screen(coarse)
        options = {self.screened: self, **self._screening}
        ready = [k for k, p in options.items() if k <= screened and p._derivatives is not None]
        if ready:
            return options[max(ready, key=len)]
        return self._screened_planner(screened)

    def _screened_planner(self, screened: frozenset[str]) -> Planner:
        """This grid's planner without the contacts ``screened``: this one if it screens
        exactly those, else one built on first use and kept (for further guesses)."""
        if screened == self.screened:
            return self
        if screened not in self._screening:
            planner = type(self)(self.scenario, screened)
            log.info(
                "grid N = %d: %d contacts screened out (%s): %d variables instead of %d",
                self.tr.N,
                len(screened),
                ", ".join(sorted(screened)),
                planner.n,
                self.n,
            )
            self._screening[screened] = planner
        return self._screening[screened]

    def _run_stages(
        self,
        on_iteration: OnIteration | None,
        stage_offset: int,
        guess: int,
        stages: list[tuple[str, np.ndarray]],
        modes: list[str],
        v: np.ndarray | None,
        prior: list[HomotopyStage],
        totals: dict[str, float],
        t_start: float,
        build_time: float,
    ) -> PlanResult:
        """The homotopy ``stages`` on this planner's NLP from v (None: the initial guess),
        after the coarse grids' ``prior`` stages (their ``totals``); ``t_start``: when the
        solve began, this grid's NLP builds (``build_time``) included."""
        lam_g = lam_x = None
        state = {"stage": 0, "iter": 0, "stop": False, "name": stages[0][0]}
        stopping = threading.Event()
        lbg, ubg = self.tr.lbg, self.tr.ubg
        every = self.scenario.solver.iterate_every

        def handler(x: np.ndarray, f: float) -> bool:
            it = state["iter"]
            state["iter"] += 1
            if _INTERRUPT.is_set():
                state["stop"] = True
                stopping.set()
                return True
            if on_iteration is None:
                return False
            params = stages[state["stage"]][1]
            live = self._live_stats()
            if "inf_pr" in live:
                inf_pr = live["inf_pr"]
            else:
                g = np.array(self._g_fun(x, params)).ravel()
                inf_pr = float(max(np.max(lbg - g, initial=0.0), np.max(g - ubg, initial=0.0)))
            info = IterationInfo(
                iteration=it,
                objective=f,
                inf_pr=inf_pr,
                inf_du=live.get("inf_du", math.nan),
                mu=live.get("mu", math.nan),
                stage=stage_offset + state["stage"],
                stage_name=state["name"],
                guess=guess,
            )
            snapshot = self.tr.decode(x, params) if it % every == 0 else None
            stop = bool(on_iteration(info, snapshot))
            state["stop"] = state["stop"] or stop
            if state["stop"]:
                stopping.set()  # no further work ahead for grids that will not be solved
            return state["stop"]

        self._g_fun = ca.Function("g_eval", [self.nlp["x"], self.nlp["p"]], [self.nlp["g"]])
        # always: besides on_iteration it is what stops IPOPT on Ctrl-C (``_interruptible``)
        callback = _IterationCallback(self.n, self.m, handler, self.n_aux)
        keys = [(m, i == len(modes) - 1) for i, m in enumerate(modes)]
        # derivatives not prepared (a cold start, or a fine grid that no work ahead prepared,
        # e.g. a screened one built after the coarse solve): the first stage may run on the
        # interim functions (tcc's build or the VM's) while the compiler works
        deferred = self.defer_compile()  # its size, 0 if nothing is left to compile
        if self._work_ahead and deferred >= COMPILE_FIRST_MAX:
            # finer grids to prepare beside these stages and a long compile of this grid's
            # own: the finer grids come first on the other core, and this grid keeps its
            # interim functions (bit-identical values). Its compile would delay them until
            # after its first stage: on A.2 (cold) the coarse grid's gcc took 20 s of a slow
            # machine and the fine grid's derivatives 17 s more, against ~16 s of coarse
            # stages, so the fine grid waited 21-24 s; the VM's evaluations cost its coarse
            # stages 8-10 s more instead (bench/HISTORY.md, twenty-fifth session), tcc's build
            # about half of that (twenty-sixth session)
            deferred = 0
        first = keys[:1] if deferred else keys  # the others once compiled (``swap``)
        solvers = {key: self.solver(callback, *key) for key in dict.fromkeys(first)}
        if v is None:
            v = self.initial_guess(stages[0][1], guess)
        # everything the iteration callback and the report evaluate exists before any work
        # ahead starts (after a stop the report is made while that work may still run)
        _ = self.tr.diagnostics_map
        cost_fun = ca.Function(
            "cost_terms", [self.nlp["x"], self.nlp["p"]], list(self.tr.cost_terms.values())
        )
        work_ahead, self._work_ahead = self._work_ahead, []
        hooks, self._first_plan_hooks = self._first_plan_hooks, []
        compiled_ready, swapped = threading.Event(), threading.Event()
        ready: dict[str, Any] = {}  # the compiled derivatives, once the work ahead has them
        if deferred:

            def compile_stage_functions() -> None:
                try:
                    ready["derivatives"] = self.derivative_functions()
                finally:
                    compiled_ready.set()

            # then nothing more is constructed beside the stages until swap() has built the
            # other instances (never two constructions at once)
            work_ahead = [compile_stage_functions, swapped.wait, *work_ahead]

        def swap() -> None:
            """After the first stage: the compiled functions (once the work ahead has them;
            if it failed, the interim ones stay) for the other stages' instances."""
            if not deferred or swapped.is_set():
                return
            compiled_ready.wait()
            if "derivatives" in ready:
                self._derivatives = ready["derivatives"]
            for key in dict.fromkeys(keys):
                if key not in solvers:
                    solvers[key] = self.solver(callback, *key)
            swapped.set()

        reg = self.scenario.solver.hessian_regularization
        aborted = ""  # IPOPT's reason, if a stage could not solve at all (ABORTING)
        stage_reports: list[HomotopyStage] = []
        sol = None
        status, success = "Not_Run", False
        # the stage to run instead of the rest of the homotopy when one fails
        rescue = self.tr.rescue_stage()
        last_good = None  # (v, lam_g, lam_x) of the latest stage that succeeded
        retried = -1  # the index of the final stage's second run, if it had one
        patient = -1  # the index of a failed relaxation stage's second run (PATIENT_MU_INIT)
        restarted = False  # the relaxation run again from its first stage's point, patiently
        first_good = None  # (v, lam_g, lam_x) of the first stage, if it succeeded
        good_sigma = None  # the parameters of the latest stage that succeeded
        patient_starts: list[Any] = []  # the points patient reruns started from
        capped = -1  # the index of a failed cold stage's second run (CAPPED_MU_MAX)
        bisections = 0  # sigma midpoints inserted so far
        start = None  # the first stage's starting point
        planned = (list(stages), list(keys))  # the stages as first planned
        # the start of the stage just run, if it was the fine grid's first with the resampled
        # plan's clear pairs fixed (relaxation.fix_resampled_ratio), to run it again with
        # every pair relaxed if it fails; and the index of that second run
        fixed_start: np.ndarray | None = None
        relaxed = -1
        i, prev = 0, None
        # the finer grids' derivatives are generated beside these stages (their IPOPT calls
        # on the instances above and numpy between them); joined when the loop ends, or
        # before a solver is built for a stage the loop adds
        # leaving the loop, however: the work ahead goes on after swap() (or ends, if
        # stopped), and first-plan hooks not called get None, so no job waits for ever
        with beside_stages(work_ahead, stopping) as wait_for_work, _released(swapped, hooks):
            while i < len(stages):
                name, params = stages[i]
                # a rerun's suffix, in the live progress as in the report
                rerun = {retried: "/again", relaxed: "/relaxed"}.get(i, "")
                rerun = rerun or ("/patient" if keys[i][0] == "patient" else "")
                rerun = rerun or ("/capped" if keys[i][0] == "capped" else "")
                state.update(stage=i, name=name + rerun, iter=0)
                t0 = time.perf_counter()
                if prev is not None:
                    v = self.tr.transfer(v, stages[prev][1], params)
                solved = prev is not None and success  # v solves the previous stage
                resampled = prev is None and keys[i][0] == "refined"  # a coarser grid's plan
                lbx_i, ubx_i = self.tr.stage_bounds(name, params, v, solved, resampled)
                fixed_start = v.copy() if resampled and np.any(ubx_i < self.tr.ubx) else None
                v = np.clip(v, lbx_i, ubx_i)
                if start is None:
                    start = v.copy()
                args = {"x0": v, "p": params, "lbx": lbx_i, "ubx": ubx_i, "lbg": lbg, "ubg": ubg}
                if lam_g is not None:
                    args.update(lam_g0=self.tr.stage_multipliers(name, lam_g), lam_x0=lam_x)
                if self.n_aux:  # the free auxiliary variable: 0, unbounded
                    # except with "carry_warm" in the cold stage: fixed at 0, IPOPT leaves it
                    # out (a fixed variable is a parameter to it), so that stage keeps IPOPT's
                    # own policy
                    fixed = reg == "carry_warm" and keys[i][0] == "cold"
                    bound = 0.0 if fixed else np.inf
                    aux = {"x0": 0.0, "lbx": -bound, "ubx": bound, "lam_x0": 0.0}
                    for key, val in aux.items():
                        if key in args:
                            args[key] = np.append(args[key], np.full(self.n_aux, val))
                solver = solvers[keys[i]]
                self._solver = solver
                sol = solver(**args)
                if callback.raised is not None:  # on_iteration raised: IPOPT stopped for it
                    raised, callback.raised = callback.raised, None
                    raise raised
                st = solver.stats()
                status = str(st.get("return_status", "unknown"))
                success = bool(st.get("success", False)) and status == "Solve_Succeeded"
                # CasADi's count is not set when IPOPT stops before its first iteration
                iters = 0 if status in NOT_STARTED else int(st.get("iter_count", state["iter"]))
                totals["iterations"] += iters
                totals["t_eval"] += sum(float(st.get(f"t_wall_{k}", 0.0)) for k in EVAL_STATS)
                totals["t_ipopt"] += float(st.get("t_wall_total", time.perf_counter() - t0))
                stage_reports.append(
                    HomotopyStage(
                        index=stage_offset + i,
                        name=name + rerun,
                        params=self.tr.reported_params(name, params),
                        iterations=iters,
                        status=status,
                        success=success,
                        objective=float(sol["f"]),
                        wall_time_s=time.perf_counter() - t0,
                    )
                )
                v = np.array(sol["x"]).ravel()[: self.n]
                lam_g = np.array(sol["lam_g"]).ravel()
                lam_x = np.array(sol["lam_x"]).ravel()[: self.n]
                prev, i = i, i + 1
                if state["stop"]:
                    status, success = "User_Requested_Stop", False
                    break
                if status in ABORTING:  # every later stage would end the same way
                    aborted = f"stage '{name}'"
                    if status == "Invalid_Option":  # IPOPT's reason, which it did not print
                        aborted += ": " + ipopt_error(self.ipopt_options(*keys[i - 1]))
                    break
                swap()  # after the first stage: the compiled instances for the others
                if hooks:  # the first stage's plan, e.g. for contact screening ahead
                    first_plan = self.tr.decode(v, params)
                    for hook in hooks:
                        hook(first_plan)
                    hooks.clear()
                if success:
                    last_good = (v, lam_g, lam_x)
                    good_sigma = params
                    if i == 1 or i - 1 == capped:
                        first_good = last_good
                    if i - 1 == patient:  # the rest of the relaxation from the smaller barrier
                        later = [("patient", f) if m == "warm" else (m, f) for m, f in keys[i:]]
                        keys = [*keys[:i], *later]
                elif fixed_start is not None and not self._users_budget(status, keys[i - 1]):
                    # the fine grid's first stage failed with the resampled plan's modes
                    # fixed (a mode change the fine grid moves): once more from the same
                    # start with every pair relaxed, as without fix_resampled_ratio (that
                    # run is not resampled, so it fixes nothing and is not rerun); not when
                    # the user's own budget stopped it
                    relaxed = i
                    v, lam_g, lam_x = fixed_start, None, None
                    stages, keys = _insert(stages, i, stages[i - 1]), _insert(keys, i, keys[i - 1])
                elif (
                    rescue is not None
                    and keys[i - 1][0] == "cold"
                    and capped < 0
                    and last_good is None
                    and start is not None
                    and not self._users_budget(status, keys[i - 1])
                    # else the rerun would be the same run (a barrier not adaptive, or
                    # already capped)
                    and self._capping_changes(keys[i - 1][1])
                ):
                    # the relaxation's cold first stage failed: once more from the same guess
                    # with the adaptive barrier capped at CAPPED_MU_MAX (rather than the
                    # polish from the failed point, which had no good stage to start from)
                    capped = i
                    v, lam_g, lam_x = start, None, None
                    prev = None  # nothing to transfer: the same stage's parameters
                    stages = _insert(stages, i, stages[i - 1])
                    keys = _insert(keys, i, ("capped", keys[i - 1][1]))
                elif (
                    status == "Solved_To_Acceptable_Level"
                    and i == len(stages)
                    and retried < 0
                    and (rescue is None or stages[-1] is rescue)
                ):
                    # the final stage (the rescue stage, if there is one) stopped at IPOPT's
                    # acceptable level: near a solution, its line search or restoration gave up.
                    # Once more from its own primal-dual point, with a fresh (small, monotone)
                    # barrier.
                    retried = i
                    stages, keys = [*stages, stages[-1]], [*keys, ("warm", True)]
                elif (
                    rescue is not None
                    and stages[i - 1] is not rescue
                    and keys[i - 1][0] == "warm"
                    and status in PATIENT_STATUSES
                    and last_good is not None
                ):
                    # a relaxation stage that failed from the last one's point: once more from
                    # there with the barrier started at PATIENT_MU_INIT instead of the warm
                    # stages' 1e-4. At a σ of 1e-4 that barrier is σ's size, and IPOPT left
                    # the warm start for a corner it could not leave (a disk sliding down a
                    # ramp, r = 0.2 m: Infeasible_Problem_Detected, then the polish too).
                    # No stage of the bundled scenarios fails: their paths are unchanged.
                    patient = i
                    patient_starts.append(last_good)
                    v, lam_g, lam_x = last_good
                    stages = _insert(stages, i, stages[i - 1])
                    keys = _insert(keys, i, ("patient", keys[i - 1][1]))
                elif (
                    keys[i - 1][0] == "patient"
                    and status in PATIENT_STATUSES
                    and not restarted
                    and first_good is not None
                    and first_good is not last_good  # else the run just failed was this one
                    # nor one from the first stage's point before a σ midpoint moved last_good
                    and not any(first_good is p for p in patient_starts)
                    and len(planned[0]) > 2
                ):
                    # it failed again: the point the earlier stages left is the trouble (their
                    # barrier started at 1e-4 too). The whole relaxation once more, from the
                    # first stage's point, every warm stage from PATIENT_MU_INIT (a disk of
                    # r = 0.5 m sliding down a ramp solved so; and r = 1 m on N = 40)
                    restarted, patient = True, i
                    v, lam_g, lam_x = first_good
                    again = [("patient", f) if m == "warm" else (m, f) for m, f in planned[1][1:]]
                    stages, keys = [*stages[:i], *planned[0][1:]], [*keys[:i], *again]
                elif (
                    rescue is not None
                    and stages[i - 1] is not rescue
                    and keys[i - 1][0] in ("warm", "patient")
                    and last_good is not None
                    and good_sigma is not None
                    and bisections < MAX_SIGMA_BISECTIONS
                    and float(good_sigma[0]) > float(params[0])
                    # not a stage the user's budget stopped: the midpoints would spend more
                    and not self._users_budget(status, keys[i - 1])
                ):
                    # a relaxation stage failed (its reruns too): from the latest good stage
                    # once more, through the geometric midpoint of the two sigmas
                    bisections += 1
                    v, lam_g, lam_x = last_good
                    sig = math.sqrt(float(good_sigma[0]) * float(params[0]))
                    mid = (f"sigma={sig:.2e}", np.array([sig, self.tr.smoothing(sig)]))
                    stages = _insert(stages, i, mid, stages[i - 1])
                    keys = _insert(keys, i, (keys[i - 1][0], False), keys[i - 1])
                elif rescue is not None and stages[-1] is not rescue:
                    # e.g. a relaxation stage that failed (twice): the rescue stage (polishing)
                    # from the latest good point replaces the rest of the homotopy
                    if last_good is not None:
                        v, lam_g, lam_x = last_good
                    stages, keys = [*stages[:i], rescue], [*keys[:i], ("warm", True)]
                # otherwise a soft stage that failed still warm-starts the next one: keep going
                if i < len(keys) and keys[i] not in solvers:  # a stage added above
                    wait_for_work()  # no construction beside the work ahead
                    solvers[keys[i]] = self.solver(callback, *keys[i])
        params = stages[prev][1]
        g = np.array(sol["g"]).ravel()
        if status in ABORTING:  # IPOPT returned x_0 and g = 0, unevaluated: g at x_0
            g = np.array(self._g_fun(v, params)).ravel()
        groups = self.constraint_groups(g, v)
        traj = self.tr.decode(v, params)
        costs = [float(c) for c in cost_fun.call([v, params])] if self.tr.cost_terms else []
        jac_nnz, hess_nnz = self.derivative_nnz(solver)
        message = "converged"
        if not success:
            message = f"IPOPT stopped with {status}" + (f" in {aborted}" if aborted else "")
            for note in (bound_note(self.scenario, traj), hand_bound_note(self.scenario, traj)):
                if note is not None:
                    message += f"; {note}"
        report = SolveReport(
            success=success,
            status=status,
            message=message,
            iterations=totals["iterations"],
            objective=float(sol["f"]),
            wall_time_s=time.perf_counter() - t_start,
            time_in_function_evaluations_s=totals["t_eval"],
            time_in_solver_s=max(totals["t_ipopt"] - totals["t_eval"], 0.0),
            build_time_s=build_time,
            n_variables=self.n,
            n_constraints=self.m,
            nnz_jacobian=jac_nnz,
            nnz_hessian=hess_nnz,
            max_constraint_violation=max(grp.max_violation for grp in groups),
            constraint_groups=groups,
            cost_terms=dict(zip(self.tr.cost_terms.keys(), costs, strict=True)),
            stages=prior + stage_reports,
            complementarity_residual=self.tr.complementarity_residual(v),
            screened_contacts=[c.name for c in self.system.screened],
            software=software(self.blas),
        )
        checks = check_result(self.scenario, traj)
        return PlanResult(scenario=self.scenario, report=report, trajectory=traj, checks=checks)

    def _capping_changes(self, final: bool) -> bool:
        """Whether the capped rerun of a cold stage differs from it: IPOPT's adaptive barrier
        (mu_max bounds nothing else) not already capped as low."""
        cold = self.ipopt_options("cold", final)
        adaptive = str(cold.get("mu_strategy", "monotone")).lower() == "adaptive"
        return adaptive and self.ipopt_options("capped", final) != cold

    def _users_budget(self, status: str, key: tuple[str, bool]) -> bool:
        """Whether a stage of ``key`` stopped at a budget the user set: IPOPT's wall time
        (solver.max_wall_time_s), or solver.stage_max_iter on a warm-up stage. No rerun
        then: it would spend more of what the user capped."""
        if status == "Maximum_WallTime_Exceeded":
            return True
        capped = not key[1] and self.scenario.solver.stage_max_iter is not None
        return status == "Maximum_Iterations_Exceeded" and capped

    @staticmethod
    def derivative_nnz(solver: ca.Function) -> tuple[int, int]:
        """Non-zeros of the constraint Jacobian and of the Lagrangian Hessian (lower part)."""
        try:
            jac = solver.get_function("nlp_jac_g").sparsity_out(1).nnz()
            hess = solver.get_function("nlp_hess_l").sparsity_out(0).nnz()
            return int(jac), int(hess)
        except RuntimeError:
            return 0, 0

    def _live_stats(self) -> dict[str, float]:
        """IPOPT's own inf_du and mu of the latest iteration, where CasADi exposes them."""
        try:
            its = self._solver.stats().get("iterations", {})
            return {k: float(its[k][-1]) for k in ("inf_pr", "inf_du", "mu")}
        except (KeyError, IndexError, RuntimeError, AttributeError, TypeError):
            return {}


def _insert(seq: list[Any], i: int, *items: Any) -> list[Any]:
    """``seq`` with ``items`` before its index ``i``: a stage run again, or a σ midpoint and
    the failed stage after it."""
    return [*seq[:i], *items, *seq[i:]]


def bound_note(sc: Scenario, traj: Trajectory) -> str | None:
    """Where a plan that did not converge holds a normal force (or impulse) at its safety
    bound: the plan needed more there (an impact the bound cannot stop in one step, a push
    beyond it), and nothing had said that the bound was the cause. None if none is."""
    heaviest = max(o.mass for o in sc.objects) * sc.gravity_scale()
    cm = sc.contact_model
    if cm.type == "penalty":
        bound, what = PENALTY_FORCE_LIMIT * heaviest, "force"
        why = f"the penalty model's safety limit, {PENALTY_FORCE_LIMIT:g} m g"
    else:
        bound = cm.impulse_limit * heaviest * sc.horizon.T / sc.horizon.N
        what, why = "impulse", f"contact_model.impulse_limit {cm.impulse_limit:g} m g h"
    worst = max(
        ((max(c.normal), c.name, int(np.argmax(c.normal))) for c in traj.contacts if c.normal),
        default=None,
    )
    if worst is None or worst[0] < (1 - 1e-4) * bound:
        return None
    value, name, k = worst
    return (
        f"contact {name}'s normal {what} is at its bound at interval {k} ({value:.4g} of "
        f"{bound:.4g}: {why}): the solve pressed as hard as allowed there, so the plan may "
        "need more"
        + (" (contact_model.impulse_limit)" if cm.type != "penalty" else "")
        + ", or the task asks for what no force can do"
    )


MAX_HAND_BOUND_ITEMS = 4  # hand bounds a failed plan's message names at most


def hand_bound_note(sc: Scenario, traj: Trajectory) -> str | None:
    """Where a plan that did not converge holds a hand at the bounds its scenario gives it:
    a workspace side (after the start) or the velocity bound, each with the knots and the
    field. A task out of a hand's reach had ended Infeasible_Problem_Detected with nothing
    pointing at the workspace (a finger rolling a disk up a wall travels twice the disk's
    rise; a helper writing scenarios as a new user). None if no hand is at a bound."""
    bodies = {b.name: b for b in traj.bodies}
    t = np.asarray(traj.t)
    items: list[tuple[int, str]] = []  # (first knot, what)

    def knots(at: np.ndarray) -> tuple[int, str]:
        k = np.flatnonzero(at)
        span = f"t = {t[k[0]]:.3g} s" if len(k) == 1 else f"{len(k)} knots from t = {t[k[0]]:.3g} s"
        return int(k[0]), span

    for i, m in enumerate(sc.manipulators):
        b = bodies.get(m.name)
        if b is None or not b.q:
            continue
        q, v = np.asarray(b.q, dtype=float), np.asarray(b.v, dtype=float)
        at_m = f"manipulators[{i}]"
        # (coordinate, its name, range, field; velocity bound, field)
        coords = [
            (0, "x", m.workspace.x, f"{at_m}.workspace.x", m.max_velocity, "max_velocity"),
            (1, "y", m.workspace.y, f"{at_m}.workspace.y", m.max_velocity, "max_velocity"),
        ]
        if m.type == "parallel_gripper":
            psi = m.orientation_range or (-math.inf, math.inf)
            coords += [
                (
                    2,
                    "psi",
                    psi,
                    f"{at_m}.orientation_range",
                    m.max_angular_velocity,
                    "max_angular_velocity",
                ),
                (
                    3,
                    "w",
                    m.opening_range,
                    f"{at_m}.opening_range",
                    m.max_opening_velocity,
                    "max_opening_velocity",
                ),
            ]
        for j, comp, (lo, hi), field, vmax, vfield in coords:
            width = hi - lo if math.isfinite(hi - lo) else 1.0
            tol = 1e-6 + 1e-5 * width
            for bound in (lo, hi):
                if not math.isfinite(bound):
                    continue
                at = np.abs(q[:, j] - bound) <= tol
                at[0] = False  # where it starts is given
                if at.any():
                    k, span = knots(at)
                    what = "workspace bound" if j < 2 else "bound"
                    items.append(
                        (k, f"{m.name}'s {comp} is at its {what} {bound:g} at {span} ({field})")
                    )
            at = np.abs(v[:, j]) >= (1 - 1e-5) * vmax
            at[0] = False  # the start's velocity is given too
            unit = "rad/s" if comp == "psi" else "m/s"
            if at.any():
                k, span = knots(at)
                items.append(
                    (
                        k,
                        f"{m.name}'s v{comp} is at its bound {vmax:g} {unit} at {span} "
                        f"({at_m}.{vfield})",
                    )
                )
    if not items:
        return None
    items.sort()
    shown = [what for _, what in items[:MAX_HAND_BOUND_ITEMS]]
    more = len(items) - len(shown)
    return (
        "; ".join(shown)
        + (f" (and {more} more)" if more else "")
        + ": the plan may need more room or speed there, or the task asks for what the "
        "hands cannot reach"
    )


class _GuessProcesses:
    """``solver.guesses`` run ``processes`` at a time, each guess in a spawned process of its
    own (``_guess_process``: a fresh interpreter, so no CasADi state is shared). The parent
    relays their progress to ``on_iteration`` (without snapshots) and, when that asks to
    stop, stops every guess running and starts no more."""

    def __init__(self, scenario: Scenario, processes: int, stage_offset: int):
        self.scenario, self.stage_offset = scenario, stage_offset
        self.processes = min(processes, scenario.solver.guesses)
        self.ctx = multiprocessing.get_context("spawn")

    def run(self, on_iteration: OnIteration | None) -> list[tuple[int, PlanResult, float]]:
        events, stop = self.ctx.Queue(), self.ctx.Event()
        pending = list(range(self.scenario.solver.guesses))
        running: dict[int, tuple[Any, float]] = {}
        done: dict[int, tuple[PlanResult, float]] = {}
        text = self.scenario.model_dump_json()
        relay = on_iteration is not None
        try:
            while pending or running:
                if _INTERRUPT.is_set():
                    stop.set()  # Ctrl-C: the guesses ignore SIGINT and stop as asked
                while pending and len(running) < self.processes and not stop.is_set():
                    k = pending.pop(0)
                    args = (text, k, self.stage_offset, relay, events, stop)
                    proc = self.ctx.Process(target=_guess_process, args=args, daemon=True)
                    proc.start()
                    running[k] = (proc, time.perf_counter())
                if not running:
                    break
                try:
                    kind, k, payload = events.get(timeout=0.2)
                except queue.Empty:
                    dead = [k for k, (proc, _) in running.items() if not proc.is_alive()]
                    if not dead:
                        continue
                    try:  # a process sends "done" or "error" before it ends: still in transit?
                        kind, k, payload = events.get(timeout=5.0)
                    except queue.Empty:
                        code = running[dead[0]][0].exitcode
                        raise RuntimeError(f"guess {dead[0]}: its process died ({code})") from None
                if kind == "iteration" and on_iteration is not None:
                    if on_iteration(IterationInfo.model_validate_json(payload), None):
                        stop.set()
                elif kind == "done":
                    proc, t0 = running.pop(k)
                    done[k] = (PlanResult.model_validate_json(payload), time.perf_counter() - t0)
                    proc.join()
                elif kind == "error":
                    raise RuntimeError(f"guess {k} failed in its process:\n{payload}")
        finally:
            for proc, _ in running.values():
                proc.terminate()
                proc.join()
        return [(k, *done[k]) for k in sorted(done)]


def _guess_process(
    scenario_json: str, guess: int, stage_offset: int, relay: bool, events: Any, stop: Any
) -> None:
    """One guess of ``_GuessProcesses`` in its own process: progress and the result (as
    JSON) to ``events``; stops when ``stop`` is set."""
    import traceback

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C reaches the parent, which stops us
    try:
        scenario = Scenario.model_validate_json(scenario_json)

        def on_iteration(info: IterationInfo, _snapshot: Trajectory | None) -> bool:
            if relay:
                events.put(("iteration", guess, info.model_dump_json()))
            return stop.is_set()

        res = Planner(scenario).solve(on_iteration, stage_offset, guess)
        events.put(("done", guess, res.model_dump_json()))
    except BaseException:  # the parent raises it
        events.put(("error", guess, traceback.format_exc()))


def best_guess(outcomes: list[GuessOutcome]) -> int:
    """The index of the best outcome: converged with every check passing before converged
    before the rest; among the first two the lowest objective, among the rest the lowest
    constraint violation; ties to the earlier guess."""

    def rank(o: GuessOutcome) -> tuple[bool, bool, float]:
        return (
            not o.accepted,
            not o.success,
            o.objective if o.success else o.max_constraint_violation,
        )

    return min(range(len(outcomes)), key=lambda i: rank(outcomes[i]))


def solve_scenario(
    scenario: Scenario, on_iteration: OnIteration | None = None, processes: int = 1
) -> PlanResult:
    """Plan ``scenario``. Never raises on non-convergence: ``report.success`` says.
    ``processes``: guesses of ``solver.guesses`` solved at a time (``Planner.solve``).
    ``on_iteration`` (info, snapshot) -> True stops the solve; what it raises stops the solve
    and is raised here. Ctrl-C stops the solve and raises KeyboardInterrupt
    (``_interruptible``)."""
    if on_iteration is not None and not callable(on_iteration):
        raise TypeError(f"on_iteration must be callable (info, snapshot), got {on_iteration!r}")
    if not isinstance(scenario, Scenario):  # a dict had failed deep inside, an AttributeError
        raise TypeError(
            "worker.planning.solve.solve_scenario takes a validated Scenario; worker.planning."
            f"solve_scenario validates a dict or a name (got {type(scenario).__name__})"
        )
    with _interruptible():
        return Planner(scenario).solve(on_iteration, processes=processes)


def precompile(scenario: Scenario) -> list[dict[str, Any]]:
    """Compile the stage functions of every grid a solve of ``scenario`` takes into the compile
    cache (``derivatives.compile_cache``), now and one after another: the coarser grids'
    (``solver.refine_from_N``) and horizon.N's; with ``solver.screen_distance``, the one
    without the contacts the initial guess screens (as a solve's work ahead prepares it).
    A solve compiles only what fits beside its stages: A.2's coarse grid (~44 000
    instructions a stage, 9-12 s of gcc) keeps tcc's build there, so its gcc build never
    reaches the cache and every later solve evaluates the slower code (bench/HISTORY.md,
    thirty-third session). Grids below ``COMPILE_MIN_WORK`` get tcc's build, which is not
    kept. Returns, per grid, N, the screened contacts and the seconds it took."""
    top = Planner(scenario)
    # horizon.N's planner: without the contacts the guess screens (none without screening)
    coarse = top.coarse_planner()
    fine = top._screened_planner(top.screen_guess()) if coarse is not None else top
    planners: list[Planner] = [fine]
    p = coarse
    while p is not None:
        planners.append(p)
        p = p.coarse_planner()
    out = []
    for planner in reversed(planners):  # the coarsest first, as a solve needs them
        t0 = time.perf_counter()
        planner.derivative_functions()
        out.append(
            {
                "N": planner.tr.N,
                "screened": sorted(planner.screened),
                "seconds": time.perf_counter() - t0,
            }
        )
    return out
