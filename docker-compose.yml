# The HIL rig as two containers from one image, on the host's SocketCAN vcan0.
#   sudo launch_scripts/setup-vcan.sh vcan0      # on the host (the containers share its network)
#   SCENARIO=./btms_hil/scenarios/udds_rule_based.yaml docker compose up --build
# network_mode: host puts both services in the host's network namespace, where vcan0 lives;
# the scenario file is mounted read-only and the run folder is a host directory (./runs).
x-rig: &rig
  build: .
  image: btms-hil:latest
  network_mode: host
  volumes:
    - ${SCENARIO:-./btms_hil/scenarios/udds_rule_based.yaml}:/scenario.yaml:ro
    - ${RUNS_DIR:-./runs}:/runs
  stop_signal: SIGINT
  stop_grace_period: 10s

services:
  plant:
    <<: *rig
    command: ["plant", "/scenario.yaml", "--out", "/runs/compose"]
  ecu:
    <<: *rig
    command: ["ecu", "/scenario.yaml", "--out", "/runs/compose"]
    depends_on:
      - plant
