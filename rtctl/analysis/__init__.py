"""What reads a finished run folder: tracking metrics, plots and export, identification.

Layering: may import ``rtctl.runtime`` (to read the recorded data) and ``rtctl.control``,
never the commands above it (``tests/test_layering.py``).
"""
