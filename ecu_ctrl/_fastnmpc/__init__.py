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
         "a2", "alpha", "m")]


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
        dp, ip = ctypes.c_void_p, ctypes.POINTER(ctypes.c_int)
        dbl = ctypes.c_double
        lib.fn_work_size.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        lib.fn_work_size.restype = ctypes.c_int
        lib.fn_newton.argtypes = [ctypes.POINTER(_Prob), dbl, dbl, dp, dp, dp, ctypes.POINTER(dbl),
                                  ctypes.c_int, ctypes.c_int, dp, ip]
        lib.fn_newton.restype = ctypes.c_int
        lib.fn_cgmres.argtypes = [ctypes.POINTER(_Prob), dbl, dbl, dp, dp, dp, ctypes.c_int, dbl, dbl,
                                  dp, ip, ctypes.POINTER(dbl)]
        lib.fn_cgmres.restype = ctypes.c_int
        _lib = lib
    return _lib


class CKernel:
    """ctypes front of fastnmpc.c with the same methods as fast_nmpc._PyKernel."""

    name = "c"

    def __init__(self, prob, kmax_cap: int = 64):
        self._lib = load()
        p = prob
        self._p = _Prob(n=p.n, nc=p.nc, adaptive=int(p.adaptive), pad_=0, dt=p.dt, lam=p.lam, gam=p.gam,
                        tref=p.temp_ref, ad_a=p.ad_a, ad_b=p.ad_b, tmin=p.temp_min, tmax=p.temp_max,
                        rho=p.rho, lb=p.lb, ub=p.ub, tol_u=p.tol_u, a2=p.params.a2, alpha=-p.params.a3,
                        m=p.params.m)
        self._pp = ctypes.byref(self._p)
        self.n, self.nc = p.n, p.nc
        self._kmax_cap = kmax_cap
        self._work = np.zeros(self._lib.fn_work_size(p.n, p.nc, kmax_cap))
        self._wp = self._work.ctypes.data
        self._J = ctypes.c_double()
        self._it = ctypes.c_int()
        self._res = ctypes.c_double()

    def newton(self, temp0, t_in, heat, u0, max_iter, one_iteration):
        heat = np.ascontiguousarray(heat, dtype=float)
        u = np.array(u0, dtype=float)                    # own copy, solved in place
        temps = np.empty(self.n + 1)
        st = self._lib.fn_newton(self._pp, temp0, t_in, heat.ctypes.data, u.ctypes.data, temps.ctypes.data,
                                 ctypes.byref(self._J), int(max_iter), int(bool(one_iteration)), self._wp,
                                 ctypes.byref(self._it))
        return u, temps, self._J.value, st, self._it.value

    def cgmres(self, temp0, t_in, heat, U, kmax, w_d, zeta_dt):
        if kmax > self._kmax_cap:
            self._kmax_cap = kmax
            self._work = np.zeros(self._lib.fn_work_size(self.n, self.nc, kmax))
            self._wp = self._work.ctypes.data
        heat = np.ascontiguousarray(heat, dtype=float)
        Un = np.array(U, dtype=float)
        temps = np.empty(self.n + 1)
        st = self._lib.fn_cgmres(self._pp, temp0, t_in, heat.ctypes.data, Un.ctypes.data, temps.ctypes.data,
                                 int(kmax), float(w_d), float(zeta_dt), self._wp, ctypes.byref(self._it),
                                 ctypes.byref(self._res))
        if st != 0:
            return U, None, st, self._it.value, float("inf")
        return Un, temps, st, self._it.value, self._res.value
