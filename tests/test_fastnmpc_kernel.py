"""Hygiene of the compiled fast-NMPC kernel (ecu_ctrl/_fastnmpc): strict build, workspace
bounds, and the C-vs-Python agreement checks of test_fast_nmpc.py under ASan + UBSan.

The pure-Python kernel stays the reference; these tests are about the C side not reading
or writing outside what Python hands it."""
from __future__ import annotations

import ctypes
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _shared import budget

from btms_schema.errors import SolverError
from ecu_ctrl.control_model import ControlModelParams
from ecu_ctrl.fast_nmpc import FastNmpc
from ecu_ctrl.nmpc_config import NmpcConfig

ROOT = Path(__file__).resolve().parents[1]
CC = shutil.which(os.environ.get("CC") or "") or shutil.which("cc") or shutil.which("gcc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler: the pure-Python kernel is the only backend")
PARAMS = ControlModelParams()


def _kernel(solver="fast", horizon=30):
    ctrl = FastNmpc(NmpcConfig(horizon=horizon, lam=10.0, gam=0.001, v_max_mps=24.0, solver=solver), PARAMS,
                    backend="c")
    return ctrl, ctrl._kernel


@needs_cc
def test_kernel_source_compiles_warning_free_under_the_strict_flags(tmp_path):
    """The flags the cache build uses include -Werror, so a warning is a build failure;
    -Wextra -Wpedantic on top is the stricter check a reviewer would run."""
    import ecu_ctrl._fastnmpc as fk
    assert {"-Wall", "-Wextra", "-Werror"} <= set(fk._CFLAGS)
    res = subprocess.run([CC, *fk._CFLAGS, "-Wpedantic", "-o", str(tmp_path / "k.so"), str(fk._SRC), "-lm"],
                         capture_output=True, text=True)
    assert res.returncode == 0 and "warning" not in res.stderr, res.stderr


@needs_cc
@pytest.mark.parametrize("solver", ["fast", "cgmres"])
def test_too_small_workspace_is_refused_by_the_c_side_before_any_write(solver):
    """fn_run gets the workspace length: one double short, it returns FN_BAD_WORK and leaves
    the buffer untouched (without the check it would carve and write past work_len)."""
    import ecu_ctrl._fastnmpc as fk
    ctrl, k = _kernel(solver)
    mode, kmax = (2, ctrl.gmres_kmax) if solver == "cgmres" else (0, 0)
    need = k.work_needed(mode, kmax)
    buf = np.full(need, 7.0)
    call = fk._Call.from_buffer_copy(k._call)
    call.work, call.work_len = buf.ctypes.data, need - 1
    k._cur[:] = 40.0
    k._u[:] = ctrl._cg_init(np.full(k.nc, 10.0)) if mode == 2 else np.full(3 * k.nc, 10.0)
    call.T0, call.Tin, call.m, call.mode, call.max_iter, call.kmax = 30.0, 25.0, k.n, mode, 50, kmax
    assert k._lib.fn_run(ctypes.byref(call)) == fk.FN_BAD_WORK
    assert np.all(buf == 7.0)
    call.work_len = need                                     # exactly enough: it runs
    assert k._lib.fn_run(ctypes.byref(call)) in (0, 2)
    assert not np.all(buf == 7.0)


@needs_cc
def test_too_small_workspace_raises_solver_error_not_an_overrun():
    ctrl, k = _kernel("fast")
    k._set_work(np.zeros(k.work_needed(0, 0) - 1))
    with pytest.raises(SolverError, match="workspace"):
        ctrl.solve(30.0, 25.0, np.full(30, 40.0))


@needs_cc
def test_c_side_check_raises_solver_error_when_python_passes_a_short_length():
    """The C check stands on its own: a workspace whose declared length is short (the
    array itself is big enough, so the Python check passes) is refused by fn_run."""
    ctrl, k = _kernel("fast")
    k._call.work_len = k.work_needed(0, 0) - 1
    with pytest.raises(SolverError, match="refused"):
        ctrl.solve(30.0, 25.0, np.full(30, 40.0))


def _libasan() -> str | None:
    if CC is None:
        return None
    out = subprocess.run([CC, "-print-file-name=libasan.so"], capture_output=True, text=True).stdout.strip()
    return out if out and os.path.isabs(out) and os.path.exists(out) else None


AGREEMENT = ["tests/test_fast_nmpc.py::test_c_and_python_kernels_agree",
             "tests/test_fast_nmpc.py::test_c_and_python_cgmres_steps_agree",
             "tests/test_fastnmpc_kernel.py::test_too_small_workspace_is_refused_by_the_c_side_before_any_write"]

# the child: the agreement checks under pytest, then which kernel library it really loaded
_CHILD = """
import sys, pytest
rc = pytest.main(["-q", "-s", "-p", "no:cacheprovider", *sys.argv[1:]])
import ecu_ctrl._fastnmpc as fk
print("FASTNMPC_LIB", fk.lib_path)
sys.exit(int(rc))
"""


def run_sanitized(tests, tmp: Path):
    """ASan reports go to files (log_path), UBSan's to stderr (the child runs pytest -s)."""
    env = dict(os.environ, LD_PRELOAD=_libasan(), BTMS_FASTNMPC_SANITIZE="1", BTMS_FASTNMPC_CACHE=str(tmp),
               # CPython leaks by design; a finding ends the process with a distinct status
               ASAN_OPTIONS=f"detect_leaks=0:exitcode=86:log_path={tmp / 'asan'}",
               UBSAN_OPTIONS=f"halt_on_error=1:print_stacktrace=1:exitcode=87:log_path={tmp / 'ubsan'}")
    return subprocess.run([sys.executable, "-c", _CHILD, *tests], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=budget(900))


def sanitizer_reports(tmp: Path, res) -> str:
    files = "".join(f.read_text(errors="replace") for f in sorted(tmp.glob("*san.*")))
    lines = [line for line in res.stderr.splitlines() if "Sanitizer" in line or "runtime error:" in line]
    return files + "\n".join(lines)


@pytest.mark.skipif(_libasan() is None, reason="no ASan runtime (gcc -print-file-name=libasan.so)")
@pytest.mark.slow
def test_c_python_agreement_under_address_and_undefined_sanitizers(tmp_path):
    """The agreement checks in a subprocess against the -fsanitize=address,undefined build:
    any report (out-of-bounds access, signed overflow, misaligned load...) fails it."""
    res = run_sanitized(AGREEMENT, tmp_path)
    out = res.stdout + res.stderr
    reports = sanitizer_reports(tmp_path, res)
    assert not reports, reports[:4000]
    assert res.returncode == 0, out[-4000:]
    passed = re.search(r"(\d+) passed", res.stdout)
    assert passed and int(passed.group(1)) >= len(AGREEMENT) and "failed" not in res.stdout, out[-4000:]
    lib = [line.split(" ", 1)[1] for line in res.stdout.splitlines() if line.startswith("FASTNMPC_LIB ")]
    assert lib and Path(lib[0]).name.startswith("libfastnmpc-asan-") and Path(lib[0]).parent == tmp_path, out


@pytest.mark.skipif(_libasan() is None, reason="no ASan runtime (gcc -print-file-name=libasan.so)")
def test_sanitized_build_needs_the_preloaded_runtime_and_says_so(tmp_path):
    """Without LD_PRELOAD the sanitized library would abort the process; load() refuses
    with an ImportError instead, and backend 'c' turns it into a clear error."""
    code = ("import ecu_ctrl._fastnmpc as fk\n"
            "try:\n    fk.load()\nexcept ImportError as e:\n    print('REFUSED', e)\n")
    env = dict(os.environ, BTMS_FASTNMPC_SANITIZE="1", BTMS_FASTNMPC_CACHE=str(tmp_path))
    env.pop("LD_PRELOAD", None)
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=budget(120))
    assert "REFUSED" in res.stdout and "LD_PRELOAD" in res.stdout, res.stdout + res.stderr
