"""The front panel (``rtctl panel``): a web page that watches a running rtctl or a recorded run.

A room above ``runtime/`` and ``analysis/``, which nothing of the daemon imports
(``tests/test_layering.py`` holds it): the panel is a process of its own that reads the
daemon's status socket and its live tap. With numpy alone: ``traces`` (the min/max levels of
each window), ``strip`` (what the state strip and the events list say), ``tf`` (the
transmissibility as the run goes), ``store`` (what a source keeps for the page), ``live`` (the
source on a running daemon) and ``replay`` (on a recorded run). With the ``panel`` extra
(``pip install 'rtctl[panel]'``: Bokeh): ``page`` (the Bokeh document) and ``server`` (Bokeh's
server, ``rtctl panel``). Nothing is imported here, so that importing the package costs
nothing.
"""
