"""Rasteriser backends (registry and interface follow)."""
