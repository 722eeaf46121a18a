"""The structure map: scans from a survey bag placed in the map frame and voxel-downsampled."""

from phenocli.mapping.build import MapReport, MapSettings, clean_cloud, map_from_bag
from phenocli.mapping.voxel import VoxelAccumulator, voxel_downsample

__all__ = ["MapReport", "MapSettings", "VoxelAccumulator", "clean_cloud", "map_from_bag", "voxel_downsample"]
