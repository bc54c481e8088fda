kind: experiment
name: rig-isolation-active
rig: ../rig.yaml
description: On the rig, skyhook damping (zeta 0.3) with the rig's own shaker under the base.
duration_s: 120
isolation:
  skyhook_damping_ratio: 0.3
  highpass_hz: 0.05
  # geophone_extend_to_hz: 0.2   # required once the rig config gives the geophone's
  #                               natural_frequency_hz (README, 'Real sensors')
  force_feedforward: true
# The shaker is played from outside rtctl (its own controller): say its band, and when it
# starts, so that the transmissibility is estimated where the base moves.
excitation:
  kind: external
  band_hz: [0.5, 20.0]
  start_s: 0.0
