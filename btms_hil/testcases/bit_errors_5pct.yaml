# Issue 13: 5 % bit flips: all caught, but each cost two frames and 2.2 s of safe fan.
name: bit_errors_5pct
description: one random bit flipped in 5 % of the frames, each way
scenario: us06_hot_rule_based
faults: [{kind: bit_error, probability: 0.05, seed: 3}]
expect:
  safe_fan_s: {max: 0}
  meas_rejects: {min: 1}
  degraded_samples: {max: 0}
