# A plausible but wrong sensor: CRC and counter valid (re-packed), so nothing is rejected --
# the E2E profile cannot see it; the verdict is on the effect (the fan reacts to a hotter module).
name: sensor_offset
description: ModuleTemp reads 3 K high with 0.5 K noise from 20 s to 50 s
scenario: us06_hot_rule_based
faults: [{kind: sensor, signal: ModuleTemp, offset: 3.0, noise_std: 0.5, start_s: 20, end_s: 50, seed: 6}]
expect:
  meas_rejects: {max: 0}
  safe_fan_s: {max: 0}
  time_above_40_s: {max: 0}
