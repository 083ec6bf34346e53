name: delay_jitter
description: every frame 20 ms late plus up to 30 ms of jitter (reordering across IDs)
scenario: us06_hot_rule_based
faults: [{kind: delay, delay_s: 0.02, jitter_s: 0.03, seed: 4}]
expect:
  safe_fan_s: {max: 0}
  cmd_rejects: {max: 0}
  meas_rejects: {max: 0}
  command_availability: {min: 0.97}
