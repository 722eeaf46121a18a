"""Make the synthetic visits a season config names (``synth:`` of recipes/season-*.yaml): visit K of
the farm with synth/visits.py, each into the folder its bags are read from.

    .venv/bin/python workflow/tools/make_visits.py recipes/season-sample.yaml

A visit whose truth is already there is kept. (``pheno synth --visit K`` is the command-line way.)
"""

from __future__ import annotations

import sys
from pathlib import Path

import yaml

from phenocli.synth.lidar import LidarModel
from phenocli.synth.phenotyping import PhenoParams
from phenocli.synth.scene import SceneParams
from phenocli.synth.survey import DriveParams
from phenocli.synth.visits import VisitParams, synthesize_visit


def main() -> None:
    cfg = yaml.safe_load(Path(sys.argv[1]).read_text())
    s = cfg["synth"]
    params = SceneParams.defaults(s["scene"])
    for k in ("rows", "plants_per_row"):
        if k in s:
            setattr(params, k, int(s[k]))
    lidar = LidarModel(columns=int(s.get("lidar_columns", 180)), rate_hz=float(s.get("lidar_rate", 2.0)),
                       max_range=float(s.get("max_range", 20.0)))
    drive = DriveParams(speed=float(s.get("speed", 1.5)))
    for k, v in enumerate(cfg["visits"]):
        out = Path(v["survey"]).parent
        if (out / "truth" / "truth.json").exists():
            continue
        vp = VisitParams(visit=int(v.get("index", k)), first_date=str(cfg["visits"][0]["date"]))
        pheno = PhenoParams(speed_sample=float(s.get("sample_speed", 0.6)))
        pheno.camera.jpeg_quality = int(s.get("jpeg_quality", 80))
        res = synthesize_visit(out, params, int(s["seed"]), vp, lidar, drive, "rosbag1", pheno)
        print(f"visit {v['name']}: {out} ({len(res.scene.plants)} plants, {res.n_images} images)", file=sys.stderr)


if __name__ == "__main__":
    main()
