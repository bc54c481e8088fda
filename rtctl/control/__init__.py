"""The cascade's control laws and what they are built from (no I/O, no threads).

- :mod:`rtctl.control.isolation`: the outer loop, rate feedback from the payload's velocity
  to the chambers' pressure setpoints (Sec. 3, Fig. 4);
- :mod:`rtctl.control.pressure`: the inner loop, the paper's MPC pressure control per chamber;
- :mod:`rtctl.control.mpc` designs its gain (Eqs. 19-36), :mod:`rtctl.control.gainlaw`
  applies it every MPC step (Eqs. 37-44), :mod:`rtctl.control.linearize` gives each chamber's
  first-order model (Eqs. 14-18), :mod:`rtctl.control.profile` the experiment's setpoints.

Layering: imports only ``hal``, ``rtctl.units``, ``rtctl.errors`` and this package
(``tests/test_layering.py``).
"""
