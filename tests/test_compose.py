"""docker-compose.yml is valid (checked by docker compose's own parser; no engine runs here)."""
import os
import shutil
import subprocess
from pathlib import Path

import yaml
from _shared import budget

ROOT = Path(__file__).resolve().parents[1]


def _compose_cmd():
    if subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0 \
            if shutil.which("docker") else False:
        return ["docker", "compose"]
    exe = shutil.which("docker-compose")
    assert exe, "docker compose / docker-compose is not installed (launch_scripts/test-deps.sh installs it)"
    return [exe]


def test_compose_config_is_valid_and_uses_host_network():
    env = dict(os.environ, SCENARIO="./btms_hil/scenarios/udds_rule_based.yaml", RUNS_DIR="./runs")
    r = subprocess.run(_compose_cmd() + ["config"], cwd=ROOT, capture_output=True, text=True, env=env,
                       timeout=budget(60))
    assert r.returncode == 0, r.stderr
    cfg = yaml.safe_load(r.stdout)
    assert set(cfg["services"]) == {"plant", "ecu"}
    for name, svc in cfg["services"].items():
        assert svc["network_mode"] == "host"          # shares the host's vcan0
        assert svc["image"] == "btms-hil:latest"      # one image for both services
        # (source, target, read-only) from either syntax compose prints (short "src:dst:ro" or long)
        mounts = {(str(v).split(":")[1] if isinstance(v, str) else v["target"]):
                  ((v.split(":")[0], v.split(":")[2:] == ["ro"]) if isinstance(v, str)
                   else (v["source"], bool(v.get("read_only"))))
                  for v in svc["volumes"]}
        assert mounts["/scenario.yaml"] == (str(ROOT / "btms_hil" / "scenarios" / "udds_rule_based.yaml"), True)
        assert mounts["/runs"] == (str(ROOT / "runs"), False)
        assert svc["command"][0] == name
    assert (ROOT / cfg["services"]["plant"]["build"]["context"] / "Dockerfile").exists()


def test_the_ecu_waits_for_a_healthy_plant_and_stops_with_it():
    """Readiness is the plant's PLANT_STATUS on the bus (the DBC's ID), and the ECU's wrapper
    watches the same frames to stop when the plant has stopped."""
    import cantools

    env = dict(os.environ, SCENARIO="./btms_hil/scenarios/udds_rule_based.yaml", RUNS_DIR="./runs")
    r = subprocess.run(_compose_cmd() + ["config"], cwd=ROOT, capture_output=True, text=True, env=env,
                       timeout=budget(60))
    assert r.returncode == 0, r.stderr
    cfg = yaml.safe_load(r.stdout)
    plant, ecu = cfg["services"]["plant"], cfg["services"]["ecu"]
    status_id = cantools.database.load_file(str(ROOT / "dbc" / "btms.dbc")).get_message_by_name("PLANT_STATUS").frame_id
    assert f"vcan0,{status_id:X}:7FF" in plant["healthcheck"]["test"]
    assert ecu["depends_on"]["plant"]["condition"] == "service_healthy"
    assert ecu["entrypoint"] == ["compose-ecu"]
    wrapper = (ROOT / "launch_scripts" / "compose-ecu").read_text()
    assert f"$channel,{status_id:X}:7FF" in wrapper and 'btms "$@"' in wrapper
    assert "COPY launch_scripts/compose-ecu /usr/local/bin/compose-ecu" in (ROOT / "Dockerfile").read_text()
    assert subprocess.run(["sh", "-n", str(ROOT / "launch_scripts" / "compose-ecu")]).returncode == 0


def test_the_image_installs_what_the_campaign_recipe_runs():
    """docs/campaigns.md runs `dask scheduler` / `dask worker` and btms campaign from the image: the
    campaign extra must be installed there (pyproject's extra holds dask distributed and pyarrow)."""
    import re
    import tomllib

    docker = (ROOT / "Dockerfile").read_text()
    m = re.search(r'pip install --no-cache-dir "\.\[([a-z,]+)\]"', docker)
    assert m and "campaign" in m.group(1).split(",")
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert any(d.startswith("dask[distributed]") for d in extras["campaign"])
    assert "ARG BTMS_CODE_VERSION" in docker and "ENV BTMS_CODE_VERSION" in docker
    assert "--entrypoint dask btms-hil" in (ROOT / "docs" / "campaigns.md").read_text()
