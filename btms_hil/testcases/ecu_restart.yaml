# Issue 13: kill -9 of the ECU, restart after 10 s: safe fan 3.1 s after the last command, then
# the restarted ECU's first frame was checked against the dead ECU's counter and rejected.
name: ecu_restart
description: the ECU stops at 20 s and a fresh ECU (counters from 0) starts at 30 s
scenario: us06_hot_rule_based
faults: [{kind: restart, node: ecu, start_s: 20, end_s: 30}]
expect:
  safe_within_cycles: {max: 3.2}
  restart_first_frame_accepted: {min: 1}
  cmd_rejects: {max: 0}
