"""``pheno match``: farm-wide plant ids for a visit's instances, against the farm registry."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, build_params, check_suffix, start, write_settings


def match_command(
    ctx: typer.Context,
    instances: Annotated[Path, typer.Argument(help="The visit's instances.json (pheno detect).")],
    registry: Annotated[Path, typer.Option(help="The farm's registry.json; when it does not exist the visit "
                                           "starts it.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="matched.json to write.")],
    map: Annotated[Optional[Path], typer.Option("--map", help="The visit's map.ply, for ICP on the maps.")] = None,
    registry_map: Annotated[Optional[Path], typer.Option(
        help="The registry's reference map (default: the one the registry records).")] = None,
    registry_out: Annotated[Optional[Path], typer.Option(
        help="Write the extended registry here instead of over --registry.")] = None,
    visit: Annotated[Optional[str], typer.Option(help="The visit's name (default: the instances' folder).")] = None,
    date: Annotated[Optional[str], typer.Option(help="The visit's date, e.g. 2026-05-04.")] = None,
    gate: Annotated[Optional[float], typer.Option(
        help="Alignment and assignment distance (m; default a share of the plant spacing).")] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Align the visit to the registry (coarse by the plant layout, fine by ICP on the maps when
    --map is given), give each instance a farm-wide id (Hungarian assignment within the gate) with
    status matched or new, name the registry's plants not seen, and extend the registry. A visit
    of another farm is refused. Alignment settings are in \\[match.align] of --config
    (phenocli.season.register.AlignParams).

    Example: pheno match v2/instances.json --registry season/registry.json -o v2/matched.json --map v2/map.ply
    """
    start(ctx, verbose, quiet, seed)
    from dataclasses import asdict, replace

    from phenocli.season.match import MatchParams, match_files

    check_suffix(output, "output", ".json")
    check_suffix(registry, "--registry", ".json")
    check_suffix(registry_out, "--registry-out", ".json")
    params = build_params(MatchParams, ctx, config)
    if gate is not None:
        params = replace(params, align=replace(params.align, gate=gate), assign_gate=gate)
    matched, reg = match_files(instances, registry, output, params, registry_out=registry_out, visit_map=map,
                               registry_map=registry_map, name=visit, date=date)
    write_settings(output, ctx, {"params": asdict(params)})
    if not quiet:
        n_new = sum(m.status == "new" for m in matched.instances)
        typer.echo(f"wrote {output} (visit {matched.visit}: {len(matched.instances) - n_new} matched, {n_new} new, "
                   f"{len(matched.missing)} missing) and {registry_out or registry} ({len(reg.plants)} plants, "
                   f"{len(reg.visits)} visits)", err=True)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("match", no_args_is_help=True)(match_command)
