"""Real point clouds from ../shared/data (skipped when absent): CSF on the ISPRS filter test,
the detector and the rows on a pine plantation plot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from phenocli.io.pointcloud import read_cloud
from phenocli.perception.detect import detect
from phenocli.perception.graph import build_graph
from phenocli.perception.ground import CSFParams, csf_ground

pytestmark = pytest.mark.shared

ISPRS_SAMPLES = ["samp11", "samp12", "samp21", "samp22", "samp23", "samp24", "samp31", "samp41",
                 "samp42", "samp51", "samp52", "samp53", "samp54", "samp61", "samp71"]


def isprs_total_error(shared: Path, sample: str, params: CSFParams) -> float:
    """Share of points CSF classifies otherwise than the reference (ground = in -ground.pcd)."""
    from scipy.spatial import cKDTree

    d = shared / "pointclouds" / "isprs"
    allp = read_cloud(d / f"{sample}-utm.pcd").xyz
    ref = read_cloud(d / f"{sample}-utm-ground.pcd").xyz
    origin = np.floor(allp.min(axis=0))
    dist, _ = cKDTree(ref - origin).query(allp - origin)
    truth = dist < 1e-3
    pred = csf_ground(allp - origin, params)
    return float(np.mean(pred != truth))


ISPRS_PARAMS = CSFParams(cloth_resolution=1.0, class_threshold=0.5, rigidness=2, slope_smooth=True)


@pytest.mark.parametrize("sample", ["samp11", "samp51", "samp61"])
def test_csf_on_isprs(shared_data: Path, sample: str) -> None:
    # measured 36 / 18 / 12 % here with these settings (the CSF paper reports about 4.4 % mean
    # over the 15 samples with tuned settings); this guards against regressions only
    assert isprs_total_error(shared_data, sample, ISPRS_PARAMS) < 0.40


def test_pine_plot(shared_data: Path) -> None:
    cloud = read_cloud(shared_data / "pointclouds" / "treels" / "pine_plot.laz")
    det = detect(cloud.xyz, slope_params())
    n = len(det.instances.instances)
    assert 14 <= n <= 30, n  # about 17 stems; branches and understory add some (26 measured)
    assert all(i.height > 5 for i in det.instances.instances if i.extra["stem_visible"])
    gm = build_graph(det.instances)
    assert 3 <= len(gm.rows) <= 6
    assert sorted(i for r in gm.rows for i in r["instances"]) == [i.id for i in det.instances.instances]


def slope_params():  # type: ignore[no-untyped-def]
    from phenocli.perception.detect import DetectParams

    return DetectParams(csf=CSFParams.for_slopes())
