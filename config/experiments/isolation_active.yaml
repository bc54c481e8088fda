# The cascade on the shaker: the outer loop's rate feedback (skyhook damping) on the
# payload's geophone, the inner MPC tracking the two pressure setpoints it gives, a force
# feed-forward at the loop rate. The same excitation as isolation_passive.yaml.
#   rtctl transmissibility RUN_PASSIVE RUN_ACTIVE
kind: experiment
name: isolation-active
rig: ../sim.yaml
description: Skyhook damping (zeta 0.3), random base acceleration 0.5-20 Hz.
isolation:
  # c_sky = 2 zeta sqrt(k m), k of Eq. 4 at the work point (18,066 N/m), m 110 kg: 846 N s/m.
  # The linear cascade predicts +3.9 dB at 1.45 Hz (the passive strut: +15.7 dB at 1.92 Hz;
  # an ideal geophone: +3.2 dB at 1.55 Hz); zeta 0.5 flattens the peak to +2.2 dB but moves it
  # to 0.9 Hz. README, 'Isolating vibration'.
  skyhook_damping_ratio: 0.3
  highpass_hz: 0.05        # on the geophone's velocity: an offset does not push the payload
  geophone_extend_to_hz: 0.2   # the rig's 1 Hz geophone, extended down to 0.2 Hz (README, 'Real sensors')
  force_feedforward: true  # (T/K) d(dp)/dt at 1 kHz: without it the MPC's lag leaves +9 dB at 2.6 Hz
excitation:
  kind: random
  rms_m_s2: 0.2
  band_hz: [0.5, 20.0]
  duration_s: 120
  seed: 1
  start_s: 1.0
  ramp_s: 2.0
