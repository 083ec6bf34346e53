# Issue 13: a stuck PLANT_MEASUREMENTS for 10 s was detected, but the ECU went silent and the
# plant fell back for 8 s.  Now the ECU keeps commanding (degraded, FALLBACK) and the plant never
# needs its own safe state.
name: stuck_measurements
description: PLANT_MEASUREMENTS frozen (byte-exact replays) from 20 s to 30 s
scenario: us06_hot_rule_based
faults: [{kind: stuck, message: PLANT_MEASUREMENTS, start_s: 20, end_s: 30}]
expect:
  safe_fan_s: {max: 0}
  degraded_samples: {min: 8, max: 11}
  command_availability: {min: 0.97}
  meas_rejects: {max: 0}
