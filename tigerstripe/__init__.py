"""tigerstripe: an open closed-loop simulator for autonomous planetary landing.

The face of the project is one command, ``tigerstripe``, with subcommands
(see :mod:`tigerstripe.cli`). The work is done by four packages that meet
only through the wire protocol and the scene files:

- :mod:`protocol`: the sans-IO wire protocol (framing, messages, SPEC.md);
- :mod:`sensor_server`: terrain, camera/thermal rendering, Lidar, the daemon;
- :mod:`gnc_client`: truth dynamics, IMU, navigation, hazard avoidance,
  guidance, control, the landing loop and campaigns;
- :mod:`scenes`: scene schema, bodies and frames, shared by both sides.
"""
import os as _os

# One BLAS thread unless the user asks for more, before anything imports numpy: multi-threaded
# BLAS sums large covariance products in a different order, so a standalone `tigerstripe land`
# would drift from the same seed's campaign run (Dask starts its workers single-threaded);
# single-threaded, they agree bit for bit.
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_name, "1")

__version__ = "0.2.0"
