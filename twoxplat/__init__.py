"""2xplat: pose-free feed-forward 3D Gaussian splatting as a COLMAP-style tool.

Stages exchange COLMAP models (cameras/images/points3D) and INRIA-layout .ply Gaussians on disk.
"""

__version__ = "0.1.0"
