"""Compiled kernel of ``ecu_ctrl.fast_nmpc``, built on first use and loaded with ctypes.

``fastnmpc.c`` is compiled with the system C compiler (``$CC``, else ``cc``/``gcc``)
into a per-user cache keyed by the source's hash, so a fresh ``pip install`` needs no
build step and an edited source is rebuilt automatically.  The build writes to a
temporary name and renames atomically, so concurrent processes (MIL runner, ECU
process, tests) never load a half-written library.  Any failure raises ImportError or
OSError, and ``fast_nmpc`` falls back to its pure-Python kernel.

Cache folder: ``$BTMS_FASTNMPC_CACHE``, else ``$XDG_CACHE_HOME/btms-hil`` (default
``~/.cache/btms-hil``), else the system temp folder.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

_SRC = Path(__file__).with_name("fastnmpc.c")
_CFLAGS = ["-O3", "-std=c99", "-fPIC", "-shared", "-fno-fast-math"]
_lib = None


class _Prob(ctypes.Structure):
    _fields_ = [("n", ctypes.c_int), ("nc", ctypes.c_int), ("adaptive", ctypes.c_int), ("pad_", ctypes.c_int)] + [
        (name, ctypes.c_double) for name in
        ("dt", "lam", "gam", "tref", "ad_a", "ad_b", "tmin", "tmax", "rho", "lb", "ub", "tol_u",
         "a2", "alpha", "m", "hc")]


_dp = ctypes.c_void_p


class _Call(ctypes.Structure):
    _fields_ = ([("prob", ctypes.POINTER(_Prob)), ("cur", _dp), ("u", _dp), ("uplan", _dp), ("T", _dp),
                 ("work", _dp)]
                + [(k, ctypes.c_double) for k in ("T0", "Tin", "w_d", "zeta_dt", "J", "res", "J0")]
                + [(k, ctypes.c_int) for k in ("m", "mode", "max_iter", "kmax", "iters", "status")])


def _compiler() -> str:
    for cand in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cand and shutil.which(cand):
            return shutil.which(cand)
    raise ImportError("no C compiler found (set $CC or install gcc)")


def _cache_dirs():
    env = os.environ.get("BTMS_FASTNMPC_CACHE")
    if env:
        yield Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    yield Path(xdg) / "btms-hil"
    yield Path(tempfile.gettempdir()) / f"btms-hil-{os.getuid() if hasattr(os, 'getuid') else 'user'}"


def build(verbose: bool = False) -> Path:
    """Compile the kernel if its cached build is missing; return the library path."""
    if not _SRC.is_file():
        raise ImportError(f"{_SRC} is missing (package installed without its C source)")
    src = _SRC.read_bytes()
    key = hashlib.sha256(src + " ".join(_CFLAGS).encode() + platform.machine().encode()).hexdigest()[:16]
    name = f"libfastnmpc-{key}.so"
    errors = []
    for d in _cache_dirs():
        lib = d / name
        if lib.is_file():
            return lib
        try:
            d.mkdir(parents=True, exist_ok=True)
            cc = _compiler()
            fd, tmp = tempfile.mkstemp(prefix=name, suffix=".tmp", dir=d)
            os.close(fd)
            cmd = [cc, *_CFLAGS, "-o", tmp, str(_SRC), "-lm"]
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
            if res.returncode != 0:
                os.unlink(tmp)
                raise ImportError(f"compiling {_SRC.name} failed: {' '.join(cmd)}\n{res.stderr}")
            if verbose:
                print(" ".join(cmd))
            os.replace(tmp, lib)
            return lib
        except (OSError, subprocess.SubprocessError) as exc:
            errors.append(f"{d}: {exc}")
    raise ImportError("cannot build the fast NMPC kernel: " + "; ".join(errors))


def load():
    global _lib
    if _lib is None:
        lib = ctypes.CDLL(str(build()))
        lib.fn_work_size.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        lib.fn_work_size.restype = ctypes.c_int
        lib.fn_run.argtypes = [ctypes.POINTER(_Call)]
        lib.fn_run.restype = ctypes.c_int
        _lib = lib
    return _lib


class CKernel:
    """ctypes front of fastnmpc.c with the same ``run`` as fast_nmpc._PyKernel.

    All buffers are allocated once; a call copies the preview and the initial guess in,
    runs, and copies the results out (fresh arrays the caller may keep)."""

    name = "c"

    def __init__(self, prob, kmax: int = 64):
        self._lib = load()
        p = prob
        self._p = _Prob(n=p.n, nc=p.nc, adaptive=int(p.adaptive), pad_=0, dt=p.dt, lam=p.lam, gam=p.gam,
                        tref=p.temp_ref, ad_a=p.ad_a, ad_b=p.ad_b, tmin=p.temp_min, tmax=p.temp_max,
                        rho=p.rho, lb=p.lb, ub=p.ub, tol_u=p.tol_u, a2=p.params.a2, alpha=-p.params.a3,
                        m=p.params.m, hc=p.heat_coeff)
        self.n, self.nc = p.n, p.nc
        self._cur = np.zeros(p.n)
        self._u = np.zeros(3 * p.nc)
        self._uplan = np.zeros(p.n)
        self._T = np.zeros(p.n + 1)
        self._call = _Call(prob=ctypes.pointer(self._p), cur=self._cur.ctypes.data, u=self._u.ctypes.data,
                           uplan=self._uplan.ctypes.data, T=self._T.ctypes.data)
        self._alloc(kmax)
        self._callp = ctypes.byref(self._call)

    def _alloc(self, kmax):
        self._kmax = kmax
        self._work = np.zeros(self._lib.fn_work_size(self.n, self.nc, kmax))
        self._call.work = self._work.ctypes.data

    def run(self, mode, temp0, t_in, current, U, max_iter=0, kmax=0, w_d=0.0, zeta_dt=1.0):
        """mode 0: converged Newton, 1: one iteration, 2: C/GMRES step (U = u, v, mu), 3: evaluate.
        Returns (U, u_plan, temps, J, status, iterations, residual); after mode 2,
        ``last_j0`` is the cost of the (clipped) input plan before the step."""
        if kmax > self._kmax:
            self._alloc(kmax)
        m = min(current.size, self.n)
        self._cur[:m] = current[:m]
        k = U.size
        self._u[:k] = U
        c = self._call
        c.T0, c.Tin, c.m, c.mode, c.max_iter = temp0, t_in, m, mode, max_iter
        if mode == 2:
            c.kmax, c.w_d, c.zeta_dt = kmax, w_d, zeta_dt
        st = self._lib.fn_run(self._callp)
        self.last_j0 = c.J0
        return (self._u[:k].copy(), self._uplan.copy(), self._T.copy(), c.J, st, c.iters, c.res)
