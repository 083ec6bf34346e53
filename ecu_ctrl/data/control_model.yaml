# Control-oriented model (eq. 3.19) identified against the high-fidelity plant with the
# default public parameters: 'btms identify' (UDDS + FTP-75 + US06 load currents, fan excitation
# 0..24 m/s, least squares of eq. 3.20, exponent m fitted).  Validation error (eq. 3.22):
# FTP-75 0.32 %, UDDS 0.21 %, US06 0.88 % (thesis: 0.474 %, 0.776 %, 1.56 %).
a1: 6.411504436886077e-07
a2: 0.00016913458348843724
a3: -4.7582339749200415e-09
m: 0.3107603316717443
n_cells: 3
a4: .nan
a5: .nan
