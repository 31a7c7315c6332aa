"""The experts, by role (:mod:`.base` holds the registry and the protocols):

* :mod:`.geometry` — images -> cameras: ``da3`` (Depth Anything 3, learned) and ``sfm`` (pycolmap, classical);
* :mod:`.appearance` — posed images -> Gaussians: ``mvp`` (learned) and ``classical`` (MVS + optimisation);
* :mod:`.refinement` — the optimisers that ``refine`` and the classical expert share (Gaussians; EPA for cameras).

Weight files: :mod:`.checkpoints` (reading every published layout) and :mod:`.hub` (the supported repositories).
"""
