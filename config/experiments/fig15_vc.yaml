# Fig. 15: chamber pressures while the piston moves, velocity compensation on.
# The piston moves 2 mm at 1 Hz; the setpoint holds 4.4 kgf/cm2. The volume change pushes
# the two chambers in opposite directions (Eqs. 12-13); the feed-forward of Sec. 5.4 cancels it.
kind: experiment
name: fig15-vc
rig: paper               # config/paper.yaml, the paper's rig (rtctl run --sim takes it)
description: Piston moving, velocity compensation true.
duration_s: 10
velocity_compensation: true
motion: {kind: sinusoid, amplitude_mm: 2.0, frequency_hz: 1.0, start_s: 2.0}
setpoints:
  all:
    - hold: {duration_s: 10}
