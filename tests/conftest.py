"""Shared fixtures and the suite's time budget.

The budget (README "Tests"): ``make check`` runs every test not marked ``slow`` or ``vcan`` and
must stay under 2 min; ``make test`` runs everything (host with 2 workers beside the VM suite).
A test that takes more than SLOW_S seconds here (scaled by this machine's speed now) is marked
``@pytest.mark.slow`` with a reason in its docstring; the summary lists unmarked ones that did
not keep to it. Expensive set-ups are fixtures scoped to the module or the session, built once.
"""
from __future__ import annotations

import pytest
from _shared import btms as _btms
from _shared import load_per_cpu, refresh_calibration
from _shared import slowdown as _slowdown

#: seconds (on the idle reference machine) a test may take without the slow mark
SLOW_S = 2.0


def pytest_report_header(config):
    return (f"btms: machine slowdown {_slowdown():.2f}x against the reference, load per CPU {load_per_cpu():.2f} "
            f"(timeouts, waits and real-time factors scale with it, re-measured as the run goes)")


def pytest_runtest_setup(item):
    """The calibration loop re-timed between tests when it is stale (tests/_shared: never inside a
    test's body, where it would compete with a running rig)."""
    refresh_calibration()


@pytest.fixture
def slowdown() -> float:
    """How many times slower than the reference this machine runs now (>= 1), at the test's start."""
    return _slowdown()


@pytest.fixture
def btms():
    """Run the ``btms`` command line: ``btms("mil", path, "--quiet")`` -> CompletedProcess."""
    return _btms


_over_budget: list[tuple[str, float]] = []


def pytest_runtest_logreport(report):
    if report.when == "call" and report.passed and "slow" not in report.keywords:
        if report.duration > SLOW_S * _slowdown():
            _over_budget.append((report.nodeid, report.duration))


def pytest_terminal_summary(terminalreporter):
    if _over_budget:
        terminalreporter.section("tests over the fast budget (mark them slow or make them faster)")
        for nodeid, d in sorted(_over_budget, key=lambda x: -x[1]):
            terminalreporter.write_line(f"{d:7.1f} s  {nodeid}")
