# rtctl rig config: the PXI-6070E test rig (NI-DAQmx backend).
# Same isolator as config/sim.yaml; the physics keys are used to linearise the chambers
# (model: physics). Once you have identified your own rig (`rtctl identify RUN`), paste
# its model blocks over `model: {source: physics}`.
# Pressures carry unit and reference ("abs" or "gauge"); other keys name their unit.
kind: rig
name: pxi6070e-isolator
backend: ni

loop:
  rate_hz: 1000            # I/O loop: safety checks, velocity feed-forward, recording
  timing: hardware         # the card's AI sample clock paces the loop; AO follows it
  priority: 80             # SCHED_FIFO priority of the loop thread
  helper_priority: 1       # the daemon's other threads and its writer: above ordinary processes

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
  stagger: false           # true: spread the chambers' MPC steps over the period (README)
  solver: gain             # gain: the paper's law, clipped; qp: the limits inside the optimisation (README)
  qp: {pressure_margin: 0.1 kgf/cm2, slack_weight: 1.0e4, max_iterations: 100}   # used by solver: qp

# The strut's geometry (as config/sim.yaml, which explains how f_n = 2.04 Hz follows): bore
# 50 cm2, rod 25 cm2, 1.106 L per chamber with its reservoir. Measure your strut's and put
# them here: the outer loop's force split and air-spring pressures use them.
chambers:
  upper:
    side: upper            # above the piston, around the rod: shrinks as the strut extends
    volume_l: 1.106
    area_cm2: 25.0         # bore minus rod
    work_point: 4.4 kgf/cm2 gauge
    model: {source: physics}
    limits_v: [0.0, 10.0]
    sensor: {channel: ai0, range_v: [0.0, 10.0], pressure_range: [0 kPa abs, 1000 kPa abs]}
    output: {channel: ao0, safe_v: 0.0, rest_v: 5.0}
  lower:
    side: lower            # under the piston, carries the payload: grows as the strut extends
    volume_l: 1.106
    area_cm2: 50.0
    work_point: 4.4 kgf/cm2 gauge
    model: {source: physics}
    limits_v: [0.0, 10.0]
    sensor: {channel: ai1, range_v: [0.0, 10.0], pressure_range: [0 kPa abs, 1000 kPa abs]}
    output: {channel: ao1, safe_v: 0.0, rest_v: 5.0}

strut:                     # the payload on the strut (Fig. 1)
  payload_kg: 110.0        # the work points must carry it: rtctl check says what they carry
  damping_n_s_per_m: 141.0 # the oil damper, orifices open (zeta 0.05 with Eq. 4's k)
  stroke_limit_mm: 20.0    # the mechanical end stops

velocity:                  # the stroke rate ds/dt, for the velocity compensation of Sec. 5.4
  channel: ai2
  gain_m_s_per_v: 0.05     # 0.5 m/s full scale at 10 V
  compensation: true       # velocity feed-forward (Sec. 5.4)

payload_velocity:          # geophone on the payload (with its amplifier): the outer loop's feedback
  channel: ai3
  gain_m_s_per_v: 0.025
  # natural_frequency_hz: 4.5   # its own resonance, from its data sheet (with damping_ratio): then
  # damping_ratio: 0.7          # the isolation experiments must say how to compensate it
# payload_accel: {channel: ai3, gain_m_s2_per_v: 0.5}   # or an accelerometer (isolation.sensor)

base_accel:                # accelerometer on the base: for rtctl transmissibility
  channel: ai4
  gain_m_s2_per_v: 0.5

stroke:                    # LVDT across the strut: payload minus base
  channel: ai5
  gain_mm_per_v: 2.5

limits:
  max_pressure: 5.8 kgf/cm2 gauge
  min_pressure: -0.2 kgf/cm2 gauge   # a little below atmosphere: noise at rest must not trip it
  max_stroke_mm: 15.0      # vent beyond this (armed once the payload has been lifted inside it)

tuning:                    # live tuning (rtctl set, README 'Live tuning')
  group: null              # besides the daemon's user, this group may tune (systemd/README.md)
  ramp_s: 1.0              # an outer-loop gain change goes from old to new over this
  min_interval_s: 1.0      # accepted changes at most this often

ni:
  device: PXI1Slot2        # as NI MAX names the card
  product_type: PXI-6070E  # checked at start: a different card is refused
  terminal_config: RSE
  heartbeat_line: port0/line0   # toggled every tick for the external watchdog relay
  # ai_pad_channel: ai15   # if the card refuses hardware timing of 3 AI channels (-200820)
  # grpc: {address: "127.0.0.1:31763", session: rtctl}   # a remote card (NI gRPC Device Server),
  #                                                      # or `rtctl simcard` for a dry run
