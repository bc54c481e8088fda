# Fig. 9: step response against the output horizon, Hp = 16 (Hu 3, rho 1, alpha 2).
# Compare with the Hp 12 run: `rtctl plot RUN_A RUN_B`. The paper: Hp 12 -> 16 lowers
# the overshoot by about 1.2 points and lengthens the settling.
kind: experiment
name: fig09-hp16
rig: paper               # config/paper.yaml, the paper's rig (rtctl run --sim takes it)
description: Step response, Hp 16, alpha 2.
duration_s: 8
mpc: {Hp: 16, Hu: 3, rho: 1.0, alpha: 2.0}
setpoints:
  all:
    - hold: {duration_s: 2}
    - step: {to: 4.6 kgf/cm2 gauge, duration_s: 3}
    - step: {to: 4.4 kgf/cm2 gauge, duration_s: 3}
