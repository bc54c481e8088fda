# One strut of the cubic hexapod fails (issue 26, part 5): the modal skyhook on six struts, the
# six-axis random base of platform_modal.yaml, and 20 s in strut s3's lower chamber's valve
# sticks at its centre (5.0 V, closed). Six struts are statically determinate: without s3 the
# other five have rank 5 < 6, so the active loop cannot go on. rtctl takes s3 out (its valves
# held at their work-point commands), ends active isolation in one line in events.jsonl
# (active_isolation_ended: "active isolation ended: 5 struts left, rank 5 < 6"), the status
# and summary.json (platform.active_isolation_ended), ramps every strut's loop to its passive
# pressures and completes the run degraded, the platform held passive.
#   rtctl run --config config/hexapod.yaml --fast --experiment config/experiments/hexapod_strut_failed.yaml
kind: experiment
name: hexapod_strut_failed
rig: ../hexapod.yaml
description: The hexapod's modal skyhook (0.5 per mode), six-axis random base; s3_lower's valve stuck closed at 20 s.
isolation:
  mode: modal
  modes:
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
excitation:
  kind: random
  axis: all
  rms_m_s2: 0.05
  rms_rad_s2: 0.1
  band_hz: [0.3, 20.0]
  duration_s: 40
  seed: 1
  start_s: 1.0
  ramp_s: 2.0
faults:
  - {kind: valve_stuck, at_s: 20.0, chamber: s3_lower, value_v: 5.0}   # stuck closed for good
