"""The two experts: geometry (Depth Anything 3, :mod:`.da3`) and appearance (MVP, :mod:`.mvp`).

Checkpoint reading shared by both lives in :mod:`.checkpoints`.
"""
