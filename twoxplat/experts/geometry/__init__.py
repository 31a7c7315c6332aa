"""Geometry experts: images -> cameras (``poses``). Each has ``run.py``, its adapter (:mod:`twoxplat.experts.base`)."""
