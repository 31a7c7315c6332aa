"""Structure from motion with pycolmap: :mod:`.reconstruct` (the pycolmap calls) and :mod:`.run` (the ``poses``
adapter)."""
