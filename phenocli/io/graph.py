"""``graph.json``: rows and the graph map the planner walks (SPEC.md).

``{"schema": "phenocli.graph/1", "frame": "map", "direction", "clearance",
"rows": [{"id", "instances", "ends": [start_node, end_node], "direction", "offset"}],
"graph": <networkx node-link data of a DiGraph, edges under "edges">}``. Nodes carry ``kind``
(``corner`` | ``access``), ``instance`` (-1 for access nodes), ``row``, ``xy`` and ``heading``
(radians, the travel direction at that node); edges carry ``length`` (m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from phenocli.errors import InputError
from phenocli.io.artefact import check_schema, load_json, require, schema_tag
from phenocli.io.atomic import write_json

__all__ = ["SCHEMA", "GraphMap", "read_graph", "write_graph"]

KIND, VERSION = "graph", 1
SCHEMA = schema_tag(KIND, VERSION)
NODE_KINDS = ("corner", "access")


@dataclass
class GraphMap:
    rows: list[dict[str, Any]]
    graph: Any
    """networkx.DiGraph"""
    frame: str = "map"
    meta: dict[str, Any] = field(default_factory=dict)


def write_graph(path: str | Path, gm: GraphMap) -> None:
    import networkx as nx

    data: dict[str, Any] = {"schema": SCHEMA, "frame": gm.frame}
    data.update(gm.meta)
    data["rows"] = gm.rows
    data["graph"] = nx.node_link_data(gm.graph, edges="edges")
    write_json(path, data)


def read_graph(path: str | Path) -> GraphMap:
    import networkx as nx

    p = Path(path)
    data = load_json(p)
    check_schema(data, KIND, (VERSION,), p)
    rows = require(data, "rows", list, p)
    g = require(data, "graph", dict, p)
    try:
        G = nx.node_link_graph(g, directed=True, edges="edges")
    except (KeyError, TypeError, nx.NetworkXError) as exc:
        raise InputError(f"field 'graph' is not networkx node-link data: {exc}", p) from exc
    for n, attrs in G.nodes(data=True):
        where = f"graph.nodes[{n!r}]"
        if attrs.get("kind") not in NODE_KINDS:
            raise InputError(f"{where}.kind must be one of {', '.join(NODE_KINDS)}", p)
        xy = attrs.get("xy")
        if (not isinstance(xy, list) or len(xy) != 2
                or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in xy)):
            raise InputError(f"{where}.xy must be two finite numbers", p)
        if not isinstance(attrs.get("heading"), (int, float)):
            raise InputError(f"{where}.heading must be a number", p)
    for k, r in enumerate(rows):
        ends = require(r, "ends", list, p, f"rows[{k}]")
        require(r, "instances", list, p, f"rows[{k}]")
        for e in ends:
            if e not in G:
                raise InputError(f"rows[{k}].ends names node {e!r} that is not in the graph", p)
    meta = {k: v for k, v in data.items() if k not in ("schema", "frame", "rows", "graph")}
    return GraphMap(rows, G, str(data.get("frame", "map")), meta)
