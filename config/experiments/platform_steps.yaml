# The platform's pressure loops alone (issue 26): the sixteen chambers' MPCs hold the work
# points of the static load (each strut's share of the 540 kg payload, Eq. 3), then two struts
# step both their chambers up and back, the lower by 0.1 and the upper by 0.2 kgf/cm2, which
# leaves each strut's force as it was (Eq. 3: 0.1 x 50 cm^2 = 0.2 x 25 cm^2): the pressure
# balancing a strut's two chambers allow. As the strut's steps.yaml holds its piston, the
# payload is held at its rest pose (on its transport locks: no excitation, no outer loop),
# for a free payload on held pressures has no stiffness at DC and falls onto an end stop
# (measured: strut s2 at +20 mm 2.5 s into the run).
#   rtctl run --config config/platform.yaml --fast --experiment config/experiments/platform_steps.yaml
kind: experiment
name: platform_steps
rig: ../platform.yaml
description: Hold the platform's work points, then step s1's and s5's chambers (force unchanged).
duration_s: 3
end: vent
setpoints:
  all:
    - hold: {duration_s: 3}
  s1_lower: &lower
    - hold: {duration_s: 1}
    - step: {to: 4.5 kgf/cm2 gauge, duration_s: 1}
    - step: {to: 4.3996 kgf/cm2 gauge, duration_s: 1}
  s1_upper: &upper
    - hold: {duration_s: 1}
    - step: {to: 4.6008 kgf/cm2 gauge, duration_s: 1}
    - step: {to: 4.4008 kgf/cm2 gauge, duration_s: 1}
  s5_lower: *lower
  s5_upper: *upper
