# Fig. 13: model-error correction on a mismatched plant, H = 0.
# The controller's model is deliberately wrong (K 1.8 instead of 2.22 kgf/cm2/V, T 0.55
# instead of 0.72 s, u0 5.97 instead of 6.02 V): without the correction (H 0) the pressure
# settles off the setpoint; with H 1 it settles on it (Eqs. 38-44).
kind: experiment
name: fig13-H0
rig: paper               # config/paper.yaml, the paper's rig (rtctl run --sim takes it)
description: Mismatched model, model-error correction H = 0.
duration_s: 12
mpc: {H: 0.0}
chambers:
  upper: {model: {source: first_order, K_kgf_cm2_per_v: 1.8, T_s: 0.55, u0_v: 5.97}}
  lower: {model: {source: first_order, K_kgf_cm2_per_v: 1.8, T_s: 0.55, u0_v: 5.97}}
setpoints:
  all:
    - hold: {duration_s: 2}
    - step: {to: 4.6 kgf/cm2 gauge, duration_s: 5}
    - step: {to: 4.2 kgf/cm2 gauge, duration_s: 5}
