# rtctl rig config: the eight-strut platform (issue 26), in the sim. `rtctl platform` prints
# its joints, Jacobian, stiffness, mass, modes and static load; `rtctl check` checks it.
# Where every number comes from:
# - Each strut is today's strut of config/sim.yaml: its two chambers (1.106 L each, 50 cm^2
#   under the piston, 25 cm^2 around the rod, both at 4.4 kgf/cm2 gauge: 110 kgf carried,
#   k = 18,066 N/m by Eq. 4), its oil damper (141 N s/m) and its end stops (+/- 20 mm). The
#   gas, valve, bleed, MPC, limits and safety blocks are sim.yaml's too.
# - The geometry is the octo-strut of Liu, Zheng & Huang (J. Sound Vib. 289 (2006) 726-744):
#   four pairs of struts between two rings, each payload pair a V over two base pairs. Its
#   dimensions are ours, chosen for today's strut (not the paper's numbers): the base ring
#   1.0 m in radius, the payload ring 0.75 m (a 1.5 m payload interface) 0.5 m above it, each
#   pair's joints 5 degrees apart (87 mm on the base ring, 65 mm on the payload ring). The
#   struts are then 0.815 m long between their joints (room for the cylinder, whose upper
#   chamber's V/A is 0.44 m, its rod and two joints) and lean 52.1 degrees from vertical
#   (s_z = 0.614). Condition number of J 1.93 (2.95 with any one strut out).
# - Why these: a strut that carries f at length l turns with its load when the payload
#   moves: a negative stiffness f/l across it (the preload's geometric stiffness, `rtctl
#   platform`'s tangent stiffness). Today's strut carries 110 kgf at k = 18,066 N/m; at the
#   first layout (0.6 m rings 0.35 m apart, 20-degree pairs, 0.436 m struts) f/l was 0.137 k:
#   the tangent modes 0.39 Hz laterally with all eight, and with any one strut vented a
#   negative eigenvalue (the passive payload falls onto its stops). Here f/l = 0.073 k. With
#   all eight struts the tangent modes are 1.23 Hz (x and y, rocking), 1.50 Hz (z), 2.10 Hz
#   (rx and ry) and 2.84 Hz (rz), about today's strut's 1.95 Hz; with any one strut vented
#   (no force, no stiffness) and the other seven carrying the weight by their minimum-norm
#   forces (its V partner 220 kgf, inside its chambers' range; the opposite strut none) the
#   tangent stiffness stays positive definite (least eigenvalue 1,555 N/m): modes 0.42, 1.28,
#   1.39, 1.70, 2.24, 2.70 Hz, the lowest a sway of x, y, z and rocking together. In a grid of
#   rings 0.5-1.0 m, heights 0.3-0.7 m, pairs 0-45 degrees and payloads 0.4-1.0 m high, no
#   geometry with struts shorter than 0.55 m stayed stable with a strut vented, and the
#   lowest vented mode grows with the struts' length and lean.
# - The payload: each strut carries today's strut's payload (110 kgf) along its axis when
#   m g = 8 x 110 kgf x s_z, m = 540.2 kg; 540 kg here, so each strut carries 109.96 kgf
#   and its work points are today's within 0.05 %. It is a uniform disc 1.5 m across (the
#   payload ring) and 0.4 m high standing on the payload ring: centre of mass 0.2 m above it
#   (z = 0.7 m), I_xx = I_yy = m (3 R^2 + H^2) / 12 = 83.1 kg m^2, I_zz = m R^2 / 2 =
#   151.9 kg m^2. Lower and flatter than a satellite: its rocking is what softens first.
# The base frame: origin at the centre of the base ring, x toward the middle of the first
# pair of base joints, z up (gravity along -z); every length in metres.
# `rtctl run --config config/platform.yaml --fast --experiment EXPERIMENT` runs it on the sim
# (config/experiments/platform_steps.yaml: its pressure loops alone).
kind: rig
name: octo-strut-platform
backend: sim

loop:
  rate_hz: 1000            # I/O loop: safety checks, velocity feed-forward, recording
  timing: on_demand

gas:
  supply: 6.0 kgf/cm2 gauge
  atmosphere: 101325 Pa abs
  temperature_k: 293.15
  n: 1.2                   # polytropic coefficient (Eq. 1)

valve:                     # 5/3 proportional valve, MPYE class (Eqs. 5-11)
  conductance_l_per_s_bar: 2.75   # sonic conductance C at full opening
  critical_ratio: 0.30            # b = sigma*
  leakage_l_per_s_bar: 0.01       # per edge
  range_v: [0.0, 10.0]
  centre_v: 5.0

bleed:                     # fixed bleed to atmosphere: gives the chamber a finite static gain
  conductance_l_per_s_bar: 0.533
  critical_ratio: 0.45

mpc:                       # Sec. 5.1: the paper's choice
  period_s: 0.05           # the MPC runs every 50 loop ticks
  Hp: 16
  Hu: 3
  q: 1.5
  alpha: 2.0
  rho: 1.0
  H: 1.0                   # model-error correction gain (Eq. 38)
  preview_steps: 1         # setpoint lookahead (Eq. 37), MPC steps; Hp = the full window
  stagger: true            # the sixteen chambers' MPC steps spread over the period (README): not all on one tick
  solver: gain             # gain: the paper's law, clipped; qp: the limits inside the optimisation (README)
  qp: {pressure_margin: 0.1 kgf/cm2, slack_weight: 1.0e4, max_iterations: 100}   # used by solver: qp

# Sixteen chambers, two per strut: the first pair written out (today's chambers), the rest
# the same with their own channels.
chambers:
  s1_upper: &upper          # today's upper chamber (config/sim.yaml): above the piston, around the rod
    side: upper
    volume_l: 1.106
    area_cm2: 25.0
    work_point: 4.4 kgf/cm2 gauge
    model: {source: physics}
    limits_v: [0.0, 10.0]
    sensor: &sensor {channel: ai0, range_v: [0.0, 10.0], pressure_range: [0 kPa abs, 1000 kPa abs]}
    output: &valve {channel: ao0, safe_v: 0.0, rest_v: 5.0}
  s1_lower: &lower          # today's lower chamber: under the piston, carries the payload
    <<: *upper
    side: lower
    area_cm2: 50.0
    sensor: {<<: *sensor, channel: ai1}
    output: {<<: *valve, channel: ao1}
  s2_upper: {<<: *upper, sensor: {<<: *sensor, channel: ai2}, output: {<<: *valve, channel: ao2}}
  s2_lower: {<<: *lower, sensor: {<<: *sensor, channel: ai3}, output: {<<: *valve, channel: ao3}}
  s3_upper: {<<: *upper, sensor: {<<: *sensor, channel: ai4}, output: {<<: *valve, channel: ao4}}
  s3_lower: {<<: *lower, sensor: {<<: *sensor, channel: ai5}, output: {<<: *valve, channel: ao5}}
  s4_upper: {<<: *upper, sensor: {<<: *sensor, channel: ai6}, output: {<<: *valve, channel: ao6}}
  s4_lower: {<<: *lower, sensor: {<<: *sensor, channel: ai7}, output: {<<: *valve, channel: ao7}}
  s5_upper: {<<: *upper, sensor: {<<: *sensor, channel: ai8}, output: {<<: *valve, channel: ao8}}
  s5_lower: {<<: *lower, sensor: {<<: *sensor, channel: ai9}, output: {<<: *valve, channel: ao9}}
  s6_upper: {<<: *upper, sensor: {<<: *sensor, channel: ai10}, output: {<<: *valve, channel: ao10}}
  s6_lower: {<<: *lower, sensor: {<<: *sensor, channel: ai11}, output: {<<: *valve, channel: ao11}}
  s7_upper: {<<: *upper, sensor: {<<: *sensor, channel: ai12}, output: {<<: *valve, channel: ao12}}
  s7_lower: {<<: *lower, sensor: {<<: *sensor, channel: ai13}, output: {<<: *valve, channel: ao13}}
  s8_upper: {<<: *upper, sensor: {<<: *sensor, channel: ai14}, output: {<<: *valve, channel: ao14}}
  s8_lower: {<<: *lower, sensor: {<<: *sensor, channel: ai15}, output: {<<: *valve, channel: ao15}}

platform:
  layout:
    kind: octo_strut
    base_radius_m: 1.0
    payload_radius_m: 0.75
    base_height_m: 0.0
    payload_height_m: 0.5
    base_pair_deg: 5.0
    payload_pair_deg: 5.0
    rotation_deg: 0.0
  payload:
    mass_kg: 540.0
    com_m: [0.0, 0.0, 0.7]
    inertia_kg_m2: [[83.1, 0.0, 0.0], [0.0, 83.1, 0.0], [0.0, 0.0, 151.9]]   # about the centre of mass
  # point_m: [0.0, 0.0, 0.7]    # P for J, K and M; by default the centre of mass
  struts:                       # in the layout's order: strut 2k and 2k+1 are the V under payload pair k
    s1: &strut
      lower: s1_lower
      upper: s1_upper
      damping_n_s_per_m: 141.0   # today's oil damper (config/sim.yaml strut.damping_n_s_per_m): zeta 0.05 on one strut
      stroke_limit_mm: 20.0      # today's end stops
    s2: {<<: *strut, lower: s2_lower, upper: s2_upper}
    s3: {<<: *strut, lower: s3_lower, upper: s3_upper}
    s4: {<<: *strut, lower: s4_lower, upper: s4_upper}
    s5: {<<: *strut, lower: s5_lower, upper: s5_upper}
    s6: {<<: *strut, lower: s6_lower, upper: s6_upper}
    s7: {<<: *strut, lower: s7_lower, upper: s7_upper}
    s8: {<<: *strut, lower: s8_lower, upper: s8_upper}

limits:
  max_pressure: 5.8 kgf/cm2 gauge
  min_pressure: -0.2 kgf/cm2 gauge   # a little below atmosphere: noise at rest must not trip it

safety:                    # a bench PC shares its cores; config/rig.yaml keeps the strict defaults
  overrun_consecutive: 20
  overrun_window_max: 200

sim:
  step_s: 0.0005           # internal integration step
  valve_time_constant_s: 0.005
  noise_pa: 150.0          # pressure sensor noise, 1 sigma
  quantise: true           # 12-bit over the sensor range, as the PXI-6070E gives
  seed: 1

# The platform's sensors (rtctl run): each strut's LVDT (its stroke) and a geophone colocated with
# its top joint (the payload's velocity along the strut's axis), and three triaxial accelerometers
# on each of base and payload, 120 degrees apart on the joints' ring, from which the recorder
# estimates each body's six-axis acceleration by least squares (nine readings for six axes: a
# three-point mount any axis of which a rig's software can solve, with one sensor's redundancy per
# axis). The scalings are today's strut's (config/sim.yaml): the LVDT +/- 25 mm over +/- 10 V,
# the geophone 0.25 m/s full scale, the accelerometers 5 m/s^2. On the sim their noise and offsets
# are sim.sensor_noise's and sim.sensors' (stroke, payload_velocity, payload_accel).
# The channels go past a PXI-6070E's 16 inputs: a platform rig scans several cards.
platform_sensors:
  lvdt: {gain_mm_per_v: 2.5}
  geophone: {gain_m_s_per_v: 0.025}
  accelerometer: {gain_m_s2_per_v: 0.5}
  struts:                       # each strut's two channels
    s1: {lvdt: ai16, geophone: ai17}
    s2: {lvdt: ai18, geophone: ai19}
    s3: {lvdt: ai20, geophone: ai21}
    s4: {lvdt: ai22, geophone: ai23}
    s5: {lvdt: ai24, geophone: ai25}
    s6: {lvdt: ai26, geophone: ai27}
    s7: {lvdt: ai28, geophone: ai29}
    s8: {lvdt: ai30, geophone: ai31}
  accelerometers:               # body, point (m, base frame at rest), direction, channel
    base_1x: {body: base, point_m: [1.0000, 0.0000, 0.0], direction: [1, 0, 0], channel: ai32}
    base_1y: {body: base, point_m: [1.0000, 0.0000, 0.0], direction: [0, 1, 0], channel: ai33}
    base_1z: {body: base, point_m: [1.0000, 0.0000, 0.0], direction: [0, 0, 1], channel: ai34}
    base_2x: {body: base, point_m: [-0.5000, 0.8660, 0.0], direction: [1, 0, 0], channel: ai35}
    base_2y: {body: base, point_m: [-0.5000, 0.8660, 0.0], direction: [0, 1, 0], channel: ai36}
    base_2z: {body: base, point_m: [-0.5000, 0.8660, 0.0], direction: [0, 0, 1], channel: ai37}
    base_3x: {body: base, point_m: [-0.5000, -0.8660, 0.0], direction: [1, 0, 0], channel: ai38}
    base_3y: {body: base, point_m: [-0.5000, -0.8660, 0.0], direction: [0, 1, 0], channel: ai39}
    base_3z: {body: base, point_m: [-0.5000, -0.8660, 0.0], direction: [0, 0, 1], channel: ai40}
    payload_1x: {body: payload, point_m: [0.7500, 0.0000, 0.5], direction: [1, 0, 0], channel: ai41}
    payload_1y: {body: payload, point_m: [0.7500, 0.0000, 0.5], direction: [0, 1, 0], channel: ai42}
    payload_1z: {body: payload, point_m: [0.7500, 0.0000, 0.5], direction: [0, 0, 1], channel: ai43}
    payload_2x: {body: payload, point_m: [-0.3750, 0.6495, 0.5], direction: [1, 0, 0], channel: ai44}
    payload_2y: {body: payload, point_m: [-0.3750, 0.6495, 0.5], direction: [0, 1, 0], channel: ai45}
    payload_2z: {body: payload, point_m: [-0.3750, 0.6495, 0.5], direction: [0, 0, 1], channel: ai46}
    payload_3x: {body: payload, point_m: [-0.3750, -0.6495, 0.5], direction: [1, 0, 0], channel: ai47}
    payload_3y: {body: payload, point_m: [-0.3750, -0.6495, 0.5], direction: [0, 1, 0], channel: ai48}
    payload_3z: {body: payload, point_m: [-0.3750, -0.6495, 0.5], direction: [0, 0, 1], channel: ai49}
