"""rtctl: real-time MPC pressure control of a pneumatic active vibration isolator."""

import os

__version__ = "0.1.0"

# numpy's BLAS would start one thread per core at import. rtctl's matrices are at most
# Hp x Hp (16 x 16) and are built once, before the loop, so those threads never help; with
# memory locked for the loop (mlockall) each of them pins its buffers: about 75 MB of the
# daemon's 420 MB RSS on a 2-core machine. Set before anything of rtctl imports numpy; a
# value the user set wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
