# Setpoint steps up to just under the pressure limit (config/sim.yaml: limits.max_pressure
# 5.8 kgf/cm2 gauge, past which the safety block vents and the run is lost), with
# mpc.solver: gain and the full preview (mpc.preview_steps = Hp = 16): the law sees each
# step 0.8 s ahead, and the paper's gain law swings the wrong way before it, up towards the
# limit before a step down. limit_gain_full_preview.yaml and limit_qp_full_preview.yaml
# differ in the solver only; limit_gain.yaml and limit_qp.yaml are the same steps with the
# rig's preview of 1 step (README, "Constrained MPC").
kind: experiment
name: limit-gain-full-preview
description: Steps to 5.5, 5.7 kgf/cm2 gauge and back, next to the 5.8 limit; mpc.solver gain, full preview.
duration_s: 20
end: vent
start_at: work_point
mpc:
  solver: gain
  preview_steps: 16
setpoints:
  all:
    - hold: {duration_s: 2}
    - step: {to: 5.5 kgf/cm2 gauge, duration_s: 4}
    - step: {to: 4.4 kgf/cm2 gauge, duration_s: 4}
    - step: {to: 5.7 kgf/cm2 gauge, duration_s: 5}
    - step: {to: 4.4 kgf/cm2 gauge, duration_s: 5}
