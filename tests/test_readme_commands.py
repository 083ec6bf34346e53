"""Every command line in the README's shell blocks works as written, so the README cannot drift.

Each line of a ```bash block is classified: a `btms` line is parsed by its own command with
``BTMS_PARSE_ONLY`` (options, types and choices as the command sees them; a run would take
minutes) and its scenario or case names must resolve; the fast ones (`--version`, `scenarios`)
run for real; a launch script is run with a harmless payload or `--help`; the lines that need
vcan0, root or docker are checked for what exists here (the script, the compose file, the
scenario).  A line of no known kind fails the test: a new README command gets a rule here.
"""
from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
from pathlib import Path

import pytest
from _shared import budget

from btms_schema.args import PARSE_ONLY_ENV

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"^```(?:bash|sh)\n(.*?)^```", re.S | re.M)


def readme_commands() -> list[str]:
    lines = []
    for block in BLOCK.findall((ROOT / "README.md").read_text()):
        for line in block.splitlines():
            line = re.sub(r"\s+#\s.*$", "", line).strip()     # the comment column
            if line and not line.startswith("#"):
                lines.append(line)
    return lines


def _words(line: str) -> list[str]:
    """The line's words, optional parts ``[--quick]`` taken as given."""
    return [w.strip("[]") for w in shlex.split(line)]


def _run(argv, env=None, timeout=120):
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=budget(timeout),
                          env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}, stdin=subprocess.DEVNULL)


def _in_process(words: list[str], parse_only: bool) -> tuple[int, str]:
    """``btms WORDS`` in this process (no interpreter start per line): exit status and stdout."""
    import contextlib
    import io

    from btms_hil import cli

    out = io.StringIO()
    old = os.environ.get(PARSE_ONLY_ENV)
    if parse_only:
        os.environ[PARSE_ONLY_ENV] = "1"
    try:
        with contextlib.redirect_stdout(out):
            try:
                rc = cli.main(words)
            except SystemExit as exc:
                rc = exc.code
    finally:
        if old is None:
            os.environ.pop(PARSE_ONLY_ENV, None)
        else:
            os.environ[PARSE_ONLY_ENV] = old
    return rc, out.getvalue()


def _parse_only(words: list[str]) -> dict:
    rc, out = _in_process(words, parse_only=True)
    assert rc == 0 and out.strip(), (words, rc)
    return json.loads(out.strip().splitlines()[-1])["options"]


def _names_resolve(options: dict) -> None:
    """A scenario or case the line names exists (a packaged name or a file of the repository)."""
    from btms_hil.scenario import resolve_path
    from btms_hil.testcase import PACKAGED_DIR as CASES
    from btms_schema import ConfigError

    for key in ("scenario", "base"):
        value = options.get(key)
        for name in value if isinstance(value, list) else [value]:
            if name:
                try:
                    assert resolve_path(name).is_file(), name
                except ConfigError as exc:
                    raise AssertionError(str(exc)) from None
    for name in options.get("cases") or []:
        assert (CASES / f"{name}.yaml").is_file() or (ROOT / name).is_file(), name


def check_line(line: str) -> str:
    """Check one README line; returns how it was checked."""
    words = _words(line)
    if words[0] == "make":
        r = _run(["make", "-n", *words[1:]])              # the target exists (a dry run; the real one installs)
        assert r.returncode == 0, r.stderr
        return "make -n"
    if words[0] == ".venv/bin/btms":
        rest = words[1:]
        if rest in (["--version"], ["scenarios"]):
            rc, out = _in_process(rest, parse_only=False)
            assert rc == 0 and out.strip(), (rest, rc)
            return "run"
        _names_resolve(_parse_only(rest))
        return "parsed"
    if words[0] == "sudo":                                  # root and a kernel with vcan: the script is there
        script = ROOT / words[1]
        assert script.is_file() and os.access(script, os.X_OK), script
        assert _run(["bash", "-n", str(script)]).returncode == 0
        return "needs root"
    if words[0] == "launch_scripts/vcan-vm":                # a VM boot: its help, and the payload parsed
        assert _run([words[0], "--help"]).returncode == 0
        payload = words[words.index("--") + 1:]
        assert payload[0] == "launch_scripts/run-hil"          # a thin call of btms hil (checked in its test)
        _names_resolve(_parse_only(["hil", *payload[1:]]))
        return "needs the VM"
    if words[0] == "launch_scripts/netns-run":              # CMD: a harmless one
        argv = [w if w != "CMD" else "true" for w in words]
        r = _run(argv)
        assert r.returncode == 0 or (r.returncode == 2 and "cannot create a private network namespace"
                                     in r.stderr), (r.returncode, r.stderr)
        return "run"
    if "docker" in words:                                   # docker and vcan0: the compose file and scenario exist
        env = dict(w.split("=", 1) for w in words if "=" in w and not w.startswith("-"))
        assert (ROOT / "docker-compose.yml").is_file()
        if "SCENARIO" in env:
            assert (ROOT / env["SCENARIO"]).is_file(), env["SCENARIO"]
        return "needs docker"
    raise AssertionError(f"README line of no known kind (add a rule in {Path(__file__).name}): {line}")


def test_the_readme_has_its_command_lines():
    lines = readme_commands()
    assert lines[:2] == ["make demo", "make test"]           # the README's first two commands
    assert sum(line.startswith(".venv/bin/btms ") for line in lines) >= 15


@pytest.mark.parametrize("line", readme_commands())
def test_every_readme_command_works_as_written(line):
    check_line(line)


def test_a_wrong_option_or_name_fails_the_check():
    """The check is not a formality: an option the command lacks, or a scenario that is not
    packaged, fails it."""
    with pytest.raises(AssertionError):
        check_line(".venv/bin/btms hil udds_warm_nmpc --no-such-option")
    with pytest.raises(AssertionError):
        check_line(".venv/bin/btms mil no_such_scenario_name")
    with pytest.raises(AssertionError):
        check_line("some-new-tool --flag")
