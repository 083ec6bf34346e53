# Control-oriented model (eq. 3.19) identified against the high-fidelity plant, parameter set 'public':
# 'btms identify --parameters public' (UDDS + FTP-75 + US06 currents, fan excitation 2-120 m/s, A1-A3
# fitted with m = 0.6; A3 not determined by the data, held at eq. 3.21's value).  Errors and
# standard errors: runs/identification/identification.json of that command.
a1: 6.468337641730195e-07
a2: 0.00010720947111343748
a3: -0.00475823397492004
m: 0.6
n_cells: 3
a4: .nan
a5: .nan
