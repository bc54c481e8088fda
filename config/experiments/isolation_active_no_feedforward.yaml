# isolation_active.yaml without the force feed-forward: the inner MPC (every 50 ms, a closed
# loop that lags about 0.09 s) alone tracks the outer loop's setpoints. The lag turns part of
# the skyhook's damping into stiffness: the peak moves up to 2.6 Hz and stays at +9 dB
# (with the feed-forward: +3.9 dB at 1.5 Hz). README, 'Isolating vibration'.
kind: experiment
name: isolation-active-no-feedforward
rig: ../sim.yaml
description: Skyhook damping (zeta 0.3) without the force feed-forward, random base 0.5-20 Hz.
isolation:
  skyhook_damping_ratio: 0.3
  highpass_hz: 0.05
  geophone_extend_to_hz: 0.2   # the rig's 1 Hz geophone, extended down to 0.2 Hz (README, 'Real sensors')
  force_feedforward: false
excitation:
  kind: random
  rms_m_s2: 0.2
  band_hz: [0.5, 20.0]
  duration_s: 120
  seed: 1
  start_s: 1.0
  ramp_s: 2.0
