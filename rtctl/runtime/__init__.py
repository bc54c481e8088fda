"""What runs on or beside the loop thread: the loop and its timing, safety, the recorder,
the status socket, the systemd notifications, the event log.

Layering: imports ``hal``, ``rtctl.control``, the base modules and this package, never the
commands above it (``tests/test_layering.py``).
"""
