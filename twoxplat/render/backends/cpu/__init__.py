"""CPU backend: numba kernels (being moved here from :mod:`twoxplat.render.cpu`)."""
