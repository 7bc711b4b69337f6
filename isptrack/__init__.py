"""isptrack: inertial/magnetic body tracking, the pure library.

Nothing in this package opens a port, starts a thread, sleeps or reads a clock: every function takes
arrays and plain data and returns the same, so it can be reused offline (replay, analysis, notebooks).
The daemon around it lives in the sibling package ``service``.
"""

__version__ = "0.1.0"
