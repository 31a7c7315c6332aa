"""MVP, the multi-view pyramid transformer: :mod:`.model` (the network), :mod:`.prope` (its camera-aware
attention), :mod:`.decode` (raw channels -> Gaussians), :mod:`.load` (weights), :mod:`.cost` (FLOPs, memory) and
:mod:`.run` (the ``splat`` adapter)."""
