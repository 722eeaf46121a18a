"""``pheno season``: the trait series of a season's visits and their growth curves."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, build_params, start, write_settings


def season_command(
    ctx: typer.Context,
    visits: Annotated[list[Path], typer.Argument(help="Visit folders, each with matched.json and mesh/.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Folder for season.csv and growth.png.")],
    meshes: Annotated[Optional[str], typer.Option(help="The meshes' folder inside each visit (default mesh).")] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Collect every visit's traits by farm-wide id into season.csv (visit, date, farm_id, instance,
    status, height, crown diameter, crown area, volume; missing plants too) and draw growth.png,
    a panel per trait and a line per plant.

    Example: pheno season work/v1 work/v2 work/v3 -o season/
    """
    start(ctx, verbose, quiet, seed)
    from dataclasses import asdict

    from phenocli.season.series import SeasonParams, collect_season, plot_growth, write_season_csv

    params = build_params(SeasonParams, ctx, config, meshes=meshes)
    rows = collect_season(visits, params)
    output.mkdir(parents=True, exist_ok=True)
    write_season_csv(output / "season.csv", rows)
    n = plot_growth(output / "growth.png", rows)
    write_settings(output, ctx, {"params": asdict(params)})
    if not quiet:
        typer.echo(f"wrote {output / 'season.csv'} ({len(rows)} rows, {len(visits)} visits) and "
                   f"{output / 'growth.png'} ({n} plants with traits)", err=True)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("season", no_args_is_help=True)(season_command)
