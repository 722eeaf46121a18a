"""``pheno graph``: rows and the graph map from plant instances."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, build_params, check_suffix, start, write_settings


def graph_command(
    ctx: typer.Context,
    instances: Annotated[Path, typer.Argument(help="instances.json from pheno detect.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="graph.json to write.")],
    preview: Annotated[Optional[Path], typer.Option(help="PNG of rows, nodes and edges.")] = None,
    clearance: Annotated[Optional[float], typer.Option(help="Margin around each plant's box (m; default "
                                                       "0.3).")] = None,
    row_direction: Annotated[Optional[float], typer.Option(help="Row direction in degrees "
                                                           "(found from the centres when unset).")] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Find rows (Hough line detection over the instance centres), put eight nodes on each
    instance (four grown corners x two travel directions) and two access nodes per row, and
    link them so that a route turns round only at access nodes. access_distance and
    row_tolerance (phenocli.perception.graph.GraphParams) are set in \\[graph] of --config.

    Example: pheno graph instances.json -o graph.json --preview graph.png
    """
    start(ctx, verbose, quiet, seed)
    from dataclasses import asdict

    from phenocli.errors import InputError
    from phenocli.io.graph import write_graph
    from phenocli.io.instances import read_instances
    from phenocli.perception.graph import GraphParams, build_graph, render_graph

    check_suffix(output, "output", ".json")
    check_suffix(preview, "preview", ".png")
    params = build_params(GraphParams, ctx, config, clearance=clearance, row_direction_deg=row_direction)
    inst = read_instances(instances)
    if not inst.instances:
        raise InputError("holds no instances: nothing to build a graph from", instances)
    gm = build_graph(inst, params)
    gm.meta["instances"] = str(instances)
    write_graph(output, gm)
    write_settings(output, ctx, {"params": asdict(params)})
    if preview is not None:
        render_graph(inst, gm, str(preview), title=f"{output.name}: {len(gm.rows)} rows, "
                     f"{gm.graph.number_of_nodes()} nodes, {gm.graph.number_of_edges()} edges")
    if not quiet:
        typer.echo(f"wrote {output} ({len(gm.rows)} rows, {gm.graph.number_of_nodes()} nodes)", err=True)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("graph", no_args_is_help=True)(graph_command)
