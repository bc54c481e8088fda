# Setpoint steps up to just under the pressure limit (config/sim.yaml: limits.max_pressure
# 5.8 kgf/cm2 gauge, past which the safety block vents and the run is lost), with
# mpc.solver: qp and the rig's preview (mpc.preview_steps 1). limit_gain.yaml and
# limit_qp.yaml differ in that key only; the *_full_preview.yaml twins also look the whole
# horizon ahead (preview_steps = Hp), where the gain law swings the wrong way before each
# step (README, "Constrained MPC").
kind: experiment
name: limit-qp
description: Steps to 5.5, 5.7 kgf/cm2 gauge and back, next to the 5.8 limit; mpc.solver qp.
duration_s: 20
end: vent
start_at: work_point
mpc:
  solver: qp
setpoints:
  all:
    - hold: {duration_s: 2}
    - step: {to: 5.5 kgf/cm2 gauge, duration_s: 4}
    - step: {to: 4.4 kgf/cm2 gauge, duration_s: 4}
    - step: {to: 5.7 kgf/cm2 gauge, duration_s: 5}
    - step: {to: 4.4 kgf/cm2 gauge, duration_s: 5}
