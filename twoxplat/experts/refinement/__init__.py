"""Optimisers shared by ``refine``, the classical expert and the benchmarks: :mod:`.optimize` (the one Gaussian
optimiser) and :mod:`.epa` (explicit pose alignment of cameras against frozen Gaussians)."""
