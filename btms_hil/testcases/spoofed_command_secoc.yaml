# The same spoofer against the authenticated command profile (dbc.secoc, a fresh key in the run
# folder): no spoofed frame is ever applied (it has no valid MAC), and the conflict is flagged.
name: spoofed_command_secoc
description: the spoofer of spoofed_command, with the SecOC profile on (rig.secoc_key generate)
scenario: us06_hot_rule_based
changes: {rig: {secoc_key: generate}}
faults: [{kind: spoof, fan_velocity_mps: 0.0, start_s: 20, end_s: 50}]
expect:
  foreign_command_s: {max: 0}
  cmd_conflicts: {min: 1}
  conflict_detect_s: {min: 0, max: 1.0}
  safe_fan_s: {max: 40}
