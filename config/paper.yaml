# rtctl rig config: the paper's own rig, simulated (issue 20). Its chambers are the paper's
# as reconstructed in ../shared/paper/NOTES.md: each holds 1.106 L with half-length l0 =
# 19 mm (so a piston area A = V / l0 = 582 cm^2), and linearises to K = 2.22 kgf/cm^2/V,
# T = 0.7191 s at 4.4 kgf/cm^2 gauge (tests/test_physics.py holds Fig. 3's stiffness ratio
# and K, T on this file). No payload rides on it: the piston is clamped, or driven by an
# experiment's motion: (Fig. 15's velocity disturbance). config/sim.yaml is the isolation
# strut (a 50/25 cm^2 piston, a 110 kg payload), on which the paper's figures do not hold.
# Pressures carry unit and reference ("abs" or "gauge"); other keys name their unit.
kind: rig
name: sim-paper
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
  stagger: false
  solver: gain
  qp: {pressure_margin: 0.1 kgf/cm2, slack_weight: 1.0e4, max_iterations: 100}   # used by solver: qp

chambers:
  upper:
    side: upper            # volume grows with stroke
    volume_l: 1.106
    half_length_mm: 19.0
    work_point: 4.4 kgf/cm2 gauge
    model: {source: physics}
    limits_v: [0.0, 10.0]
    sensor: {channel: ai0, range_v: [0.0, 10.0], pressure_range: [0 kPa abs, 1000 kPa abs]}
    output: {channel: ao0, safe_v: 0.0, rest_v: 5.0}
  lower:
    side: lower            # volume shrinks with stroke
    volume_l: 1.106
    half_length_mm: 19.0
    work_point: 4.4 kgf/cm2 gauge
    model: {source: physics}
    limits_v: [0.0, 10.0]
    sensor: {channel: ai1, range_v: [0.0, 10.0], pressure_range: [0 kPa abs, 1000 kPa abs]}
    output: {channel: ao1, safe_v: 0.0, rest_v: 5.0}

velocity:                  # the piston's velocity, for the velocity compensation of Sec. 5.4
  channel: ai2
  gain_m_s_per_v: 0.05     # 0.5 m/s full scale at 10 V
  compensation: true       # velocity feed-forward (Sec. 5.4)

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
