"""Appearance experts: posed images -> Gaussians (``splat``). Each has ``run.py``, its adapter
(:mod:`twoxplat.experts.base`)."""
