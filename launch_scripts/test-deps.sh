#!/usr/bin/env bash
# System tools the test suite uses besides the VM's (launch_scripts/vm/setup.sh installs those):
# docker-compose, to check docker-compose.yml with `docker compose config` (no engine needed).
set -euo pipefail
if docker compose version >/dev/null 2>&1 || command -v docker-compose >/dev/null 2>&1; then
    exit 0
fi
if [ "$(id -u)" != 0 ]; then
    echo "test-deps: docker-compose is missing; install it (apt-get install docker-compose) as root" >&2
    exit 2
fi
export DEBIAN_FRONTEND=noninteractive
apt-get install -y --no-install-recommends docker-compose >/dev/null 2>&1 \
    || { apt-get update -qq && apt-get install -y --no-install-recommends docker-compose >/dev/null; }
echo "test-deps: installed docker-compose"
