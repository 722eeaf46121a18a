"""Geometry from a radiance field: density grid, marching cubes, clean-up, UVs, texture, traits."""
