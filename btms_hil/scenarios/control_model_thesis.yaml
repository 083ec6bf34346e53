# Control-oriented model (eq. 3.19) identified against the high-fidelity plant, parameter set 'thesis':
# 'btms identify --parameters thesis' (UDDS + FTP-75 + US06 currents, fan excitation 2-120 m/s, A1-A3
# fitted with m = 0.6; A3 not determined by the data, held at eq. 3.21's value).  Errors and
# standard errors: runs/identification/identification.json of that command.
a1: 4.636890632666609e-06
a2: 0.0002041953243043438
a3: -0.00475823397492004
m: 0.6
n_cells: 3
a4: .nan
a5: .nan
