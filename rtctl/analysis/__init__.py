"""What reads a finished run folder: tracking metrics, plots and export, identification, the
transmissibility (:mod:`rtctl.analysis.transmissibility`) and what the linearised cascade
predicts of it (:mod:`rtctl.analysis.cascade`).

Layering: may import ``rtctl.runtime`` (to read the recorded data) and ``rtctl.control``,
never the commands above it (``tests/test_layering.py``).
"""
