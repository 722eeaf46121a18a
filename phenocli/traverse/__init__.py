"""Traversability (paper III-B-3): risk grid Υ from θ, slope and step, obstacle polygons."""

from phenocli.traverse.polygons import ObstacleIndex, obstacle_polygons, write_obstacles_geojson
from phenocli.traverse.risk import TraverseParams, compute_traverse

__all__ = ["ObstacleIndex", "TraverseParams", "compute_traverse", "obstacle_polygons",
           "write_obstacles_geojson"]
