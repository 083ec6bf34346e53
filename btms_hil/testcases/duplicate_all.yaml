# Issue 13: every frame duplicated gave 6 292 "rejects" counted as errors.
name: duplicate_all
description: every frame sent twice, both ways
scenario: us06_hot_rule_based
faults: [{kind: duplicate, probability: 1.0}]
expect:
  cmd_rejects: {max: 0}
  meas_rejects: {max: 0}
  cmd_repeats: {min: 1}
  meas_repeats: {min: 100}
  safe_fan_s: {max: 0}
