"""pheno graph: rows against the truth rows, the eight nodes, no turn-round inside a row."""

from __future__ import annotations

import json
import math
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from phenocli.io.graph import read_graph
from phenocli.io.instances import Instance, InstanceSet, write_instances
from phenocli.io.truth import read_truth
from phenocli.perception.graph import build_graph
from phenocli.perception.rows import find_rows
from tests.conftest import run_pheno


def _layout(n_rows: int, per_row: list[int], yaw: float, spacing: float = 2.0, row_sp: float = 3.0,
            jitter: float = 0.05, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    pts, lab = [], []
    for r in range(n_rows):
        for k in range(per_row[r]):
            pts.append([k * spacing, r * row_sp])
            lab.append(r)
    xy = np.asarray(pts, float) + rng.normal(0, jitter, (len(pts), 2))
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    return xy @ R.T + [350_000.0, 4_200_000.0], np.asarray(lab)


def _same_partition(groups: list[np.ndarray], labels: np.ndarray) -> bool:
    return all(len(set(labels[g])) == 1 for g in groups) and len(groups) == len(set(labels))


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, 89.0, -63.0, 135.0])
def test_rows_any_direction_lengths_and_gaps(yaw_deg: float) -> None:
    xy, lab = _layout(4, [7, 5, 9, 3], math.radians(yaw_deg))
    keep = np.ones(len(xy), bool)
    keep[3] = keep[15] = False  # missing plants inside rows
    fit = find_rows(xy[keep])
    assert _same_partition(fit.rows, lab[keep])
    d = math.remainder(fit.direction - math.radians(yaw_deg), math.pi)
    assert abs(d) < math.radians(2)


def test_rows_with_an_outlier() -> None:
    xy, lab = _layout(3, [6, 6, 6], 0.4)
    out = np.vstack([xy, xy[2] + [0.3, 1.1]])  # a stray detection in an aisle
    fit = find_rows(out)
    assert len(fit.rows) == 3 and sum(len(r) for r in fit.rows) == len(out)
    assert _same_partition([r[r < len(xy)] for r in fit.rows], lab)


def test_rows_with_more_outliers_than_rows() -> None:
    """Bench legs or posts beside each row, one per row and more lone detections than rows:
    they still join the rows, and no aisle opens between a row and its stray."""
    xy, lab = _layout(3, [9, 9, 9], 0.4)
    normal = np.array([-math.sin(0.4), math.cos(0.4)])
    strays = xy[[1, 4, 10, 13, 19, 24]] + 0.9 * normal  # in the aisles, 0.9 m off their rows
    fit = find_rows(np.vstack([xy, strays]))
    assert len(fit.rows) == 3
    assert _same_partition([r[r < len(xy)] for r in fit.rows], lab)


def _instances(xy: np.ndarray, yaw: float) -> InstanceSet:
    return InstanceSet([Instance(k, (float(x), float(y), 0.0), (1.0, 0.8, 2.0), yaw, 2.0)
                        for k, (x, y) in enumerate(xy)])


def test_graph_structure() -> None:
    yaw = 0.5
    xy, _ = _layout(3, [5, 4, 6], yaw)
    gm = build_graph(_instances(xy, yaw), clearance=0.3)
    G = gm.graph
    n = len(xy)
    assert G.number_of_nodes() == 8 * n + 2 * len(gm.rows)
    assert sorted(i for r in gm.rows for i in r["instances"]) == list(range(n))
    kinds = nx.get_node_attributes(G, "kind")
    for k in range(n):
        mine = [v for v, d in G.nodes(data=True) if d.get("instance") == k]
        assert len(mine) == 8
        # corners are the box grown by the clearance
        c = np.array([G.nodes[v]["xy"] for v in mine])
        assert np.allclose(np.linalg.norm(c - xy[k], axis=1), math.hypot(0.8, 0.7))
    for a, b in G.edges():
        ha, hb = G.nodes[a]["heading"], G.nodes[b]["heading"]
        if kinds[a] == kinds[b] == "corner":
            assert abs(math.remainder(ha - hb, 2 * math.pi)) < 1e-6  # never turns inside a row
            assert G.nodes[a]["row"] == G.nodes[b]["row"]
            step = np.subtract(G.nodes[b]["xy"], G.nodes[a]["xy"])
            assert step @ [math.cos(ha), math.sin(ha)] >= -1e-9  # moves the way it heads
    # access nodes of neighbouring rows are linked both ways, and every node is reachable
    for r in range(len(gm.rows) - 1):
        assert G.has_edge(f"row{r}.start", f"row{r + 1}.start") and G.has_edge(f"row{r + 1}.end", f"row{r}.end")
    assert nx.is_strongly_connected(G)


@pytest.mark.parametrize("scene", ["orchard", "greenhouse"])
def test_graph_rows_match_truth(scene: str, request: pytest.FixtureRequest, tmp_path: Path) -> None:
    """Detected on the sample map, every instance lands in its true row (via pheno graph)."""
    src = request.getfixturevalue(f"{scene}_map")
    truth = read_truth(request.getfixturevalue(scene) / "truth")
    inst = tmp_path / "instances.json"
    run_pheno("detect", src, "-o", inst, "-q", check=True)
    out = tmp_path / "graph.json"
    run_pheno("graph", inst, "-o", out, "--preview", tmp_path / "graph.png", "-q", check=True)
    gm = read_graph(out)
    det = json.loads(inst.read_text())["instances"]
    tc = truth.plants.centers()[:, :2]
    trow = np.array([p.extra["row"] for p in truth.plants.instances])
    by_id = {d["id"]: np.array(d["center"][:2]) for d in det}
    assert sorted(i for r in gm.rows for i in r["instances"]) == sorted(by_id)
    assert len(gm.rows) == len(truth.rows)
    for r in gm.rows:
        true_rows = {int(trow[np.argmin(np.linalg.norm(tc - by_id[i], axis=1))]) for i in r["instances"]}
        assert len(true_rows) == 1
    assert (tmp_path / "graph.png").stat().st_size > 10_000


def test_graph_cli_bad_input(tmp_path: Path) -> None:
    bad = tmp_path / "i.json"
    bad.write_text('{"schema": "phenocli.instances/7", "instances": []}')
    out = tmp_path / "graph.json"
    proc = run_pheno("graph", bad, "-o", out)
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and "schema" in proc.stderr
    empty = tmp_path / "e.json"
    write_instances(empty, InstanceSet([]))
    proc = run_pheno("graph", empty, "-o", out)
    assert proc.returncode == 2 and "no instances" in proc.stderr
    assert not out.exists()
