"""Growth against the truth: for each farm plant with a mesh on two visits, the change of each
trait between them (season.csv) against the truth's change (each visit's truth, synth/visits.py),
as the error in % of the true change. Also the LiDAR height of every matched plant
(``height_detect_m``, from the map's instances, for all plants and not only those with a mesh)
against the truth's height change. Prints each pair as JSON, then a summary: per trait the
number of plant pairs and the median absolute error in % of the true change.

    .venv/bin/python workflow/tools/growth_figures.py WORK/season/season.csv VISIT_DIR=TRUTH_DIR ...

VISIT_DIR is the workflow's visit folder (matched.json), TRUTH_DIR the synthetic visit (truth/).
The truth's traits are measured again on each truth plant's mesh with the current
``meshing.traits.plant_traits`` (the one definition the meshes are measured with), so visits
synthesised before a change of that definition are still compared like with like.
"""

from __future__ import annotations

import csv
import itertools
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from phenocli.io.registry import read_matched
from phenocli.io.truth import read_truth

TRAITS = ("height_m", "crown_diameter_m", "crown_area_m2", "volume_m3")


def _truth_traits(tr: Any, k: int) -> dict:
    """The truth plant's traits, measured on its mesh now (the stored ones where it has none)."""
    import trimesh

    from phenocli.meshing.traits import plant_traits

    inst = tr.plants.instances[k]
    path = tr.root / str(inst.extra.get("mesh", ""))
    if not inst.extra.get("mesh") or not path.is_file():
        return dict(inst.extra["traits"])
    m = trimesh.load(path, process=False, force="mesh")
    v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    return plant_traits(v, f, ground_z=float(inst.center[2]))


def main() -> None:
    with Path(sys.argv[1]).open() as f:
        rows = list(csv.DictReader(f))
    truth_of: dict[tuple[str, int], dict] = {}  # (visit, farm_id) -> truth traits
    for arg in sys.argv[2:]:
        vdir, tdir = (Path(x) for x in arg.split("=", 1))
        m = read_matched(vdir / "matched.json")
        tr = read_truth(tdir)
        tp = tr.plants.centers()
        d, j = cKDTree(tp[:, :2]).query(np.array([mi.instance.center for mi in m.instances])[:, :2])
        for mi, dd, jj in zip(m.instances, d, j, strict=True):
            if dd < 0.25:
                truth_of[(m.visit, mi.farm_id)] = _truth_traits(tr, int(jj))
    by_plant: dict[int, list[dict]] = {}
    for r in rows:
        if r["height_m"] or r.get("height_detect_m"):
            by_plant.setdefault(int(r["farm_id"]), []).append(r)
    out = []
    errors: dict[str, list[float]] = {}
    for fid, rs in sorted(by_plant.items()):
        for a, b in itertools.pairwise(rs):
            ta, tb = truth_of.get((a["visit"], fid)), truth_of.get((b["visit"], fid))
            if ta is None or tb is None:
                continue
            rec: dict = {"farm_id": fid, "from": a["visit"], "to": b["visit"]}
            for k, tk in [(t, t) for t in TRAITS] + [("height_detect_m", "height_m")]:
                if a.get(k) and b.get(k) and ta.get(tk) and tb.get(tk):
                    dm, dt = float(b[k]) - float(a[k]), tb[tk] - ta[tk]
                    if abs(dt) < 1e-9:
                        continue
                    err = 100 * (dm - dt) / abs(dt)
                    rec[k] = {"measured": dm, "true": dt, "error_pct_of_true": err}
                    errors.setdefault(k, []).append(err)
            out.append(rec)
    print(json.dumps(out, indent=1))
    print(f"{'trait':<18}{'pairs':>6}{'median |error| % of true growth':>34}{'median error %':>16}")
    for k, e in errors.items():
        print(f"{k:<18}{len(e):>6}{float(np.median(np.abs(e))):>34.1f}{float(np.median(e)):>16.1f}")


if __name__ == "__main__":
    main()
