# The can-utils tests' rig run (tests/test_vcan_canutils.py): short, cheap, and slow enough for the
# 1-vCPU qemu guest (python ~20x slower there, process switches dearer still). Plant step 0.1 s (the
# coarsest that divides the DBC's 100 ms cycles); rule-based ECU (the cheapest controller).
# Measured in the guest, plant + ECU + candump, 20 s of plant time, on a busy 2-core host:
#   1.0x: 20-40 of 210 steps overran, lateness p50 0.3-1.6 ms, p99 70-125 ms
#   1.5x: 40-140 overruns, lateness p50 up to 48 ms, p99 110-440 ms (keeps up only on a quiet host)
#   2.0x: every step late, lateness p50 0.5-2 s (plant ~30 ms + ECU ~15 ms of CPU per 50 ms step)
# Hence real time (1.0x): the run's phases take ~30 s of wall time.
# Rule-based fan on at 35 degC (start at 40 degC: it runs at 12 m/s), and a safe fan of 30 m/s, so
# ECU command, safe command and injected frames (77.77 m/s) are all distinct. duration_s is only an
# upper bound: the test stops the plant with SIGINT when its phases are done.
name: vcan_canutils
platform: phev
cycle: udds
duration_s: 120
plant: {model: high_fidelity, cabin_temp_c: 25.0, initial_temp_c: 40.0, initial_soc: 0.85, step_s: 0.1,
        safe_fan_mps: 30.0}
controller: {type: rule_based, v_max_mps: 12.0}
rig: {interface: socketcan, channel: vcan0, realtime_factor: 1.0}
