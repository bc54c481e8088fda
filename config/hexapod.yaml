# rtctl rig config: the cubic hexapod, six of today's struts, for comparison with the
# eight-strut platform (config/platform.yaml). `rtctl platform` prints its joints, Jacobian,
# stiffness, mass, modes and static load; `rtctl check` checks it.
# Where every number comes from:
# - Each strut is today's strut of config/sim.yaml (its two chambers, oil damper and end
#   stops), and the gas, valve, bleed, MPC, limits and safety blocks are sim.yaml's, as in
#   config/platform.yaml.
# - The geometry is the cubic configuration (Preumont's ULB hexapod; Dehaeze's
#   cubic-configuration.org; Chen & McInroy 2000): the struts lie on six edges of a cube
#   standing on a corner. Here the cube's edge is 0.6 m and its centre 0.45 m above the base
#   plane; the joints are where the edges' lines cross the base plane (z = 0) and the payload
#   plane (z = 0.35 m), so each strut is 0.35 x sqrt(3) = 0.606 m long and leans 54.7 degrees
#   from vertical (s_z = 1 / sqrt(3)). Then sum s_i s_i^T = 2 I: the translational stiffness
#   is 2k = 36,132 N/m on every axis (k = 18,066 N/m, Eq. 4 at today's work point).
# - The payload: each strut carries today's 110 kgf along its axis when
#   m g = 6 x 110 kgf / sqrt(3), m = 381.05 kg: 381 kg here. Its centre of mass sits at the
#   cube's centre, 0.1 m above the payload plane, where translations and rotations decouple
#   (Dehaeze); a uniform disc 0.8 m across and 0.2 m high standing on the payload plane:
#   I_xx = I_yy = m (3 R^2 + H^2) / 12 = 16.5 kg m^2, I_zz = m R^2 / 2 = 30.5 kg m^2.
# - The struts' preload turning with them (f/l = 1,079 N / 0.606 m = 0.099 k) and the weight
#   soften it: the tangent stiffness (`rtctl platform`) is 29,014 N/m along every translation
#   (against 2k = 36,132), its modes 1.33 Hz (x and y, rocking), 1.39 Hz (z), 1.64 Hz (rx
#   and ry) and 3.08 Hz (rz) against J^T k J's 1.55 (x, y, z), 2.23 and 3.29 Hz: positive
#   definite, so the passive hexapod with all six struts stands. The geometry stays the
#   cube's (its closed form is the point of the comparison).
# A Stewart platform is statically determinate: with any one strut failed it has rank 5 and
# the payload is free in one direction (Liu, Zheng & Huang 2006), which `rtctl platform`
# shows as a mode at 0 Hz: with a strut vented the hexapod is a mechanism, and no stiffness
# (tangent or not) holds it; only the all-struts case can be stable. The base frame: x, y
# horizontal, z up (gravity along -z), metres.
# `rtctl run --config config/hexapod.yaml --fast --experiment EXPERIMENT` runs it on the sim.
kind: rig
name: cubic-hexapod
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
  stagger: true            # the twelve chambers' MPC steps spread over the period (README): not all on one tick
  solver: gain             # gain: the paper's law, clipped; qp: the limits inside the optimisation (README)
  qp: {pressure_margin: 0.1 kgf/cm2, slack_weight: 1.0e4, max_iterations: 100}   # used by solver: qp

# Twelve chambers, two per strut: the first pair written out (today's chambers), the rest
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

platform:
  layout:
    kind: cubic
    edge_m: 0.6
    centre_m: [0.0, 0.0, 0.45]
    base_height_m: 0.0
    payload_height_m: 0.35
    rotation_deg: -45.0              # a pair of base joints either side of +x
  payload:
    mass_kg: 381.0
    com_m: [0.0, 0.0, 0.45]       # at the cube's centre: the modes decouple
    inertia_kg_m2: [[16.5, 0.0, 0.0], [0.0, 16.5, 0.0], [0.0, 0.0, 30.5]]   # about the centre of mass
  struts:                       # in order of azimuth around the cube's diagonal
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
    s1: {lvdt: ai12, geophone: ai13}
    s2: {lvdt: ai14, geophone: ai15}
    s3: {lvdt: ai16, geophone: ai17}
    s4: {lvdt: ai18, geophone: ai19}
    s5: {lvdt: ai20, geophone: ai21}
    s6: {lvdt: ai22, geophone: ai23}
  accelerometers:               # body, point (m, base frame at rest), direction, channel
    base_1x: {body: base, point_m: [0.7649, 0.0000, 0.0], direction: [1, 0, 0], channel: ai24}
    base_1y: {body: base, point_m: [0.7649, 0.0000, 0.0], direction: [0, 1, 0], channel: ai25}
    base_1z: {body: base, point_m: [0.7649, 0.0000, 0.0], direction: [0, 0, 1], channel: ai26}
    base_2x: {body: base, point_m: [-0.3824, 0.6624, 0.0], direction: [1, 0, 0], channel: ai27}
    base_2y: {body: base, point_m: [-0.3824, 0.6624, 0.0], direction: [0, 1, 0], channel: ai28}
    base_2z: {body: base, point_m: [-0.3824, 0.6624, 0.0], direction: [0, 0, 1], channel: ai29}
    base_3x: {body: base, point_m: [-0.3825, -0.6624, 0.0], direction: [1, 0, 0], channel: ai30}
    base_3y: {body: base, point_m: [-0.3825, -0.6624, 0.0], direction: [0, 1, 0], channel: ai31}
    base_3z: {body: base, point_m: [-0.3825, -0.6624, 0.0], direction: [0, 0, 1], channel: ai32}
    payload_1x: {body: payload, point_m: [0.4472, 0.0000, 0.35], direction: [1, 0, 0], channel: ai33}
    payload_1y: {body: payload, point_m: [0.4472, 0.0000, 0.35], direction: [0, 1, 0], channel: ai34}
    payload_1z: {body: payload, point_m: [0.4472, 0.0000, 0.35], direction: [0, 0, 1], channel: ai35}
    payload_2x: {body: payload, point_m: [-0.2236, 0.3873, 0.35], direction: [1, 0, 0], channel: ai36}
    payload_2y: {body: payload, point_m: [-0.2236, 0.3873, 0.35], direction: [0, 1, 0], channel: ai37}
    payload_2z: {body: payload, point_m: [-0.2236, 0.3873, 0.35], direction: [0, 0, 1], channel: ai38}
    payload_3x: {body: payload, point_m: [-0.2236, -0.3873, 0.35], direction: [1, 0, 0], channel: ai39}
    payload_3y: {body: payload, point_m: [-0.2236, -0.3873, 0.35], direction: [0, 1, 0], channel: ai40}
    payload_3z: {body: payload, point_m: [-0.2236, -0.3873, 0.35], direction: [0, 0, 1], channel: ai41}
