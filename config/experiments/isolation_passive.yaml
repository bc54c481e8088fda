# The passive strut on the shaker: the outer loop off. The payload (110 kg) rides free on
# the strut; the inner loop holds each chamber at the pressure a sealed chamber would have
# at the measured stroke (Eq. 2), so the strut is the air spring of Eq. 4 with the oil
# damper (f_n 2.04 Hz, zeta 0.05 + the bleed's loss). The base shakes with band-limited
# random acceleration across 0.5-20 Hz.
# Compare with isolation_active.yaml (the same excitation, the outer loop on):
#   rtctl transmissibility RUN_PASSIVE RUN_ACTIVE
kind: experiment
name: isolation-passive
rig: ../sim.yaml
description: Passive strut (outer loop off), random base acceleration 0.5-20 Hz.
isolation: off
excitation:
  kind: random
  rms_m_s2: 0.2            # base acceleration, RMS over the band
  band_hz: [0.5, 20.0]
  duration_s: 120
  seed: 1
  start_s: 1.0
  ramp_s: 2.0              # faded in and out
