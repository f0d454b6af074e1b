"""flightfuse: offline, staged reprocessing of UAV flight logs.

Conventions used everywhere in this package (REP-103):
SI units (rad/s, m/s^2, m, s), timestamps as int64 nanoseconds, world frame ENU,
body frame FLU, quaternions ordered (w, x, y, z) and rotating body -> world.
"""

__version__ = "0.1.0"
