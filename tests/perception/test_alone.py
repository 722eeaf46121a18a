"""A plant on its own, as the NeRF scenes have it (``phenocli.nerf.scenes.scan_scene_map``): one
plant 1.4 m tall with a crown of 0.93 m on open ground, scanned from where the photos were taken.
Seen from a drone (``topdown``) or from one side (``pass``, with its two neighbours in the row),
the canopy path took its crown's bumps for five plants: with no neighbour the tops' spacing is
that of the bumps. In a greenhouse whose walls run all round, the stem path gave the plant the
whole room (filling the hole the walls enclose). In the trellis row (``rows``) the wire over the
plants at 1.70 m raised their tops to 1.72 m and a post with its piece of wire was a plant."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from phenocli.io.pointcloud import read_cloud
from phenocli.nerf.scenes import scan_scene_map
from phenocli.perception.detect import DetectParams, detect

# (scene, plants in the map: x of each, height)
SCENES = {"topdown": [(0.0, 1.40)], "pass": [(0.0, 1.40), (-1.6, 1.20), (1.6, 1.20)],
          "greenhouse": [(0.0, 1.40)], "rows": [(0.0, 1.40), (-1.6, 1.20), (1.6, 1.20)]}


@pytest.mark.parametrize("kind", sorted(SCENES))
def test_a_plant_on_its_own_is_one_plant(kind: str, tmp_path: Path) -> None:
    cloud = read_cloud(scan_scene_map(kind, tmp_path / "map.ply", n_views=16))
    inst = detect(cloud.xyz, DetectParams(), cloud.intensity).instances.instances
    want = SCENES[kind]
    assert len(inst) == len(want), [(i.center, i.size) for i in inst]
    for x, height in want:
        i = min(inst, key=lambda i: abs(i.center[0] - x) + abs(i.center[1]))
        assert np.hypot(i.center[0] - x, i.center[1]) < 0.06
        assert i.height == pytest.approx(height, abs=0.05)
        assert max(i.size[:2]) < 1.1  # the crown, not the room
