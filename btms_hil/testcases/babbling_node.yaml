# Issue 13: cangen -g 1 (~700 frames/s) for 30 s froze the ECU 12-13 s twice and gave 26.6 s of
# safe fan.  Random IDs, DLCs and data on both nodes' side.
name: babbling_node
description: a babbling node, ~700 random frames/s on both sides, 20 s to 50 s
scenario: us06_hot_rule_based
faults: [{kind: babble, rate_hz: 700, side: both, start_s: 20, end_s: 50, seed: 7}]
expect:
  frames_lost: {max: 0}
  ecu_overruns: {max: 0}
  safe_fan_s: {max: 0}
  command_availability: {min: 0.97}
