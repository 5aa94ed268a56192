"""The applications built on the core library: the ``jax4wis`` command line, the studies
(``reproduce``, LSTM and controller tuning) and their figures.

The core (``jax4wis.*`` outside this package) never imports from here
(``tests/test_layout.py`` checks it)."""
