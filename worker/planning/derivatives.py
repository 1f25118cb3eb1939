"""Exact sparse derivatives of the NLP, built stage by stage.

Both transcriptions evaluate their constraint rows as one SX stage function mapped over the
horizon (``StageMap``). CasADi's own derivative generation expands the whole NLP and
differentiates it as one SX graph: 9.3 s on A.2's fine grid (N = 160), 1.6 s on B.1's.
Here the stage function is differentiated once (its Jacobian and the Hessian of λ_k · g_k,
both small), the derivatives are mapped over the horizon like the rows themselves, and a
constant sparse matrix scatters their nonzeros into the NLP's Jacobian and the upper
triangle of its Lagrangian Hessian (adding the entries of x_{k+1}, which stages k and k + 1
share). The objective and the rows outside the map (e.g. the normal-force sums) are small and
keep CasADi's SX derivatives. The functions have the signatures of nlpsol's ``jac_g`` and
``hess_lag`` options; tests compare them with CasADi's on every model. Equal to round-off,
they still take other homotopy paths than CasADi's (bench/HISTORY.md, ninth and eighteenth
sessions).

With ``solver.derivatives`` = "compiled" (the default) the stage functions (hundreds to tens
of thousands of operations) are generated as C, compiled by the system's C compiler and
loaded back (``compiled``): the same operations in the same order, so the values are
bit-identical to "stages" (CasADi's virtual machine), and 3-4x faster to evaluate than the
whole NLP's derivatives. Those could not be compiled this way: A.1's Jacobian alone is 13 MB
of straight-line C, on which gcc -O1 ran for 9 minutes in 13 GB before it was stopped.
Stages that run while gcc still works get tcc's build of the same C (``quickly_compiled``):
~0.1 s to compile, 2-3x faster than the VM, bit-identical too.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

log = logging.getLogger(__name__)


@dataclass
class StageMap:
    """G = stage.map(N)(*args, P) as built by a transcription: the stage function (SX, last
    input the NLP parameters), its MX arguments (one column per stage) and, per argument, the
    indices of the decision variables in each entry (None: an argument the rows ignore, e.g.
    the penalty model's unlifted midpoints)."""

    stage: ca.Function
    args: list[ca.MX]
    index: list[np.ndarray | None]
    # stage rows whose Hessian is h (e_a - e_b)(e_a - e_b)^T for two stage variables a, b (the
    # time-stepping cone rows (9c): h the smoothed magnitude's curvature in f = λ_T+ − λ_T−)
    pair_curvature_rows: list[int] = field(default_factory=list)


# compiled stage functions of this process, by their C source (a worker solves the same
# scenarios again; each grid has its own, its time step is a constant in the stage function)
_compiled: dict[str, ca.Function] = {}
_compile_lock = threading.Lock()
# compile a stage map with gcc only if N times its functions' operations reach this: below
# it gcc costs more than it saves over a solve (disk_push_small: 44 000, a 0.3 s compile for
# a 0.6 s solve; A.1's fine grid: 940 000), and the quick compiler's build (tcc) runs it
# instead where there is one, else the VM; bit-identical either way
COMPILE_MIN_WORK = 300_000
# -ffp-contract=off: no fused multiply-adds, so every operation rounds as the VM's does
COMPILE_FLAGS = ("-O1", "-ffp-contract=off", "-fno-fast-math", "-fPIC", "-shared")
# compiled libraries kept on disk (``compile_cache``), the least recently used removed beyond
CACHE_MAX_FILES = 120
# the quick compiler's stage functions of this process, by their C source (never on disk: it
# builds them again in a fraction of a second)
_quick: dict[str, ca.Function] = {}
_quick_lock = threading.Lock()  # its own: a tcc build never waits behind gcc's (tens of s)
# tcc needs no optimisation flags: it has none to speak of, and never fuses multiply-adds
QUICK_FLAGS = ("-shared", "-fPIC")
# ``cache_key``'s latest results, by the function's id (with the function, the flags, the
# source and the key), oldest first
_keys: dict[int, tuple[ca.Function, tuple[str, ...], str, str]] = {}
_keys_lock = threading.Lock()
KEYS_KEPT = 12


def compile_cache() -> Path | None:
    """Where compiled stage functions are kept between processes: ``$ECPLAN_COMPILE_CACHE``
    ("off", "0" or "": nowhere), else ``$XDG_CACHE_HOME/ecplan/compiled`` (by default
    ``~/.cache/ecplan/compiled``). Every worker process and every later run of a scenario
    with the same stage function loads the library instead of compiling it (A.2: ~10 s)."""
    value = os.environ.get("ECPLAN_COMPILE_CACHE")
    if value is not None:
        if value.strip().lower() in ("", "0", "off", "no", "false"):
            return None
        return Path(value)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ecplan" / "compiled"


def _lib(cache: Path, key: str) -> Path:
    return cache / f"{key}.so"


def _lock(cache: Path, key: str) -> Path:
    return cache / f".{key}.lock"


def _from_cache(cache: Path | None, key: str, name: str) -> ca.Function | None:
    """The cached library of ``key``, loaded, or None (not there, or unusable: removed)."""
    if cache is None:
        return None
    path = _lib(cache, key)
    if not path.is_file():
        return None
    try:
        fun = ca.external(name, str(path))
    except Exception as exc:  # truncated or foreign: compiled again and replaced
        log.warning("cached %s unusable (%s): compiling it again", path, exc)
        path.unlink(missing_ok=True)
        return None
    with contextlib.suppress(OSError):
        os.utime(path)  # recently used: pruned last
    return fun


def _to_cache(cache: Path | None, key: str, lib: str) -> None:
    """Keep a freshly compiled library: copied beside its final name and renamed onto it, so a
    process that has the old file mapped keeps it (a library overwritten in place crashes the
    processes that use it); the least recently used beyond ``CACHE_MAX_FILES`` are removed."""
    if cache is None:
        return
    tmp = cache / f".{key}.{os.getpid()}.{threading.get_ident()}.tmp"
    try:
        cache.mkdir(parents=True, exist_ok=True)
        try:
            shutil.copyfile(lib, tmp)
            os.replace(tmp, _lib(cache, key))
        finally:  # a copy that failed (a full disk) must not hold the space it took
            tmp.unlink(missing_ok=True)
        libs = sorted(cache.glob("*.so"), key=lambda f: f.stat().st_mtime)
        for old in libs[: max(0, len(libs) - CACHE_MAX_FILES)]:
            old.unlink(missing_ok=True)  # a process that has it mapped keeps its copy
            _lock(cache, old.stem).unlink(missing_ok=True)
    except OSError as exc:
        log.warning("cannot keep compiled code in %s: %s", cache, exc)


def c_compiler() -> str | None:
    """The C compiler ``compiled`` uses: ``$CC`` if set, else ``cc`` or ``gcc`` on the path."""
    if os.environ.get("CC"):
        return shutil.which(os.environ["CC"])
    return shutil.which("cc") or shutil.which("gcc")


def _build_command(
    cc: str, flags: tuple[str, ...], d: str, key: str, source: str
) -> tuple[list[str], str]:
    """``source`` written to ``d``: the compiler's command line and the library it makes."""
    src, lib = os.path.join(d, f"{key}.c"), os.path.join(d, f"{key}.so")
    with open(src, "w") as fh:
        fh.write(source)
    return [cc, *flags, src, "-o", lib, "-lm"], lib


def quick_compiler() -> str | None:
    """The compiler for stage functions whose optimising compile is still to come
    (``quickly_compiled``): ``$ECPLAN_QUICK_CC`` if set ("off", "0" or "": none), else ``tcc``
    on the path (Debian's package ``tcc``), else none."""
    value = os.environ.get("ECPLAN_QUICK_CC")
    if value is not None:
        return None if value.strip().lower() in ("", "0", "off") else shutil.which(value)
    return shutil.which("tcc")


def quickly_compiled(*funs: ca.Function, timeout_s: float = 60.0) -> list[ca.Function]:
    """Each of ``funs`` built by the quick compiler (``quick_compiler``) and loaded back, for
    the stages that run while the optimising compiler (``compiled``) still works; a function
    itself where there is no quick compiler or it fails. tcc builds A.2's stage Hessian
    (~44 000 operations) in ~0.1 s where gcc -O1 takes ~20 s; its code evaluates that
    Hessian over N = 160 in ~21 ms against gcc's ~3.8 ms and the VM's ~44 ms (before its
    common subexpressions were merged, ``stage_derivatives``: ~1/3 less since). The same
    operations in the same order without fused multiply-adds: bit-identical to the VM and
    to gcc's code (tested), so a solve takes the same path with either."""
    cc = quick_compiler()
    out: list[ca.Function] = list(funs)
    if cc is None:
        return out
    with _quick_lock:
        try:
            with _scratch_dir("ecplan-qcc-") as d:
                for i, fun in enumerate(funs):
                    out[i] = _quick_build(cc, fun, d, timeout_s)
        except OSError as exc:  # e.g. no writable temporary directory: never fail a solve
            log.warning("quick compiler %s: %s; interim functions stay in CasADi's VM", cc, exc)
    return out


def _quick_build(cc: str, fun: ca.Function, d: str, timeout_s: float) -> ca.Function:
    """``fun`` built by the quick compiler ``cc`` in ``d`` (once per process), or ``fun``."""
    source, key = cache_key(fun)
    if key in _quick:
        return _quick[key]
    cmd, lib = _build_command(cc, QUICK_FLAGS, d, key, source)
    try:
        proc = subprocess.run(cmd, capture_output=True, timeout=timeout_s, process_group=0)
    except (OSError, subprocess.TimeoutExpired) as exc:
        log.warning("quick compiler %s: %s; %s stays in CasADi's VM", cc, exc, fun.name())
        return fun
    if proc.returncode != 0:
        tail = (proc.stdout + proc.stderr).decode(errors="replace")[-500:]
        log.warning("quick compile of %s failed, it stays in the VM: %s", fun.name(), tail)
        return fun
    try:
        _quick[key] = ca.external(fun.name(), lib)  # loaded now: outlives its file
    except RuntimeError as exc:
        log.warning("cannot load the quick build of %s (%s): it stays in the VM", fun.name(), exc)
        return fun
    return _quick[key]


@contextlib.contextmanager
def _scratch_dir(prefix: str) -> Iterator[str]:
    """A temporary directory, removed when the block ends. Not TemporaryDirectory, whose
    finalizer removes it at the interpreter's exit before ``wait_for_work_ahead`` lets a
    compile that a stopped solve left running finish in it."""
    d = tempfile.mkdtemp(prefix=prefix)
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


SCRATCH_PREFIXES = ("ecplan-cc-", "ecplan-qcc-")


def sweep_scratch(max_age_s: float = 6 * 3600.0, now: float | None = None) -> int:
    """Remove compile scratch directories older than ``max_age_s`` in the temporary
    directory: a process killed while it compiled (a worker's pool process stopped or
    killed) leaves its own behind. No compile runs that long. Returns how many."""
    cutoff = (time.time() if now is None else now) - max_age_s
    gone = 0
    for prefix in SCRATCH_PREFIXES:
        for d in Path(tempfile.gettempdir()).glob(f"{prefix}*"):
            with contextlib.suppress(OSError):
                if d.is_dir() and d.stat().st_mtime < cutoff:
                    shutil.rmtree(d)
                    gone += 1
    return gone


def _finish(proc: subprocess.Popen, timeout_s: float) -> str:
    """Wait for a compiler, reading its output (a full pipe cannot stall it)."""
    try:
        return proc.communicate(timeout=timeout_s)[0].decode(errors="replace")
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        return f"no result after {timeout_s:.0f} s"


def cache_key(fun: ca.Function) -> tuple[str, str]:
    """The C source of ``fun`` and its key: the hash of the source and the flags (any
    compiler does the same IEEE operations with them). The last few are remembered: a
    deferred compile asks for the same functions' keys twice before its first stage
    (``available``, then the quick build), and A.2's three sources take 0.17-0.3 s."""
    with _keys_lock:
        hit = _keys.get(id(fun))
    if hit is not None and hit[0] is fun and hit[1] == COMPILE_FLAGS:
        return hit[2], hit[3]
    gen = ca.CodeGenerator(f"{fun.name()}.c", {"with_header": False})
    gen.add(fun)
    source = gen.dump()
    recipe = "\0".join([source, *COMPILE_FLAGS])
    key = hashlib.sha256(recipe.encode()).hexdigest()[:24]
    with _keys_lock:  # the entry holds ``fun``, so its id is not reused while it is there
        _keys[id(fun)] = (fun, COMPILE_FLAGS, source, key)
        while len(_keys) > KEYS_KEPT:
            _keys.pop(next(iter(_keys)))
    return source, key


@contextlib.contextmanager
def cache_locks(cache: Path | None, keys: list[str]) -> Iterator[None]:
    """Exclusive locks on the cache entries ``keys`` (``flock`` on a lock file each, taken in
    sorted order, so that two processes cannot wait for each other): workers that start the
    same scenario together compile each function once, the others wait and load it."""
    if cache is None or not keys:
        yield
        return
    fds = []
    try:
        cache.mkdir(parents=True, exist_ok=True)
        for key in sorted(set(keys)):
            fd = os.open(_lock(cache, key), os.O_CREAT | os.O_RDWR, 0o644)
            fds.append(fd)
            fcntl.flock(fd, fcntl.LOCK_EX)
    except OSError as exc:  # e.g. a read-only cache: compile without it
        log.warning("cannot lock entries of %s: %s", cache, exc)
    try:
        yield
    finally:
        for fd in fds:
            os.close(fd)  # releases the lock


def compiled(*funs: ca.Function, timeout_s: float = 600.0) -> list[ca.Function]:
    """Each of ``funs`` generated as C, compiled and loaded back (``casadi.external``); a
    function itself, with a warning in the log, where there is no C compiler or compiling it
    fails (the values are the same either way, only slower). In the main thread the
    compilers run side by side; in another thread (work ahead, beside a solve that has the
    other core) one after the other. The compiler's files are removed once loaded; the
    library is kept in ``compile_cache()``, where later processes find it by its source
    (and wait for a process that is compiling it: ``cache_locks``)."""
    cc = c_compiler()
    cache = compile_cache()
    side_by_side = threading.current_thread() is threading.main_thread()
    out: list[ca.Function] = list(funs)
    with _compile_lock:
        todo = []  # (index, source, key) of what neither this process nor the cache has
        for i, fun in enumerate(funs):
            source, key = cache_key(fun)
            if key in _compiled:
                out[i] = _compiled[key]
            elif (cached := _from_cache(cache, key, fun.name())) is not None:
                out[i] = _compiled[key] = cached
            else:
                todo.append((i, source, key))
        if not todo:
            return out
        with (
            cache_locks(cache, [key for _, _, key in todo]),
            _scratch_dir("ecplan-cc-") as d,
        ):
            jobs = []
            for i, source, key in todo:
                name = funs[i].name()
                # another process may have compiled it while this one waited for the lock
                if (cached := _from_cache(cache, key, name)) is not None:
                    out[i] = _compiled[key] = cached
                    continue
                if cc is None:
                    log.warning("no C compiler (cc, gcc or $CC): %s runs in CasADi's VM", name)
                    continue
                cmd, lib = _build_command(cc, COMPILE_FLAGS, d, key, source)
                try:
                    # a process group of its own: a Ctrl-C at the terminal stops the solve,
                    # and the compiler that work ahead left running still finishes
                    proc = subprocess.Popen(
                        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, process_group=0
                    )
                except OSError as exc:
                    log.warning("cannot run %s (%s): %s stays in CasADi's VM", cc, exc, name)
                    continue
                # beside a solve, wait for each compiler before the next starts
                msg = None if side_by_side else _finish(proc, timeout_s)
                jobs.append((i, key, lib, proc, msg))
            for i, key, lib, proc, msg in jobs:
                msg = _finish(proc, timeout_s) if msg is None else msg
                if proc.returncode != 0:
                    name, tail = funs[i].name(), msg[-500:]
                    log.warning("compiling %s failed, it stays in CasADi's VM: %s", name, tail)
                    continue
                # loaded now (dlopen): the library outlives its file
                out[i] = _compiled[key] = ca.external(funs[i].name(), lib)
                _to_cache(cache, key, lib)
    return out


def _scatter(shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray):
    """The sparsity of the triplets (rows, cols) (duplicates merged) and the constant matrix
    that sums a vector of triplet values into its nonzeros."""
    sp = ca.Sparsity.triplet(shape[0], shape[1], rows.tolist(), cols.tolist())
    # nonzeros are stored column by column, rows ascending: sorted linear indices
    keys = np.array(sp.get_col(), dtype=np.int64) * shape[0] + np.array(sp.row(), dtype=np.int64)
    nz = np.searchsorted(keys, cols * shape[0] + rows)
    scatter = ca.DM(
        ca.Sparsity.triplet(sp.nnz(), rows.size, nz.tolist(), list(range(rows.size))),
        1.0,
    )
    return sp, scatter


def absolute_pair_curvature(g: ca.SX, w: ca.SX, lam: ca.SX, rows: list[int]) -> ca.SX:
    """The change that turns each listed row's Hessian term y h (e_a − e_b)(e_a − e_b)^T in
    ∇²(λ · g) into |y h| (e_a − e_b)(e_a − e_b)^T, positive semidefinite: (|y h| − y h) times
    the same rank-one matrix (0 where y h >= 0)."""
    nw = w.shape[0]
    add = ca.SX(nw, nw)
    for r in rows:
        Hr = ca.hessian(g[r], w)[0]
        rr, cc = Hr.sparsity().get_triplet()
        diag = sorted({a for a, b in zip(rr, cc, strict=True) if a == b})
        if len(diag) != 2 or len(rr) != 4:
            raise ValueError(f"stage row {r}: its Hessian is not a rank-one term in two variables")
        a, b = diag
        h = Hr[a, a]
        change = ca.fabs(lam[r] * h) - lam[r] * h
        add[a, a] += change
        add[b, b] += change
        add[a, b] -= change
        add[b, a] -= change
    return add


@dataclass
class _StageSymbols:
    """One stage's symbolic inputs (SX), its decision variables ``w`` with their indices
    ``W`` (nw, N) in the NLP's variables, its rows ``gk`` and their multipliers ``lam``."""

    ins: list[ca.SX]
    w: ca.SX
    W: np.ndarray
    gk: ca.SX
    lam: ca.SX
    N: int

    @classmethod
    def of(cls, sm: StageMap) -> _StageSymbols:
        st = sm.stage
        ins = [ca.SX.sym(st.name_in(i), st.sparsity_in(i)) for i in range(st.n_in())]
        used = [i for i, ix in enumerate(sm.index) if ix is not None]
        w = ca.vertcat(*[ins[i] for i in used])  # the stage's decision variables
        W = np.vstack([np.asarray(sm.index[i], dtype=np.int64) for i in used])  # (nw, N) in V
        gk = st(*ins)
        lam = ca.SX.sym("lam", gk.shape[0])
        return cls(ins, w, W, gk, lam, sm.args[0].shape[1])

    def upper(self, local: ca.Sparsity, n: int, nz: ca.MX) -> ca.MX:
        """The n x n upper triangle summing, over the stages, the stage matrices of sparsity
        ``local`` (in ``w``) whose nonzeros are the columns of ``nz`` (nnz, N): entries
        (W[r, k], W[c, k]), those of x_{k+1} shared by stages k and k + 1 added."""
        r, c = np.array(local.get_triplet(), dtype=np.int64).reshape(2, -1)
        k = np.repeat(np.arange(self.N), r.size)
        gr, gc = self.W[np.tile(r, self.N), k], self.W[np.tile(c, self.N), k]
        keep = gr <= gc
        sp, scatter = _scatter((n, n), gr[keep], gc[keep])
        return ca.MX(sp, ca.mtimes(scatter, ca.vec(nz)[np.flatnonzero(keep).tolist()]))


def pair_curvature_correction(sm: StageMap, nlp: dict[str, ca.MX]) -> ca.Function:
    """(x, p, λ_g) -> triu of what ``absolute_pair_curvature`` adds to the Lagrangian Hessian
    of the NLP ``nlp`` (whose first rows are ``vec(G)`` of ``sm``), summed over the stages:
    the exact Hessian plus this is the one ``stage_derivatives`` builds with
    ``absolute_curvature`` (equal to round-off, summed in another order). For a Hessian
    built some other way, e.g. CasADi's own of the baseline's formulation (bench.baseline)."""
    V, P = nlp["x"], nlp["p"]
    n, m = V.shape[0], nlp["g"].shape[0]
    ss = _StageSymbols.of(sm)
    ng, N = ss.gk.shape[0], ss.N
    Ck = ca.sparsify(absolute_pair_curvature(ss.gk, ss.w, ss.lam, sm.pair_curvature_rows))
    cfun = ca.Function("stage_pair_curvature", [*ss.ins, ss.lam], [ca.vertcat(*Ck.nonzeros())])
    lam_g = ca.MX.sym("lam_g", m)
    Lam = ca.reshape(lam_g[: N * ng], ng, N)
    Cnz = cfun.map(N)(*sm.args, ca.repmat(P, 1, N), Lam)
    C = ss.upper(Ck.sparsity(), n, Cnz)
    return ca.Function("pair_curvature_correction", [V, P, lam_g], [C], ["x", "p", "lam_g"], ["C"])


def available(*funs: ca.Function) -> bool:
    """Whether each of ``funs`` is compiled already, in this process or in the compile cache
    (``compiled`` would then only load it)."""
    cache = compile_cache()
    for fun in funs:
        _, key = cache_key(fun)
        if key not in _compiled and (cache is None or not _lib(cache, key).is_file()):
            return False
    return True


def stage_derivatives(
    sm: StageMap,
    nlp: dict[str, ca.MX],
    absolute_curvature: bool = False,
    compile_stages: bool = False,
    defer_compile: bool = False,
) -> dict[str, ca.Function]:
    """``jac_g`` (x, p) -> (g, ∂g/∂x) and ``hess_lag`` (x, p, λ_f, λ_g) -> triu(∇²_xx L) of the
    NLP ``nlp`` whose first rows are ``vec(G)`` of ``sm``. ``absolute_curvature``: the
    Hessian terms of ``sm.pair_curvature_rows`` made positive semidefinite
    (``absolute_pair_curvature``; ``solver.cone_curvature`` "absolute"). ``compile_stages``:
    the stage functions compiled to C (``compiled``) if the map is large enough to repay the
    compiler (``COMPILE_MIN_WORK``); then the result also holds ``grad_f`` (x, p) -> (f, ∇f)
    and ``nlp``: the NLP to give nlpsol unexpanded, its rows from the compiled stage map.
    ``defer_compile``: where that compilation is still to be done (``available``), the same
    functions and NLP with interim stage functions instead: the quick compiler's
    (``quickly_compiled``), or CasADi's VM without one (bit-identical either way, see the
    module docstring), and "deferred" in the result: the stage functions' size left to
    compile (instructions of a stage's Jacobian and Hessian); the caller compiles later (the
    same call without ``defer_compile``) and swaps the functions."""
    V, P, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
    n, m = V.shape[0], g.shape[0]
    ss = _StageSymbols.of(sm)
    ins, w, W, gk, lam, N = ss.ins, ss.w, ss.W, ss.gk, ss.lam, ss.N
    ng = gk.shape[0]
    Jk = ca.jacobian(gk, w)
    Hk = ca.hessian(ca.dot(lam, gk), w)[0]  # full (symmetric): local and global orders differ
    if absolute_curvature:
        Hk = Hk + absolute_pair_curvature(gk, w, lam, sm.pair_curvature_rows)
    # separate functions: a Jacobian evaluation must not compute the Hessian too; the rows
    # come with the Jacobian (the same operations: nlp_jac_g's g output costs nothing more).
    # Each function's common subexpressions are computed once (``casadi.cse``: one node for
    # the same operation on the same operands), so the values are bit-identical to the
    # functions as differentiated (tested) and the paths the same: a quarter fewer
    # operations on A.2 (its stage Hessian 43 791 -> 31 622 instructions, tcc's build over
    # N = 40 5.1 -> 3.3 ms a call), the same time for gcc, whose -O1 does that itself
    # (bench/HISTORY.md, thirty-fourth session)
    jfun = ca.Function("stage_jac", ins, ca.cse([gk, ca.vertcat(*Jk.nonzeros())]))
    hfun = ca.Function("stage_hess", [*ins, lam], ca.cse([ca.vertcat(*Hk.nonzeros())]))
    gfun = ca.Function("stage_g", ins, ca.cse([gk]))  # the rows alone: IPOPT's nlp_g
    # what the compiler has to do: its time grows with it (A.2 ~44 000 a stage, 9-20 s of
    # gcc; A.1 ~5 200, ~1 s)
    size = jfun.n_instructions() + hfun.n_instructions()
    deferred = 0
    if compile_stages:  # else CasADi's VM runs them (solver.derivatives "stages")
        if N * size < COMPILE_MIN_WORK:
            # below gcc's threshold the quick compiler's build (~0.05 s) still beats the VM
            # over a solve (A.1's, A.1-lift's and B.1's coarse grids: 2-3x faster evaluations)
            jfun, hfun, gfun = quickly_compiled(jfun, hfun, gfun)
        elif defer_compile and not available(jfun, hfun, gfun) and c_compiler() is not None:
            deferred = size  # the compiled layout, the interim functions (tcc's, else VM's)
            jfun, hfun, gfun = quickly_compiled(jfun, hfun, gfun)
        else:
            jfun, hfun, gfun = compiled(jfun, hfun, gfun)
    is_compiled = bool(deferred) or gfun.class_name() == "External"
    m_stage = N * ng
    lam_g = ca.MX.sym("lam_g", m)
    lam_f = ca.MX.sym("lam_f")
    Lam = ca.reshape(lam_g[:m_stage], ng, N)
    Pk = ca.repmat(P, 1, N)
    Gk, Jnz = jfun.map(N)(*sm.args, Pk)  # (nnz, N): column k holds stage k's nonzeros
    Hnz = hfun.map(N)(*sm.args, Pk, Lam)

    # Jacobian of the mapped rows: row k ng + r, column W[c, k]
    jr, jc = np.array(Jk.sparsity().get_triplet())
    k = np.repeat(np.arange(N), jr.size)
    rows = (k * ng + np.tile(jr, N)).astype(np.int64)
    cols = W[np.tile(jc, N), k]
    sp_j, scat_j = _scatter((m_stage, n), rows, cols)
    J_stage = ca.MX(sp_j, ca.mtimes(scat_j, ca.vec(Jnz)))

    # Hessian of the mapped rows: entries (W[r, k], W[c, k]) in the upper triangle, summed
    H_stage = ss.upper(Hk.sparsity(), n, Hnz)

    # the objective and the rows outside the map: CasADi's SX derivatives (small)
    rest = ca.Function("rest", [V, P], [f, g[m_stage:]]).expand()
    vs, ps = ca.SX.sym("x", n), ca.SX.sym("p", P.shape[0])
    fs, gs = rest(vs, ps)
    out: dict[str, ca.Function] = {}
    if is_compiled:
        # IPOPT evaluates the rows at every trial point, more often than their Jacobian. The
        # expanded NLP would run them in the VM (A.1's fine grid: 0.33 ms a call, the compiled
        # map ~0.1 ms). So nlpsol gets the NLP unexpanded, its rows from the compiled stage
        # function (the same operations: bit-identical) and its objective and the other rows
        # as SX functions; the objective's gradient, which CasADi would then take through the
        # MX graph, is given too.
        f_fun = ca.Function("f", [vs, ps], [fs])
        g_rest_fun = ca.Function("g_rest", [vs, ps], [gs])
        G = gfun.map(N)(*sm.args, Pk)
        out["nlp"] = {
            "x": V,
            "p": P,
            "f": f_fun(V, P),
            "g": ca.vertcat(ca.vec(G), g_rest_fun(V, P)),
        }
        grad = ca.Function("grad_f_sx", [vs, ps], [fs, ca.gradient(fs, vs)])
        out["grad_f"] = ca.Function("nlp_grad_f", [V, P], grad(V, P), ["x", "p"], ["f", "grad_f_x"])
    lf, lr = ca.SX.sym("lam_f"), ca.SX.sym("lam_rest", m - m_stage)
    rest_j = ca.Function("rest_jac", [vs, ps], [gs, ca.jacobian(gs, vs)])
    rest_h = ca.Function(
        "rest_hess", [vs, ps, lf, lr], [ca.triu(ca.hessian(lf * fs + ca.dot(lr, gs), vs)[0])]
    )
    g_rest, J_rest = rest_j(V, P)
    H_rest = rest_h(V, P, lam_f, lam_g[m_stage:])
    g_rows = ca.vertcat(ca.vec(Gk), g_rest)
    jac_g = ca.Function(
        "nlp_jac_g", [V, P], [g_rows, ca.vertcat(J_stage, J_rest)], ["x", "p"], ["g", "jac_g_x"]
    )
    hess_lag = ca.Function(
        "nlp_hess_l",
        [V, P, lam_f, lam_g],
        [H_stage + H_rest],
        ["x", "p", "lam_f", "lam_g"],
        ["triu_hess_gamma_x_x"],
    )
    if deferred:
        out["deferred"] = deferred
    return {"jac_g": jac_g, "hess_lag": hess_lag, **out}
