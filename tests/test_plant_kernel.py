"""The compiled plant step (plant_sim/_plantkernel) against the Python model it mirrors.

The Python model is the reference: whole cycles at the rig's step with the fan switching on
and off (forced convection, the blend zones, the fan-off branch), charge and discharge maps,
the temperature clamp, both parameter sets, must agree to round-off; where the Python model
raises, the plant with the kernel raises the same error and its state is untouched.  The same
agreement checks run again against the ASan + UBSan build."""
from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from _shared import budget
from test_fastnmpc_kernel import CC, _libasan, needs_cc, sanitizer_reports

from btms_schema import ConfigError
from plant_sim.config import PlantConfig
from plant_sim.drive_cycles import DriveCycle
from plant_sim.plant import PhevPlant

ROOT = Path(__file__).resolve().parents[1]
FIELDS = ("temp_c", "soc", "joule_energy_j", "transferred_energy_j")
US06 = DriveCycle.load("us06")


def _pair(**cfg):
    c = PhevPlant(PlantConfig(kernel="c", **cfg), US06)
    py = PhevPlant(PlantConfig(kernel="python", **cfg), US06)
    assert (c.kernel, py.kernel) == ("c", "python")
    return c, py


def _fan(k: int) -> float:
    """Off for 20 s in every 60 s, else a ramp 0.5..120 m/s: Re sweeps the bank's bands and
    blend zones, and V = 0 takes the fan-off branch."""
    t = k * 0.01 % 60.0
    return 0.0 if t < 20.0 else 0.5 + 3.0 * (t - 20.0)


def _worst_rel(c, py) -> float:
    return max(abs(getattr(c, f) - getattr(py, f)) / max(abs(getattr(py, f)), 1e-300) for f in FIELDS)


@needs_cc
@pytest.mark.parametrize("parameters, extra", [
    ("public", {}),
    ("thesis", {}),                                   # nusselt_factor 0.76, no natural path with the fan on
    ("public", {"resistance_factor": 2.0, "initial_temp_c": 45.0}),   # above the R_int map: clamped
    ("thesis", {"cabin_temp_c": 35.0, "initial_temp_c": 20.0}),       # module colder than its air
])
def test_whole_us06_at_10ms_agrees_with_the_python_model_to_round_off(parameters, extra):
    c, py = _pair(parameters=parameters, **extra)
    worst, n, hottest = 0.0, int(US06.duration_s / 0.01), -math.inf
    for k in range(n):
        v = _fan(k)
        hottest = max(hottest, py.temp_c)
        c.step(0.01, v)
        py.step(0.01, v)
        if k % 25 == 0:                 # every 0.25 s: finer costs time and finds nothing more
            worst = max(worst, _worst_rel(c, py))
    worst = max(worst, _worst_rel(c, py))
    assert worst <= 1e-13, worst
    assert c.cell.out_of_map_count == py.cell.out_of_map_count
    assert (c.cell.out_of_map_count > 0) == (hottest > c.cell.temp_range_c[1])   # the clamp counted
    # the run did something: the module moved and both branches ran
    assert abs(py.temp_c - py.cfg.initial_temp_c) > 0.1 and py.transferred_energy_j != 0.0


@needs_cc
def test_fan_off_branch_alone_matches_the_exact_first_order_step():
    """V = 0: C dT/dt = N R I^2 - (T - T_in)/R_th, so with no current T relaxes to T_in with
    tau = C R_th exactly (an independent calculation, not the Python model)."""
    c, _ = _pair(initial_temp_c=40.0, cabin_temp_c=25.0)
    th = c.thermal
    tau = th.heat_capacity_jpk * th.params.natural_resistance_kpw
    for _ in range(1000):
        c.step(0.1, 0.0, current_a=0.0)
    assert c.temp_c == pytest.approx(25.0 + 15.0 * math.exp(-100.0 / tau), rel=1e-12)


@needs_cc
@pytest.mark.parametrize("setup", ["hot_air", "nan_temp", "raise_mode"])
def test_where_the_python_model_raises_the_kernel_plant_raises_the_same_error(setup):
    c, py = _pair()
    if setup == "raise_mode":
        for p in (c, py):
            p.cell.temp_out_of_range = "raise"
            p._kernel = p._load_kernel(p.kernel)  # rebuild its parameters with the new mode
    for p in (c, py):
        p.temp_c = {"hot_air": 150.0, "nan_temp": float("nan"), "raise_mode": 50.0}[setup]
    kwargs = {"inlet_temp_c": 90.0} if setup == "hot_air" else {}
    with pytest.raises(Exception) as ref:                  # whatever the reference raises
        py.step(0.01, 24.0, **kwargs)
    before = [getattr(c, f) for f in FIELDS] + [c.time_s]
    with pytest.raises(type(ref.value)) as got:
        c.step(0.01, 24.0, **kwargs)
    assert str(got.value) == str(ref.value)
    after = [getattr(c, f) for f in FIELDS] + [c.time_s]
    assert [x for x in after if x == x] == [x for x in before if x == x]


def test_env_switch_forces_the_python_reference(monkeypatch):
    monkeypatch.setenv("BTMS_PLANT_KERNEL", "python")
    assert PhevPlant(PlantConfig(kernel="c"), US06).kernel == "python"
    assert PhevPlant(PlantConfig(model="autonomie"), US06).kernel == "python"
    monkeypatch.setenv("BTMS_PLANT_KERNEL", "fortran")
    with pytest.raises(ConfigError, match="allowed: auto, c, python"):
        PhevPlant(PlantConfig(), US06)


def test_without_a_compiler_auto_falls_back_to_python(monkeypatch, tmp_path):
    import plant_sim._plantkernel as pk
    monkeypatch.setattr(pk, "_lib", None)
    monkeypatch.setattr(pk, "_cache_dirs", lambda: iter([tmp_path]))
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.delenv("BTMS_PLANT_KERNEL", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.warns(RuntimeWarning, match="using the Python model"):
        plant = PhevPlant(PlantConfig(), US06)
    assert plant.kernel == "python"
    plant.step(0.01, 24.0)
    with pytest.raises(ConfigError, match="plant kernel 'c' is unavailable"):
        PhevPlant(PlantConfig(kernel="c"), US06)


@needs_cc
def test_kernel_source_compiles_warning_free_under_the_strict_flags(tmp_path):
    import plant_sim._plantkernel as pk
    assert {"-Wall", "-Wextra", "-Werror"} <= set(pk._CFLAGS)
    res = subprocess.run([CC, *pk._CFLAGS, "-Wpedantic", "-o", str(tmp_path / "k.so"), str(pk._SRC), "-lm"],
                         capture_output=True, text=True)
    assert res.returncode == 0 and "warning" not in res.stderr, res.stderr


_CHILD = """
import sys, pytest
rc = pytest.main(["-q", "-s", "-p", "no:cacheprovider", *sys.argv[1:]])
import plant_sim._plantkernel as pk
print("PLANTKERNEL_LIB", pk.lib_path)
sys.exit(int(rc))
"""


@pytest.mark.skipif(_libasan() is None, reason="no ASan runtime (gcc -print-file-name=libasan.so)")
def test_agreement_under_address_and_undefined_sanitizers(tmp_path):
    """The agreement and refusal checks in a subprocess against the -fsanitize=address,undefined
    build: any report (out-of-bounds read of a table, signed overflow...) fails it."""
    agree = "tests/test_plant_kernel.py::test_whole_us06_at_10ms_agrees_with_the_python_model_to_round_off"
    tests = [f"{agree}[public-extra0]", f"{agree}[thesis-extra1]",
             "tests/test_plant_kernel.py::test_where_the_python_model_raises_the_kernel_plant_raises_the_same_error",
             "tests/test_plant_kernel.py::test_fan_off_branch_alone_matches_the_exact_first_order_step"]
    env = dict(os.environ, LD_PRELOAD=_libasan(), BTMS_PLANTKERNEL_SANITIZE="1", BTMS_PLANTKERNEL_CACHE=str(tmp_path),
               ASAN_OPTIONS=f"detect_leaks=0:exitcode=86:log_path={tmp_path / 'asan'}",
               UBSAN_OPTIONS=f"halt_on_error=1:print_stacktrace=1:exitcode=87:log_path={tmp_path / 'ubsan'}")
    env.pop("BTMS_PLANT_KERNEL", None)
    res = subprocess.run([sys.executable, "-c", _CHILD, *tests], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=budget(900))
    out = res.stdout + res.stderr
    reports = sanitizer_reports(tmp_path, res)
    assert not reports, reports[:4000]
    assert res.returncode == 0, out[-4000:]
    passed = re.search(r"(\d+) passed", res.stdout)
    assert passed and int(passed.group(1)) >= 6 and "failed" not in res.stdout, out[-4000:]
    lib = [line.split(" ", 1)[1] for line in res.stdout.splitlines() if line.startswith("PLANTKERNEL_LIB ")]
    assert lib and Path(lib[0]).name.startswith("libplantkernel-asan-") and Path(lib[0]).parent == tmp_path, out
