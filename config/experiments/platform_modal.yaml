# The modal platform (issue 26): the payload's six-axis velocity from the eight colocated
# geophones (X' = J^+ v), a skyhook per suspension mode (the tangent modes of rtctl platform),
# the wrench spread over the struts by the minimum-norm (J^T)^+ and the null space keeping every
# chamber in range; the residual (I - J J^+) v drops a geophone that drifts or sticks. The same
# six-axis random base, seed and duration as platform_passive.yaml.
#   rtctl run --config config/platform.yaml --fast --experiment config/experiments/platform_modal.yaml
kind: experiment
name: platform_modal
rig: ../platform.yaml
description: Modal skyhook (damping ratio 0.5 per mode), six-axis random base 0.3-20 Hz.
isolation:
  mode: modal
  modes:                   # the six suspension modes, lowest first (rtctl platform's tangent modes)
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
  residual: {threshold_m_s: 0.0005, time_s: 0.1}   # a geophone off the others' rigid motion is dropped
excitation:
  kind: random
  axis: all                # x, y, z, rx, ry, rz at once, uncorrelated
  rms_m_s2: 0.05           # each translation, RMS over the band
  rms_rad_s2: 0.1          # each rotation
  band_hz: [0.3, 20.0]     # the modes: rtctl platform config/platform.yaml (tangent 1.23-2.84 Hz)
  duration_s: 300          # 32 averages of 32.8 s (0.0305 Hz): the passive lateral pair is ~0.1 Hz wide
                           # at half power (2 zeta f = 0.09 Hz at 1.23 Hz): 60 s leave its peak under 0.9
                           # coherence; tests/test_platform_acceptance.py holds the numbers
  seed: 1
  start_s: 1.0
  ramp_s: 2.0
