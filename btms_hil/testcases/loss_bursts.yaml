# Bursts of 5 frames (0.5 s of plant frames, up to 5 commands) at a 5 % mean rate.
name: loss_bursts
description: 5 % loss in bursts of 5 frames, each way
scenario: us06_hot_rule_based
faults: [{kind: loss, probability: 0.05, burst_frames: 5, seed: 2}]
expect:
  cmd_rejects: {max: 0}
  meas_rejects: {max: 0}
  safe_fan_s: {max: 10}
