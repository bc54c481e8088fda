# Fig. 10: step response against the forgetting factor, alpha = 2.1 (Hp 16, Hu 3, rho 1).
kind: experiment
name: fig10-alpha21
rig: paper               # config/paper.yaml, the paper's rig (rtctl run --sim takes it)
description: Step response, alpha 2.1.
duration_s: 8
mpc: {Hp: 16, Hu: 3, rho: 1.0, alpha: 2.1}
setpoints:
  all:
    - hold: {duration_s: 2}
    - step: {to: 4.6 kgf/cm2 gauge, duration_s: 3}
    - step: {to: 4.4 kgf/cm2 gauge, duration_s: 3}
