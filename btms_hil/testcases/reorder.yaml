name: reorder
description: 10 % of the frames held back behind the next frame of the same direction
scenario: us06_hot_rule_based
faults: [{kind: reorder, probability: 0.1, seed: 5}]
expect:
  safe_fan_s: {max: 0}
  cmd_rejects: {max: 0}
  command_availability: {min: 0.97}
