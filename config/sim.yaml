# rtctl rig config: the simulated rig, what `rtctl run --sim` uses.
# Its chambers are the paper's as reconstructed in NOTES.md, so each linearises to
# K = 2.22 kgf/cm^2/V, T = 0.7191 s at 4.4 kgf/cm^2 gauge. A 110 kg payload sits on the
# strut (see `strut:`); it rides free when an experiment gives `isolation:` or `excitation:`,
# and the piston is clamped (or driven by `motion:`) otherwise.
# Pressures carry unit and reference ("abs" or "gauge"); other keys name their unit.
kind: rig
name: sim-isolator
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
  stagger: false           # true: spread the chambers' MPC steps over the period (README)
  solver: gain             # gain: the paper's law, clipped; qp: the limits inside the optimisation (README)
  qp: {pressure_margin: 0.1 kgf/cm2, slack_weight: 1.0e4, max_iterations: 100}   # used by solver: qp

# The strut's geometry. Bore 80 mm (50 cm^2) under the piston; the rod (56 mm, 25 cm^2)
# takes half of the upper side. Each chamber holds 1.106 L with its reservoir, so its
# effective length l0 = V / A is 221 mm (lower) and 442 mm (upper). At the work point both
# chambers hold 4.4 kgf/cm2 gauge, and Eq. 3 in gauge pressure carries
#   m g = 4.4 kgf/cm2 x (50 - 25) cm2 = 110 kgf: the payload of strut.payload_kg.
# Eq. 4 at mid-stroke: k = n p0 (A_lower / l_lower + A_upper / l_upper)
#   = 1.2 x 532,818 Pa x (50e-4 / 0.2212 + 25e-4 / 0.4424) m = 18,066 N/m, so
#   f_n = sqrt(k / m) / (2 pi) = sqrt(18,066 / 110) / (2 pi) = 2.04 Hz,
# where pneumatic isolators have it (1-5 Hz). A lower f_n needs more volume per area (a
# bigger reservoir), which also slows the chamber; a higher one outruns the MPC (README).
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
  payload_kg: 110.0        # what the work points carry (above); rtctl check holds them to it
  # The oil damper (the upper, oil-filled chambers of Fig. 1, orifices open):
  #   zeta = c / (2 sqrt(k m)) = 141 / (2 sqrt(18,066 x 110)) = 0.05.
  # The chambers' bleed adds its own loss: the passive strut measures zeta of about 0.08.
  damping_n_s_per_m: 141.0
  stroke_limit_mm: 20.0    # the mechanical end stops, at +/- 20 mm

velocity:                  # the stroke rate ds/dt, for the velocity compensation of Sec. 5.4
  channel: ai2
  gain_m_s_per_v: 0.05     # 0.5 m/s full scale at 10 V
  compensation: true       # velocity feed-forward (Sec. 5.4)

payload_velocity:          # geophone on the payload: the outer loop's rate feedback
  channel: ai3
  gain_m_s_per_v: 0.025    # 40 V per m/s (with its amplifier): 0.25 m/s full scale
  natural_frequency_hz: 1.0   # its own resonance (data sheet): below it the reading falls off and
  damping_ratio: 0.7          # leads; experiments compensate it (isolation.geophone_extend_to_hz)

base_accel:                # accelerometer on the base: for the transmissibility
  channel: ai4
  gain_m_s2_per_v: 0.5     # 2 V per m/s^2: 5 m/s^2 full scale

stroke:                    # LVDT across the strut: payload minus base
  channel: ai5
  gain_mm_per_v: 2.5       # +/- 25 mm over +/- 10 V

limits:
  max_pressure: 5.8 kgf/cm2 gauge
  min_pressure: -0.2 kgf/cm2 gauge   # a little below atmosphere: noise at rest must not trip it
  max_stroke_mm: 15.0      # vent beyond this, before the end stops

safety:                    # a bench PC shares its cores; config/rig.yaml keeps the strict defaults
  overrun_consecutive: 20
  overrun_window_max: 200

sim:
  step_s: 0.0005           # internal integration step
  valve_time_constant_s: 0.005
  noise_pa: 150.0          # pressure sensor noise, 1 sigma
  sensor_noise: {payload_velocity_m_s: 2.0e-5, base_accel_m_s2: 2.0e-3, stroke_mm: 0.002}
  sensors:                 # what the sim's sensors add to the truth, as real ones do
    payload_velocity: {natural_frequency_hz: 1.0, damping_ratio: 0.7, offset_m_s: 2.0e-4}   # a 1 Hz geophone
    base_accel: {offset_m_s2: 0.02, drift_m_s2_per_s: 1.0e-5}    # an accelerometer's bias, drifting
    stroke: {offset_mm: 0.05}                                    # the LVDT's zero
  quantise: true           # 12-bit over the sensor range, as the PXI-6070E gives
  seed: 1
