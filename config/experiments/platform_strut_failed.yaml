# One strut fails (issue 26, part 5): the modal platform of platform_modal.yaml (the same
# six-axis random base, seed and duration), and half-way through strut s3's lower chamber's
# valve sticks at its centre (5.0 V, closed: a jammed spool). Its chamber then drains through
# its bleed, the strut sinks onto its end stop within a few tenths of a second, and the
# stroke check takes the strut out under the rig's platform.on_strut_fault (hold by default):
# s3's two valves held at their work-point commands, the modal loop on without s3's row of J
# (seven struts, still rank 6, a null space of one), the run degraded with s3 named in the
# status, events.jsonl (strut_held), data.tdms (the state channel, a safety record) and
# summary.json (platform.held_struts). rtctl transmissibility RUN splits it into the parts
# before and after the failure.
#   rtctl run --config config/platform.yaml --fast --experiment config/experiments/platform_strut_failed.yaml
kind: experiment
name: platform_strut_failed
rig: ../platform.yaml
description: Modal skyhook (0.5 per mode), six-axis random base 0.3-20 Hz; s3_lower's valve stuck closed at 150 s.
isolation:
  mode: modal
  modes:                   # the six suspension modes, lowest first (rtctl platform's tangent modes)
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
    - {damping_ratio: 0.5}
  residual: {threshold_m_s: 0.0005, time_s: 0.1}
excitation:
  kind: random
  axis: all                # x, y, z, rx, ry, rz at once, uncorrelated
  rms_m_s2: 0.05           # each translation, RMS over the band
  rms_rad_s2: 0.1          # each rotation
  band_hz: [0.3, 20.0]
  duration_s: 300
  seed: 1
  start_s: 1.0
  ramp_s: 2.0
faults:
  - {kind: valve_stuck, at_s: 150.0, chamber: s3_lower, value_v: 5.0}   # stuck closed for good
