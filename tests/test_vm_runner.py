"""launch_scripts/vcan-vm for real: the throw-away qemu VM that gives tests a SocketCAN vcan0 (issue 5).

Every test boots the VM (about 4 s under TCG on this host; python in the guest is ~20x slower than
on the host). The module fixture runs the idempotent set-up first: instant when it is done, about a
minute on a fresh machine (apt-get, kernel download). Nothing here is mocked: exit status, cwd,
environment, shares, vcan0 and the python-can exchange are observed from inside the guest.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from _shared import budget

ROOT = Path(__file__).resolve().parents[1]
RUNNER = ROOT / "launch_scripts" / "vcan-vm"
SETUP = ROOT / "launch_scripts" / "vm" / "setup.sh"

pytestmark = pytest.mark.skipif(
    os.environ.get("VCANVM_GUEST") == "1",
    reason="runs the VM from the host; inside the guest vcan-vm would only exec the command",
)


@pytest.fixture(scope="module", autouse=True)
def vm_ready() -> None:
    proc = subprocess.run([str(SETUP)], capture_output=True, text=True, timeout=budget(900))
    assert proc.returncode == 0, f"{SETUP} failed:\n{proc.stdout}\n{proc.stderr}"


def run_vm(*cmd: str, timeout_s: float = 120, env: dict | None = None, cwd: Path = ROOT,
           runner_args: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    """The command in the VM; ``timeout_s`` in reference seconds, scaled by the host's speed now
    (tests/_shared.budget) into vcan-vm's --timeout (``runner_args`` may set its own) and ours:
    qemu is killed 60 s after that, boot and set-up are in the last term."""
    inner_s = max(1, round(budget(timeout_s)))
    return subprocess.run(
        [str(RUNNER), "--timeout", str(inner_s), *runner_args, "--", *cmd], capture_output=True, text=True,
        cwd=cwd, env=env, timeout=inner_s + 60 + budget(30), stdin=subprocess.DEVNULL,
    )


def describe(proc: subprocess.CompletedProcess) -> str:
    return f"exit {proc.returncode}\n--- guest stdout ---\n{proc.stdout}\n--- stderr ---\n{proc.stderr}"


@pytest.mark.slow
def test_exit_status_cwd_env_and_shares() -> None:
    """Status 7 comes back; the guest sees our cwd and exact env; project writes reach the host,
    writes elsewhere stay in guest RAM (the host root is read-only under an overlay)."""
    tag = uuid.uuid4().hex
    marker = "it's \"quoted\" $HOME `x`\nsecond line"
    project_file = ROOT / ".cache" / f"vm-test-{tag}"
    project_file.parent.mkdir(exist_ok=True)     # a fresh clone has no .cache until make test makes it
    outside_file = Path("/var/tmp") / f"vm-test-{tag}"
    env = dict(os.environ, VM_TEST_MARKER=marker)
    script = (
        'printf "cwd=%s\\n" "$PWD"; printf "marker=%s|end\\n" "$VM_TEST_MARKER"; '
        'printf "path=%s\\n" "$PATH"; echo "$VM_TEST_TAG" > "$1"; echo x > "$2"; exit 7'
    )
    env["VM_TEST_TAG"] = tag
    cwd = ROOT / "launch_scripts"
    try:
        proc = run_vm("sh", "-c", script, "sh", str(project_file), str(outside_file),
                      env=env, cwd=cwd)
        assert proc.returncode == 7, describe(proc)
        assert f"cwd={cwd}\n" in proc.stdout, describe(proc)
        assert f"marker={marker}|end\n" in proc.stdout, describe(proc)
        assert f"path={os.environ['PATH']}\n" in proc.stdout, describe(proc)
        assert project_file.read_text() == tag + "\n"
        assert not outside_file.exists(), "a write outside the project leaked to the host root"
    finally:
        project_file.unlink(missing_ok=True)


@pytest.mark.slow
def test_vcan0_is_up_and_can_utils_exchange_a_frame() -> None:
    """vcan0/vcan1 exist and are UP; candump (can-utils) receives what cansend puts on vcan0; the
    real host-has-vcan probe agrees inside the guest."""
    script = r"""
ip -details link show vcan0; ip link show vcan1
candump -L -n 1 vcan0 > /run/candump.log & pid=$!
i=0
while kill -0 $pid 2>/dev/null && [ $i -lt 100 ]; do cansend vcan0 123#DEADBEEF; sleep 0.2; i=$((i+1)); done
wait $pid; echo "candump_rc=$?"; cat /run/candump.log
VCANVM_GUEST= "$1" --quiet; echo "host_has_vcan_rc=$?"
"""
    proc = run_vm("sh", "-c", script, "sh", str(ROOT / "launch_scripts" / "vm" / "host-has-vcan"))
    assert proc.returncode == 0, describe(proc)
    for dev in ("vcan0", "vcan1"):
        line = re.search(rf"^\d+: {dev}: <([A-Z_,]+)>.*$", proc.stdout, re.M)
        assert line, describe(proc)
        assert "UP" in line.group(1).split(",") and "LOWER_UP" in line.group(1).split(","), line.group(0)
    assert "link/can" in proc.stdout and re.search(r"^\s+vcan\b", proc.stdout, re.M), describe(proc)
    assert "candump_rc=0" in proc.stdout, describe(proc)
    assert re.search(r"^\(\d+\.\d+\) vcan0 123#DEADBEEF$", proc.stdout, re.M), describe(proc)
    assert "host_has_vcan_rc=0" in proc.stdout, describe(proc)


# Echo process: answers every PING (0x100) with a PONG (0x101) carrying the same data, until STOP.
ECHO_PY = r"""
import json, sys, time, can
bus = can.Bus(interface="socketcan", channel="vcan0")
n, max_skew_s, last_ts, backwards, channel = 0, 0.0, 0.0, 0, None
deadline = time.monotonic() + float(sys.argv[1])          # 150 reference seconds, scaled by the host
while time.monotonic() < deadline:
    m = bus.recv(timeout=1.0)
    if m is None or m.arbitration_id not in (0x100, 0x7FF):
        continue
    if m.arbitration_id == 0x7FF:
        break
    bus.send(can.Message(arbitration_id=0x101, data=m.data, is_extended_id=False))
    n += 1
    max_skew_s = max(max_skew_s, abs(time.time() - m.timestamp))
    backwards += m.timestamp < last_ts
    last_ts, channel = m.timestamp, m.channel
bus.shutdown()
print("ECHO " + json.dumps({"echoed": n, "max_skew_s": max_skew_s, "backwards": backwards,
                            "channel": channel}))
"""

# Ping process: N ping-pongs; round trip = PONG's kernel rx timestamp - own PING's loopback stamp.
PING_PY = r"""
import json, sys, time, can
n_frames, wait_s = int(sys.argv[1]), float(sys.argv[2])
bus = can.Bus(interface="socketcan", channel="vcan0", receive_own_messages=True)
def ping(data, wait_s):
    bus.send(can.Message(arbitration_id=0x100, data=data, is_extended_id=False))
    own = echo = None
    end = time.monotonic() + wait_s
    while echo is None and time.monotonic() < end:
        m = bus.recv(timeout=max(0.0, end - time.monotonic()))
        if m is None:
            break
        if bytes(m.data) == data:
            own = m if m.arbitration_id == 0x100 else own
            echo = m if m.arbitration_id == 0x101 else echo
    return own, echo
warmups = 0
while warmups < 100 and ping(b"warm%03d" % warmups, wait_s / 2)[1] is None:  # echo still starting
    warmups += 1
rtt_s, lost = [], 0
for seq in range(n_frames):
    own, echo = ping(seq.to_bytes(4, "little"), wait_s)
    if own is None or echo is None:
        lost += 1
    else:
        rtt_s.append(echo.timestamp - own.timestamp)
bus.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
bus.shutdown()
print("PING " + json.dumps({"sent": n_frames, "lost": lost, "warmups": warmups, "rtt_s": rtt_s}))
"""


@pytest.mark.slow
def test_python_can_round_trip_between_two_processes() -> None:
    """Two python-can processes on socketcan vcan0: 500 ping-pongs, none lost, bus timestamps sane.
    A ping waits 1 s for its pong on the idle reference host, scaled by the speed now (make test at
    host load 6-9 once counted a pong that came after a fixed 1 s as lost: 501 echoed, 1 lost);
    the latency bounds (skew, round trip) likewise."""
    n_frames = 500
    env = dict(os.environ, VM_ECHO_PY=ECHO_PY, VM_PING_PY=PING_PY, VM_PY=sys.executable)
    # Results go to files first so the two processes' output cannot interleave on the console.
    script = (
        f'"$VM_PY" -c "$VM_ECHO_PY" {budget(150):.0f} > /run/echo.out 2>&1 & e=$!; '
        f'"$VM_PY" -c "$VM_PING_PY" {n_frames} {budget(1.0):.1f} > /run/ping.out 2>&1; p=$?; wait $e; e=$?; '
        'cat /run/echo.out /run/ping.out; exit $((p + e))'
    )
    started = time.monotonic()
    proc = run_vm("sh", "-c", script, env=env, timeout_s=170)
    wall_s = time.monotonic() - started
    assert proc.returncode == 0, describe(proc)
    echo = json.loads(re.search(r"^ECHO (.*)$", proc.stdout, re.M).group(1))
    ping = json.loads(re.search(r"^PING (.*)$", proc.stdout, re.M).group(1))
    rtt_s = sorted(ping["rtt_s"])

    assert ping["lost"] == 0 and len(rtt_s) == n_frames, describe(proc)
    # The echo saw every measured ping plus the warm-up pings that it answered.
    assert n_frames <= echo["echoed"] <= n_frames + ping["warmups"] + 1
    assert echo["channel"] == "vcan0" and echo["backwards"] == 0
    # Bus timestamps are the kernel's wall-clock receive times: close to time.time() at recv().
    assert echo["max_skew_s"] < budget(1.0)
    p50_s, p99_s = rtt_s[len(rtt_s) // 2], rtt_s[int(0.99 * len(rtt_s))]
    assert 0.0 < rtt_s[0] <= p50_s <= p99_s < budget(0.5)
    print(f"\nvcan-vm python-can round trip over {n_frames} frames: p50 {p50_s * 1e3:.2f} ms, "
          f"p99 {p99_s * 1e3:.2f} ms, max {rtt_s[-1] * 1e3:.2f} ms; wall {wall_s:.1f} s")


@pytest.mark.slow
def test_inner_timeout_stops_the_command_and_exits_124() -> None:
    started = time.monotonic()
    proc = run_vm("sh", "-c", "trap '' TERM; echo started; sleep 300", runner_args=("--timeout", "2"))
    elapsed_s = time.monotonic() - started
    assert proc.returncode == 124, describe(proc)
    assert "started" in proc.stdout and "timed out after 2 s" in proc.stderr, describe(proc)
    # 2 s budget + 5 s TERM-to-KILL grace + boot (reference seconds, scaled); below the outer 62 s kill of qemu.
    assert elapsed_s < min(budget(40), 62), f"took {elapsed_s:.1f} s"


def test_missing_setup_and_bad_arguments_exit_2_with_a_hint(tmp_path: Path) -> None:
    env = dict(os.environ, BTMS_VM_CACHE=str(tmp_path / "empty-cache"))
    proc = run_vm("true", env=env)
    assert proc.returncode == 2 and "setup.sh" in proc.stderr and "empty-cache" in proc.stderr, describe(proc)
    proc = run_vm("true", runner_args=("--mem", "64"))
    assert proc.returncode == 2 and "256..16384" in proc.stderr, describe(proc)
    proc = run_vm("true", runner_args=("--timeout", "soon"))
    assert proc.returncode == 2 and "1..86400" in proc.stderr, describe(proc)


INSIDE_TESTS = '''
import pytest

@pytest.mark.vcan
def test_vcan0_up_inside():
    flags = int(open("/sys/class/net/vcan0/flags").read(), 16)
    assert flags & 0x1, "IFF_UP"

def test_not_vcan_marked_is_deselected():
    raise AssertionError("pytest-vcan ran a test without the vcan marker")
'''


@pytest.mark.slow
def test_pytest_vcan_runs_only_vcan_marked_tests_where_vcan0_exists() -> None:
    """launch_scripts/vm/pytest-vcan picks host or VM by itself and adds -m vcan."""
    folder = ROOT / ".cache" / f"vm-selftest-{uuid.uuid4().hex}"
    folder.mkdir(parents=True)
    try:
        (folder / "test_inside_vm.py").write_text(INSIDE_TESTS)
        proc = subprocess.run(
            [str(ROOT / "launch_scripts" / "vm" / "pytest-vcan"), "--timeout", f"{budget(120):.0f}",
             str(folder / "test_inside_vm.py"), "-q", "-p", "no:cacheprovider"],
            capture_output=True, text=True, cwd=ROOT, timeout=budget(240), stdin=subprocess.DEVNULL,
            env=dict(os.environ, BTMS_PYTHON=sys.executable),
        )
    finally:
        for path in folder.rglob("*"):
            if path.is_file():
                path.unlink()
        for path in sorted(folder.rglob("*"), reverse=True):
            path.rmdir()
        folder.rmdir()
    assert proc.returncode == 0, describe(proc)
    assert re.search(r"^1 passed, 1 deselected", proc.stdout, re.M), describe(proc)
