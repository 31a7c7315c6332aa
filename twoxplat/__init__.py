"""2xplat: pose-free feed-forward 3D Gaussian splatting as a COLMAP-style tool.

Stages exchange COLMAP models (cameras/images/points3D) and INRIA-layout .ply Gaussians on disk.
"""

import os

__version__ = "0.1.0"

# OpenMP threads that spin long while waiting make torch and numba much slower whenever another process shares the
# cores (libgomp's default spin: 818 ms -> 169 ms for one render on a loaded 2-core machine with no spinning), but
# waking sleeping threads for every parallel region costs time too. A short spin (2000 rounds, ~0.1 ms) was the
# better of the two in alternating runs of the 1-view rasteriser step on 2 cores: median 66 vs 71 ms idle, 98 vs
# 112 ms beside two busy processes. Must be set before torch and numba start their OpenMP runtimes.
if "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ:
    os.environ["OMP_WAIT_POLICY"] = "ACTIVE"
    os.environ["GOMP_SPINCOUNT"] = "2000"
