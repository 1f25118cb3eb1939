"""MUMPS on an OpenBLAS built for this CPU.

The CasADi 3.8.2 wheel's IPOPT and MUMPS link ``libcasadi-tp-openblas.so.0``, an OpenBLAS
0.3.24 built for CORE2 only (SSE2 kernels on every CPU, no DYNAMIC_ARCH; bench/HISTORY.md,
sixteenth session): its ``dgemm`` kernel alone was 17 % of a B.1 solve. PyPI's
``scipy-openblas32`` is OpenBLAS with DYNAMIC_ARCH (the kernels for the CPU it runs on), its
symbols prefixed ``scipy_``. ``use_native_blas`` compiles a small library with the wheel's
soname whose BLAS and LAPACK entry points (every one a CasADi plugin of the wheel imports)
jump to the ``scipy_`` ones, and loads it globally before CasADi loads its IPOPT plugin: the
dynamic linker then resolves the plugin's dependency on that soname to this library (CasADi
dlopens plugins with ``RTLD_DEEPBIND``, so ``LD_PRELOAD`` alone does not reach them).

Opt-in (``ECPLAN_NATIVE_BLAS=1``, with ``pip install scipy-openblas32``; off by default).
Measured on an AMD EPYC (bench/HISTORY.md, eighteenth session): Haswell kernels, ~10 % less time
per IPOPT iteration on B.1 (240 iterations on N = 200: 18.2-19.4 s against 20.5-21.1 s).
Other kernels round differently, so every homotopy path moves (A.1 from its shipped guess:
1031 iterations against 635; B.1 1131 against 874): the bundled scenarios' paths are the
wheel's. The numbers are those of a correct BLAS either way.
"""

from __future__ import annotations

import ctypes
import importlib.util
import logging
import os
import subprocess
import tempfile
import threading
from pathlib import Path

from worker.planning import env

log = logging.getLogger(__name__)

SONAME = "libcasadi-tp-openblas.so.0"
# every symbol of the wheel's OpenBLAS that one of its CasADi plugins imports (nm -D)
SYMBOLS = (
    "dasum_",
    "daxpy_",
    "dcopy_",
    "ddot_",
    "dgeequ_",
    "dgels_",
    "dgelss_",
    "dgemm_",
    "dgemmt_",
    "dgemv_",
    "dgeqrf_",
    "dgesvd_",
    "dgetrf_",
    "dgetrs_",
    "dlagtm_",
    "dlamch_",
    "dlaqge_",
    "dlarfg_",
    "dnrm2_",
    "dorgqr_",
    "dormqr_",
    "dpotrf_",
    "dpotrs_",
    "dppsv_",
    "dptrfs_",
    "dpttrf_",
    "dpttrs_",
    "dscal_",
    "dswap_",
    "dsyev_",
    "dsyevr_",
    "dsymv_",
    "dsyr_",
    "dsyrk_",
    "dsytrf_",
    "dsytrs_",
    "dtrcon_",
    "dtrsm_",
    "dtrsv_",
    "dtrtrs_",
    "idamax_",
    "ilaenv_",
)

_lock = threading.Lock()
_choice: str | None = None  # what use_native_blas chose in this process


def _openblas_library() -> Path | None:
    spec = importlib.util.find_spec("scipy_openblas32")
    if spec is None or not spec.submodule_search_locations:
        return None
    lib = Path(next(iter(spec.submodule_search_locations))) / "lib" / "libscipy_openblas.so"
    return lib if lib.is_file() else None


def _source() -> str:
    # a bare jump: the arguments (Fortran's hidden string lengths included) and the return
    # value pass through untouched
    lines = [
        f'__asm__(".globl {s}\\n.type {s},@function\\n{s}:\\n\\tjmp scipy_{s}@PLT\\n");'
        for s in SYMBOLS
    ]
    return "\n".join(lines) + "\n"


def use_native_blas() -> str:
    """With ``ECPLAN_NATIVE_BLAS=1``: route the wheel's BLAS to scipy-openblas32 in this
    process, before the first IPOPT instance. Returns what MUMPS uses ("scipy-openblas32
    <version> <core>", or "casadi", with the reason where it was asked for and could not be
    done). Idempotent; does nothing once CasADi's IPOPT plugin is loaded."""
    global _choice
    with _lock:
        if _choice is None:
            _choice = _load()
        return _choice


def _loaded(soname: str) -> bool:
    with open("/proc/self/maps") as fh:
        return any(soname in line for line in fh)


def _load() -> str:
    if not env.flag("ECPLAN_NATIVE_BLAS", False):
        return "casadi"
    if os.uname().machine != "x86_64" or not Path("/proc/self/maps").exists():
        return "casadi (not x86-64 Linux)"
    lib = _openblas_library()
    if lib is None:
        return "casadi (scipy-openblas32 not installed)"
    if _loaded(SONAME):
        return "casadi (its OpenBLAS was loaded first)"
    from worker.planning.derivatives import c_compiler

    cc = c_compiler()
    if cc is None:
        return "casadi (no C compiler)"
    try:
        blas = ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
        missing = [s for s in SYMBOLS if not hasattr(blas, f"scipy_{s}")]
        if missing:
            return f"casadi (scipy-openblas32 lacks {missing[:3]})"
        with tempfile.TemporaryDirectory(prefix="ecplan-blas-") as d:
            src, so = Path(d) / "shim.c", Path(d) / SONAME
            src.write_text(_source())
            cmd = [
                cc,
                "-shared",
                "-fPIC",
                f"-Wl,-soname,{SONAME}",
                str(src),
                "-o",
                str(so),
                f"-L{lib.parent}",
                f"-Wl,-rpath,{lib.parent}",
                "-l:libscipy_openblas.so",
            ]
            subprocess.run(cmd, check=True, capture_output=True, timeout=120)
            ctypes.CDLL(str(so), mode=ctypes.RTLD_GLOBAL)
        blas.scipy_openblas_get_config.restype = ctypes.c_char_p
        blas.scipy_openblas_get_corename.restype = ctypes.c_char_p
        config = blas.scipy_openblas_get_config().decode().split()
        core = blas.scipy_openblas_get_corename().decode()
        return f"scipy-openblas32 {config[1] if len(config) > 1 else ''} {core}".strip()
    except (OSError, subprocess.SubprocessError, AttributeError) as exc:
        log.warning("the wheel's OpenBLAS stays: %s", exc)
        return f"casadi ({exc.__class__.__name__})"
