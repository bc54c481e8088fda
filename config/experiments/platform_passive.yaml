# The passive platform (issue 26): every strut's loop tracks its sealed-chamber pressures
# (Eq. 2) as the passive strut does (isolation active false: no skyhook); the base shaken on
# all six axes at once by uncorrelated band-limited random (one stream per axis), long enough
# for the 6x6 H1 estimate (rtctl transmissibility RUN). platform_decentralized.yaml and
# platform_modal.yaml have the same excitation, seed and duration.
#   rtctl run --config config/platform.yaml --fast --experiment config/experiments/platform_passive.yaml
kind: experiment
name: platform_passive
rig: ../platform.yaml
description: Passive platform (each strut's loop tracking its sealed pressures), six-axis random base 0.3-20 Hz.
isolation:
  mode: decentralized
  active: false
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
