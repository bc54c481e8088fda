"""The front panel (``rtctl panel``): a web page that watches a running rtctl or a recorded run.

A room above ``runtime/`` and ``analysis/``, which nothing of the daemon imports
(``tests/test_layering.py`` holds it): the panel is a process of its own that reads the
daemon's status socket and its live tap. ``traces`` (min/max levels), ``strip`` (the state
strip's and the events' words), ``tf`` (the transmissibility as the run goes) and
``sources`` (a daemon, a recorded run) need numpy alone; ``page`` (the Bokeh document) and
``server`` (Bokeh's server, ``rtctl panel``) need the ``panel`` extra:
``pip install 'rtctl[panel]'``. Nothing is imported here, so that importing the package
costs nothing.
"""
