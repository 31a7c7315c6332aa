"""2xplat: pose-free feed-forward 3D Gaussian splatting as a COLMAP-style tool.

Stages exchange COLMAP models (cameras/images/points3D) and INRIA-layout .ply Gaussians on disk.
"""

import os

__version__ = "0.1.0"

# OpenMP threads that spin while waiting make torch and numba much slower whenever another process shares the
# cores (measured: 818 ms -> 169 ms for one render on a loaded 2-core machine). Must be set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
