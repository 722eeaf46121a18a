"""The trait series of a season: every visit's traits by farm-wide id (``season.csv``) and the
growth curves (one panel per trait, a line per plant).

A visit folder holds ``matched.json`` (``pheno match``) and, for the plants that got one,
``mesh/plant_<id>/traits.json`` (``pheno mesh``), ``<id>`` the visit's instance id (``0007``, as
extract-frames names the plants' folders, or ``7``).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from phenocli.errors import InputError
from phenocli.io.atomic import atomic_path, write_text
from phenocli.io.registry import Matched, read_matched
from phenocli.log import get_logger

__all__ = ["TRAITS", "SeasonParams", "collect_season", "plot_growth", "write_season_csv"]

log = get_logger(__name__)
TRAITS: tuple[tuple[str, str], ...] = (
    ("height_m", "height (m)"), ("crown_diameter_m", "crown diameter (m)"),
    ("crown_area_m2", "crown area (m²)"), ("volume_m3", "volume (m³)"),
    ("hull_volume_m3", "convex hull volume (m³)"))
"""The traits of the series: the mesh's traits.json key and the panel's label (``volume_m3`` is
empty where the mesh is not watertight; its convex hull's volume is always there)."""
LEGEND_MAX = 20
"""More plants than this are drawn without a legend (their colours repeat)."""
COLUMNS = ("visit", "date", "farm_id", "instance", "status", *(k for k, _ in TRAITS), "height_detect_m")


@dataclass
class SeasonParams:
    """Settings of ``pheno season``."""

    matched: str = "matched.json"
    """The matched instances' file name inside each visit folder."""
    meshes: str = "mesh"
    """The folder of the visit's meshes (``<meshes>/plant_<id>/traits.json``)."""


def _traits(path: Path) -> dict[str, Any]:
    from phenocli.io.meshfolder import read_traits

    return read_traits(path)


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def collect_season(visit_dirs: list[Path], params: SeasonParams) -> list[dict[str, Any]]:
    """One row per plant and visit (missing plants too, without traits), visits in date order
    (the order given where dates are absent)."""
    if not visit_dirs:
        raise InputError("no visit folders given")
    visits: list[tuple[Path, Matched]] = []
    for d in visit_dirs:
        f = d / params.matched
        if not f.exists():
            raise InputError(f"no {params.matched} here (run pheno match on the visit first)", d)
        visits.append((d, read_matched(f)))
    names = [m.visit for _, m in visits]
    if len(set(names)) != len(names):
        raise InputError(f"a visit is given twice ({', '.join(names)})")
    if all(m.date for _, m in visits):
        visits.sort(key=lambda x: str(x[1].date))
    rows: list[dict[str, Any]] = []
    for d, m in visits:
        for mi in sorted(m.instances, key=lambda x: x.farm_id):
            # extract-frames names plant folders plant_0007; plant_7 is taken too
            cands = [d / params.meshes / f"plant_{mi.instance.id:04d}" / "traits.json",
                     d / params.meshes / f"plant_{mi.instance.id}" / "traits.json"]
            tj = next((c for c in cands if c.exists()), None)
            t = _traits(tj) if tj is not None else {}
            rows.append({"visit": m.visit, "date": m.date or "", "farm_id": mi.farm_id, "instance": mi.instance.id,
                         "status": mi.status, **{k: _num(t.get(k)) for k, _ in TRAITS},
                         "height_detect_m": float(mi.instance.height)})
        rows.extend({"visit": m.visit, "date": m.date or "", "farm_id": p.farm_id, "instance": None,
                     "status": "missing", **{k: None for k, _ in TRAITS}, "height_detect_m": None}
                    for p in m.missing)
    return rows


def write_season_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r[k] is None else (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k]))
                    for k in COLUMNS})
    write_text(path, buf.getvalue())


def plot_growth(path: Path, rows: list[dict[str, Any]], title: str = "") -> int:
    """Growth curves: a panel per trait, a line per plant with at least one value; returns the
    number of plants drawn. Visits are placed by date when every visit has one."""
    import datetime as dt

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order: list[str] = []
    for r in rows:
        if r["visit"] not in order:
            order.append(r["visit"])
    dates = {r["visit"]: r["date"] for r in rows}
    use_dates = all(dates[v] for v in order)
    x_of = {v: (dt.date.fromisoformat(dates[v]) if use_dates else k) for k, v in enumerate(order)}
    fig, axes = plt.subplots(1, len(TRAITS), figsize=(3.8 * len(TRAITS), 3.6), squeeze=False)
    drawn: dict[int, Any] = {}  # farm id -> a line of it, for the legend
    ids = sorted({r["farm_id"] for r in rows})
    cmap = plt.get_cmap("tab20")
    for ax, (key, label) in zip(axes[0], TRAITS, strict=True):
        ax.set_title(label)
        if all(r[key] is None for r in rows):
            ax.text(0.5, 0.5, "no values\n(no watertight mesh)" if key == "volume_m3" else "no values",
                    ha="center", va="center", transform=ax.transAxes, color="0.4")
            ax.set_xticks([])
            ax.set_yticks([])
            continue
        for n, fid in enumerate(ids):
            pts = [(x_of[r["visit"]], r[key]) for r in rows if r["farm_id"] == fid and r[key] is not None]
            if not pts:
                continue
            xs, ys = zip(*pts, strict=True)
            drawn[fid] = ax.plot(xs, ys, "o-", color=cmap(n % 20), lw=1.4, ms=4, label=f"{fid}")[0]
        ax.grid(alpha=0.3)
        ax.set_xticks([x_of[v] for v in order], order if not use_dates else
                      [f"{v}\n{dates[v][5:]}" for v in order], fontsize=8)
    fig.suptitle(title or f"growth of {len(drawn)} plants over {len(order)} visits")
    fig.tight_layout()
    if drawn and len(drawn) <= LEGEND_MAX:
        fig.subplots_adjust(right=0.93)
        fig.legend([drawn[k] for k in sorted(drawn)], [str(k) for k in sorted(drawn)], title="farm_id",
                   fontsize=7, loc="center right")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    if not drawn:
        log.warning("no plant of any visit has a mesh's traits: the growth plot is empty")
    return len(drawn)
