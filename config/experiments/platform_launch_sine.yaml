# The launch environment on the eight-strut platform (issue 26): the lateral equivalent sine,
# a logarithmic sweep from 5 to 100 Hz at 2 octaves a minute (129.7 s) at 0.5 g (4.903 m/s^2,
# Falcon 9's lateral equivalent sine) along the base's x, under the modal skyhook (zeta 0.3 on
# each of the six suspension modes). The sweep starts above all six modes (the tangent modes
# 1.23-2.84 Hz): the payload stays nearly still and each strut's stroke is the base's
# displacement along it, largest at 5 Hz. The level the strokes allow, by the linearised
# platform (rtctl platform config/platform.yaml, its launch lines; rtctl.platform.launch):
# at 0.5 g the largest stroke is 3.18 mm of the struts' 20 mm end stops (s2, 5 Hz; passive
# 3.26 mm, axial 3.32-3.34 mm), every chamber within 9.3 kPa of its work point (81.7-670.1 kPa
# abs allowed); the strokes would allow 3.0 g, so 0.5 g runs with 15 dB to spare. Steady state
# per frequency holds: the linear platform's exact response to the whole sweep (its fade-in
# included) never exceeds the steady-state envelope (0.95 of it, rtctl.platform.launch.sweep_check).
# Measured (2026-12-25, the fast sim, main's platform run with this experiment, isolation on):
# every stroke within 3.10 mm of the 20 mm end stops (s2 at 5.1 Hz, as the fade-in ends), every
# chamber within 523.9-541.5 kPa abs; x/x within 0.4 dB of the prediction from 5.5 to 90 Hz
# (-24.2 dB at 5.8 Hz to -59.5 dB at 97 Hz), ry/x within 0.6 dB.
#   rtctl run --config config/platform.yaml --fast --experiment config/experiments/platform_launch_sine.yaml --out RUN
#   rtctl transmissibility RUN      # x/x and ry/x along the sweep, strokes and pressures vs limits
kind: experiment
name: platform_launch_sine
rig: ../platform.yaml
description: Modal platform under the lateral launch sine, 5-100 Hz at 0.5 g, 2 octaves/min.
isolation:                 # the platform's outer loop (issue 26 section 3): modal skyhook, zeta 0.3 on every mode
  mode: modal
  modes: [{damping_ratio: 0.3}, {damping_ratio: 0.3}, {damping_ratio: 0.3},
          {damping_ratio: 0.3}, {damping_ratio: 0.3}, {damping_ratio: 0.3}]
excitation:
  kind: launch_sine
  axis: lateral            # along x (direction: [dx, dy, 0] for another horizontal one)
  amplitude_m_s2: 4.903    # 0.5 g: fits (the largest stroke 3.2 mm of 20)
  octaves_per_min: 2.0     # f0_hz 5, f1_hz 100 by default
  start_s: 1.0
