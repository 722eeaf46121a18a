"""Camera poses of extracted frames: odometry/tf, pycolmap SfM, refinement (``pheno pose``)."""

from phenocli.pose.estimate import PoseReport, PoseSettings, estimate_poses, parse_intrinsics

__all__ = ["PoseReport", "PoseSettings", "estimate_poses", "parse_intrinsics"]
