"""``pheno scene``: the hierarchy map (structure level and instance level) as files a simulator loads."""

from phenocli.scene.build import SceneInputs, build_scene_folder

__all__ = ["SceneInputs", "build_scene_folder"]
