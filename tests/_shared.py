"""Helpers more than one test file uses (fixtures wrapping them are in conftest.py).

``slowdown()`` is this machine's speed now against the idle 2-core machine the budgets were set
on: every wait, subprocess timeout, real-time factor and the VM's time budget is derived from it
(``budget(s)``, ``wait_until``, ``scaled_realtime_factor``), so a busy laptop, ``make test`` beside
two CPU burners or the ~20x slower VM guest gets proportionally longer, never a fixed wall-clock bet.
It is read at each use: the run queue per CPU is one system call; the calibration loop is timed
at a process's first use and again at a test's set-up when older than CALIBRATION_TTL_S
(conftest.py; never inside a test's body, where it would compete with a running rig), so load that
starts after the session did is seen too.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

#: wall seconds of _workload() on the idle reference machine (2-core x86, CPython 3.11+), best of 5
REFERENCE_S = 0.018
#: seconds a calibration stays current: re-timed (~0.1 s here, ~2 s in the VM guest) when older
CALIBRATION_TTL_S = 30.0


def _workload() -> float:
    t0 = time.perf_counter()
    acc = 0
    for i in range(200_000):
        acc += i * i % 7
    return time.perf_counter() - t0


def _calibrate() -> float:
    """The calibration loop's time against the reference now: the mean of 5 runs (the CPU share
    this process gets under CFS, integrated over ~0.1 s; a median of single slices can land on a
    lucky one beside two burners)."""
    return sum(_workload() for _ in range(5)) / 5 / REFERENCE_S


_calibration: tuple[float, float, float] | None = None      # (monotonic time measured, value, its cost in s)


def refresh_calibration(max_age_s: float = CALIBRATION_TTL_S, *, force: bool = False) -> float:
    """The calibration, timed again (``force``, or) if it is older than ``max_age_s`` and than 100
    times what it cost (at most 1 % of the run: ~0.1 s every 30 s here, ~2 s every 200 s in the VM
    guest)."""
    global _calibration
    now = time.monotonic()
    if force or _calibration is None or now - _calibration[0] > max(max_age_s, 100 * _calibration[2]):
        value = _calibrate()
        _calibration = (now, value, time.monotonic() - now)
    return _calibration[1]


def load_per_cpu() -> float:
    """The 1-minute run queue per CPU this process may use (a CPU-bound process runs that many
    times slower once it is above 1); 0 where the system does not say."""
    try:
        return os.getloadavg()[0] / max(len(os.sched_getaffinity(0)), 1)
    except (OSError, AttributeError):
        return 0.0


def slowdown() -> float:
    """>= 1: how many times slower than the reference this process runs now (BTMS_TEST_SLOWDOWN
    overrides): the larger of the last calibration (:func:`refresh_calibration`; timed here only
    the first time) and the run queue per CPU (load average / CPUs, read at each call)."""
    env = os.environ.get("BTMS_TEST_SLOWDOWN")
    if env:
        return max(1.0, float(env))
    return max(1.0, _calibration[1] if _calibration else refresh_calibration(), load_per_cpu())


def slowdown_now() -> float:
    """:func:`slowdown` with the calibration loop timed again now (~0.1 s here, ~2 s in the VM guest)."""
    if not os.environ.get("BTMS_TEST_SLOWDOWN"):
        refresh_calibration(force=True)
    return slowdown()


#: the guest slowdown at which the vcan tests' rig runs (0.1 s plant step) go at 1x: the idle VM
#: guest (1 vCPU under TCG) measures ~20, where 1x already overran 10-20 % of the steps and 2x every
#: one (tests/data/vcan_canutils.yaml); at host load 11 it measured 48 and a 1x run collapsed (the
#: ECU sampled every 6 s); at load 6-9, started at 1x, run-hil's ECU skipped one of 31 samples.
#: Hence 15: the idle guest runs them at 0.75x, a busier one slower still
GUEST_REALTIME_SLOWDOWN = 15.0


def realtime_factor_now(at_1x: float = GUEST_REALTIME_SLOWDOWN) -> float:
    """The real-time factor for a rig run in the VM guest that gives it as much CPU per plant
    second as it had at slowdown ``at_1x``: 1.0 there or faster, proportionally slower below (the
    schema's floor 0.1). The tests judge those runs in plant time, so their bounds hold at any
    factor; a busy machine (make test beside two CPU burners) gets a longer run instead of a
    collapsed one."""
    return scaled_realtime_factor(1.0, at_1x, slowdown_now())


def scaled_realtime_factor(rtf: float, at_slowdown: float = 1.0, now: float | None = None) -> float:
    """``rtf`` (set where the machine ran at ``at_slowdown``: 1 = the idle reference host) scaled
    down by this machine's speed ``now`` (default: slowdown() at the call), floor 0.1."""
    now = slowdown() if now is None else now
    return float(f"{max(0.1, rtf * min(1.0, at_slowdown / now)):.3g}")


def budget(seconds: float) -> float:
    """A time budget set on the idle reference machine, scaled to this one now."""
    return seconds * slowdown()


def wait_until(cond, seconds: float, poll_s: float = 0.05):
    """Poll ``cond()`` until it is truthy or ``budget(seconds)`` has passed; its last value."""
    deadline = time.monotonic() + budget(seconds)
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(poll_s)
    return cond()


def pace(t0: float, i: int, period_wall_s: float) -> None:
    """Sleep until period ``i`` of a schedule started at ``t0`` (time.monotonic): a test acting as
    a node keeps its frame rate on average, a late wake-up is not added to every later period."""
    time.sleep(max(0.0, t0 + i * period_wall_s - time.monotonic()))


def btms(*args, timeout: float = 60, **kw) -> subprocess.CompletedProcess:
    """The ``btms`` command line in a fresh interpreter (the installed entry point's code path),
    from the project root, no stdin; ``timeout`` in reference seconds (scaled by slowdown())."""
    if "input" not in kw:
        kw.setdefault("stdin", subprocess.DEVNULL)
    return subprocess.run([sys.executable, "-m", "btms_hil.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=budget(timeout), **kw)


def udds_like_current(n: int = 1369, seed: int = 7, scale: float = 0.55) -> np.ndarray:
    """Stop-and-go cell current (A): ramps to 60-150 A, cruise 15-45 A, regen, idle;
    scale 0.55 gives ~21 A RMS (a rule-based fan at 24 m/s then cycles ~50 % duty)."""
    rng = np.random.default_rng(seed)
    out: list[float] = []
    while len(out) < n:
        out += list(np.linspace(0.0, rng.uniform(60, 150), int(rng.integers(8, 20))))
        out += [rng.uniform(15, 45)] * int(rng.integers(15, 60))
        out += [-rng.uniform(20, 60)] * int(rng.integers(6, 12))
        out += [0.0] * int(rng.integers(10, 40))
    return scale * np.array(out[:n])


def rig_scenario(tmp_path: Path, name: str = "rig", *, duration_s: float = 40.0, initial_temp_c: float = 35.5,
                 controller: str = "{type: rule_based, v_max_mps: 24.0}", rtf: float = 1.0,
                 interface: str = "virtual", channel: str = "unused", step_s: float = 0.01) -> Path:
    """A short UDDS rig scenario file (high-fidelity plant, rule-based ECU by default)."""
    path = tmp_path / f"{name}.yaml"
    path.write_text(f"""name: {name}
platform: phev
cycle: udds
duration_s: {duration_s}
plant: {{model: high_fidelity, cabin_temp_c: 25.0, initial_temp_c: {initial_temp_c}, initial_soc: 0.85,
        step_s: {step_s}}}
controller: {controller}
rig: {{interface: {interface}, channel: {channel}, realtime_factor: {rtf}}}
""")
    return path


if __name__ == "__main__":        # `python tests/_shared.py 1800`: a budget scaled to this machine now
    print(int(budget(float(sys.argv[1]) if len(sys.argv) > 1 else 1.0)))
