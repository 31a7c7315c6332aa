"""Depth Anything 3: :mod:`.model` (the network), :mod:`.load` (weights), :mod:`.cost` (FLOPs, memory),
:mod:`.normalize` (2Xplat's camera normalisation) and :mod:`.run` (the ``poses`` adapter)."""
