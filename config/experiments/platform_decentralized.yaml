# The decentralized platform (issue 26): today's strut loop on each strut's own LVDT and
# colocated geophone (Preumont's decentralised skyhook), one per strut; the same six-axis random
# base, seed and duration as platform_passive.yaml, for the 6x6 H1 estimate.
#   rtctl run --config config/platform.yaml --fast --experiment config/experiments/platform_decentralized.yaml
kind: experiment
name: platform_decentralized
rig: ../platform.yaml
description: Decentralized skyhook on each strut (Preumont), six-axis random base 0.3-20 Hz.
isolation:
  mode: decentralized
  skyhook_damping_ratio: 0.5   # per strut: c_sky = 2 zeta sqrt(k m), k of Eq. 4, m its share of the payload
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
