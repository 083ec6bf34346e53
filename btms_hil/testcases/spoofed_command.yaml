# Issue 13: a spoofed command (valid CRC, counter continuing the ECU's) at 0 m/s was applied for
# 30 s without an alarm.  Without the SecOC key the first spoofed frame cannot be told from a
# genuine one; the genuine next command then repeats its counter with other data: a sequence
# conflict, flagged within one command cycle, and the plant holds its safe command.
name: spoofed_command
description: a second sender on ECU_FAN_COMMAND (0 m/s, counter continuing the ECU's), 20 s to 50 s
scenario: us06_hot_rule_based
faults: [{kind: spoof, fan_velocity_mps: 0.0, start_s: 20, end_s: 50}]
expect:
  cmd_conflicts: {min: 1}
  conflict_detect_s: {min: 0, max: 1.0}
  fan_mismatch_samples: {min: 1}
  foreign_command_s: {min: 0.1, max: 1.0}     # the first spoofed frame, until the genuine next
