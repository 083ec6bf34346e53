# RAV4 EV on FTP-75 on a cool day: the NMPC heats the pack towards 25 degC with the tempering power
# (cost eq. 4.29: tracking - gamma SOC, X = [25, 40] x [0.3, 0.9], U = [0, 1000] W; thesis Figure 5.24)
name: ftp75_ev_nmpc
platform: ev
cycle: ftp75
plant: {model: ev, ambient_temp_c: 15.0, initial_temp_c: 21.0, initial_soc: 0.8, tempering_mode: heating}
controller: {type: ev_nmpc, horizon: 10, lam: 1.0, gam: 10.0, p_max_w: 1000.0}
rig: {interface: socketcan, channel: vcan0, realtime_factor: 20.0}
