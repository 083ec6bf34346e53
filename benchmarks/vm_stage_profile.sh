#!/usr/bin/env bash
# Where the plant's 10 ms go inside the qemu TCG guest: a short HIL run with the nodes' stage traces
# (BTMS_STAGE_TRACE=1) and the guest's per-process CPU time near its end (start-up included).
#
# Usage (on the host): launch_scripts/vcan-vm --timeout 300 -- benchmarks/vm_stage_profile.sh SCENARIO.yaml OUT [RT]
#   SCENARIO.yaml  inside the project (the guest shares only it), e.g. runs/hil_experiment/vm_us06.yaml
#                  with duration_s: 60.0
#   OUT            run folder inside the project; RT: btms hil --rt-priority RT (empty: normal scheduling)
# Then: .venv/bin/python -c "import sys; sys.path.insert(0, 'benchmarks'); import bench_netns, pathlib;
#        print(bench_netns.stages(pathlib.Path('OUT')))"   (p50/p99 per stage, as bench_netns.py --stages)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
SCN="${1:?scenario yaml}"; OUT="${2:?run folder}"; RT="${3:-}"
DUR="$(awk '/^duration_s:/ {print int($2)}' "$SCN")"
BTMS_STAGE_TRACE=1 launch_scripts/run-hil "$SCN" --out "$OUT" --force --no-report --quiet ${RT:+--rt-priority "$RT"} &
P=$!
sleep "$(( ${DUR:-60} - 5 ))"
echo "# guest per-process CPU (utime+stime, 10 ms ticks), near the run's end"
for p in /proc/[0-9]*; do
    c="$(tr '\0' ' ' < "$p/cmdline" 2>/dev/null | cut -c1-100)" || continue
    [ -n "$c" ] && echo "$(awk '{print $14 + $15}' "$p/stat" 2>/dev/null) $c"
done | sort -rn | head -8
cat /proc/loadavg
wait "$P"
