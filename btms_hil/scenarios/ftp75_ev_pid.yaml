# RAV4 EV on FTP-75: the PID benchmark tracking the same 25 degC (thesis Figure 5.25), SIMC-tuned,
# heater limit 5000 W (the thesis's PID peaked at 3000 W)
name: ftp75_ev_pid
platform: ev
cycle: ftp75
plant: {model: ev, ambient_temp_c: 15.0, initial_temp_c: 21.0, initial_soc: 0.8, tempering_mode: heating}
controller: {type: ev_pid, setpoint_c: 25.0, p_max_w: 5000.0, lam: 1.0, gam: 10.0}
rig: {interface: socketcan, channel: vcan0, realtime_factor: 20.0}
