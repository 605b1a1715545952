"""Whole-pipeline commands: ``merg3r run`` and ``merg3r demo``."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer

from merg3r_flow.errors import UserError
from merg3r_flow.pipeline import Pipeline

SetOption = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="a stage parameter, STAGE.KEY=VALUE (repeatable), e.g. --set partition.subset_size=60",
    ),
]


def _reports_table(reports: list, title: str, workspace: Path | None = None) -> None:
    from rich.console import Console
    from rich.table import Table

    from merg3r_flow.run_pipeline import key_counts

    table = Table(title=title)
    for column, justify in (
        ("stage", "left"),
        ("result", "left"),
        ("time (s)", "right"),
        ("peak RSS (MiB)", "right"),
        ("key counts", "left"),
    ):
        table.add_column(column, justify=justify)  # type: ignore[arg-type]
    for r in reports:
        table.add_row(
            r.stage,
            "FAILED" if r.failed else "ran" if r.ran else "fresh",
            f"{r.wall_time_s:.1f}" if r.ran else "-",
            f"{r.peak_rss_bytes / 2**20:.0f}" if r.ran else "-",
            key_counts(r.summary),
        )
    total = sum(r.wall_time_s for r in reports)
    table.caption = f"{sum(r.ran for r in reports)} of {len(reports)} stages ran in {total:.1f} s"
    failed = next((r for r in reports if r.failed), None)
    if failed is not None:
        table.caption += f"; {failed.stage} failed (the error is below)"
    Console(highlight=False).print(table)
    lost = _lost_images_line(reports, workspace or Path("W"))
    if lost:
        Console(highlight=False).print(lost, markup=False)


def _lost_images_line(reports: list, workspace: Path) -> str | None:
    """One line on the images that the exported model lacks, by stage (None: none lost)."""
    export = next((r for r in reports if r.stage == "export"), None)
    if export is None or not export.summary.get("unregistered_by_stage"):
        return None
    by_stage = export.summary["unregistered_by_stage"]
    total = sum(by_stage.values())
    where = ", ".join(f"{stage} {count}" for stage, count in by_stage.items())
    return (
        f"{total} of {export.summary.get('catalogued', '?')} images are not in the model "
        f"({where}); why, per image: {workspace / 'export' / 'images.parquet'} "
        f"(`merg3r inspect {workspace} export`)"
    )


#: exit code of a run whose model holds too few of the usable images (see ``--min-registered``)
PARTIAL_EXIT = 3


def registered_share(reports: list) -> tuple[int, int] | None:
    """(registered, usable) images of the exported model from the export report (usable: the
    catalogued images that embed did not set aside as bad files or duplicates); None without an
    export report."""
    export = next((r for r in reports if r.stage == "export"), None)
    if export is None or "catalogued" not in export.summary:
        return None
    by_stage = export.summary.get("unregistered_by_stage") or {}
    usable = int(export.summary["catalogued"]) - int(by_stage.get("embed", 0))
    lost = sum(int(v) for k, v in by_stage.items() if k != "embed")
    return max(usable - lost, 0), usable


def _partial_model_line(reports: list, minimum: float) -> str | None:
    """The loud line of a model below ``minimum`` (a fraction) of the usable images."""
    share = registered_share(reports)
    if share is None or share[1] == 0 or share[0] >= minimum * share[1]:
        return None
    registered, usable = share
    return (
        f"PARTIAL MODEL: only {registered} of {usable} usable images are registered "
        f"({100 * registered / usable:.0f}% < {100 * minimum:.0f}%); the exit code is "
        f"{PARTIAL_EXIT}. Pass --accept-partial to accept it, or --min-registered 0 to never check"
    )


def _live(report) -> None:
    from rich.console import Console

    if report.failed:  # the error itself is printed once, last
        return
    what = f"done in {report.wall_time_s:.1f} s ({report.reason})" if report.ran else "fresh"
    Console(highlight=False, stderr=True).print(f"[bold]{report.stage}[/bold]: {what}")


def _log(message: str) -> None:
    from rich.console import Console

    Console(highlight=False, stderr=True, soft_wrap=True).print(message, markup=False)


def build_run_command(pipeline: Callable[[], Pipeline]) -> Callable[..., None]:
    def run(
        images: Annotated[
            Path | None,
            typer.Argument(help="image folder or video (default: embed.images of merg3r.yaml)"),
        ] = None,
        workspace: Annotated[
            Path, typer.Option("--workspace", "-w", help="scene workspace directory")
        ] = Path("work/scene"),
        backend: Annotated[
            str | None,
            typer.Option("--backend", help="infer-subset backend (colmap, vggt, pi3, simulated)"),
        ] = None,
        model: Annotated[
            str | None,
            typer.Option("--model", hidden=True, help="deprecated spelling of --backend"),
        ] = None,
        settings: SetOption = None,
        upto: Annotated[
            str | None, typer.Option("--upto", help="last stage to run (default: all)")
        ] = None,
        device: Annotated[
            str | None, typer.Option("--device", help="torch device, e.g. cpu or cuda:0")
        ] = None,
        devices: Annotated[
            str | None,
            typer.Option("--devices", help="devices for infer-subset workers, e.g. cuda:0,cuda:1"),
        ] = None,
        force: Annotated[bool, typer.Option("--force", help="rerun every stage")] = False,
        min_registered: Annotated[
            float,
            typer.Option(
                "--min-registered",
                min=0.0,
                max=1.0,
                help="fewest usable images (a fraction) the model must register; below it the "
                f"run says so and exits {PARTIAL_EXIT}",
            ),
        ] = 0.5,
        accept_partial: Annotated[
            bool,
            typer.Option("--accept-partial", help="exit 0 for a model below --min-registered"),
        ] = False,
        dry_run: Annotated[
            bool,
            typer.Option(
                "--dry-run", help="print which stages would run and why, then stop (runs nothing)"
            ),
        ] = False,
    ) -> None:
        """Run every stale stage in order, in one process, and print a summary table.

        Each stage keeps its own manifest, so an interrupted run resumes at the stage it was
        in, and `merg3r status W` shows the result. Options given here are recorded as the
        stages' command-line options.
        """
        from merg3r_flow.cli.stage_commands import parse_devices
        from merg3r_flow.errors import set_hint_style
        from merg3r_flow.run_pipeline import (
            merge_overrides,
            parse_settings,
            plan_lines,
            plan_run,
            run_pipeline,
        )
        from merg3r_flow.workspace import Workspace

        set_hint_style("run")  # fixes in error messages spell stage options as --set
        pipe = pipeline()
        layers: dict[str, dict] = {}
        if images is not None:
            if not Path(images).exists():
                raise UserError(f"{images}: no such image folder or video file")
            layers["embed"] = {"images": str(Path(images).resolve())}
        if model is not None:
            typer.echo("merg3r run: --model is deprecated; use --backend", err=True)
            if backend is not None and backend != model:
                raise UserError(f"merg3r run: --backend {backend} and --model {model}; give one")
            backend = backend or model
        if backend is not None:
            layers["infer-subset"] = {"backend": backend}
        overrides = merge_overrides(layers, parse_settings(settings or [], pipe))
        ws = Workspace(workspace)
        # before anything runs: which stages will, and why (a parameter that differs from the
        # last run, e.g. a --set left out this time, shows here, not after its stage reran)
        for line in plan_lines(
            plan_run(ws, pipe, overrides, upto=upto, force=force, device=device)
        ):
            _log(line)
        if dry_run:
            return
        reports: list = []
        try:
            reports = run_pipeline(
                ws,
                pipe,
                overrides,
                upto=upto,
                force=force,
                device=device,
                devices=parse_devices(devices),
                log=_log,
                on_stage=lambda r: (reports.append(r), _live(r)),
            )
        finally:
            if reports:
                _reports_table(reports, f"merg3r run {ws.root}", ws.root)
        partial = _partial_model_line(reports, min_registered)
        if partial is not None:
            from rich.console import Console

            Console(highlight=False, stderr=True).print(partial, style="bold red", markup=False)
            if not accept_partial:
                raise typer.Exit(PARTIAL_EXIT)

    return run


def build_demo_command(pipeline: Callable[[], Pipeline]) -> Callable[..., None]:
    def demo(
        folder: Annotated[Path, typer.Argument(help="demo folder (data/ and work/ inside)")] = Path(
            "merg3r-demo"
        ),
        frames: Annotated[int, typer.Option(help="synthetic frames")] = 40,
        scene: Annotated[str, typer.Option(help="room, turntable, house or facade")] = "room",
        seed: Annotated[int, typer.Option(help="scene seed")] = 0,
        settings: SetOption = None,
        force: Annotated[bool, typer.Option("--force", help="rerun every stage")] = False,
    ) -> None:
        """Render a synthetic scene, reconstruct it with the offline defaults, and score it.

        Needs no GPU and no downloads. Prints the per-stage summary, the metrics against the
        exact ground truth, and where the COLMAP model, the dense PLY and the metrics are.
        """
        from rich.console import Console

        from merg3r_flow.cli.eval import print_result_table
        from merg3r_flow.demo import run_demo
        from merg3r_flow.errors import set_hint_style
        from merg3r_flow.run_pipeline import parse_settings

        set_hint_style("run")
        pipe = pipeline()
        result = run_demo(
            folder,
            pipe,
            frames=frames,
            scene=scene,
            seed=seed,
            overrides=parse_settings(settings or [], pipe),
            force=force,
            log=_log,
            on_stage=_live,
        )
        _reports_table(result.reports, f"merg3r demo {result.workspace}", result.workspace)
        print_result_table(result.metrics)
        console = Console(highlight=False)  # paths printed whole (soft_wrap), never folded
        console.print(f"images and ground truth: {result.data}", soft_wrap=True)
        console.print(f"workspace:               {result.workspace}", soft_wrap=True)
        if result.model_dir is not None:
            console.print(f"COLMAP model:            {result.model_dir}", soft_wrap=True)
        if result.dense_ply is not None:
            console.print(f"dense point cloud:       {result.dense_ply}", soft_wrap=True)
        console.print(f"metrics:                 {result.metrics_path}", soft_wrap=True)

    return demo


def register(app: typer.Typer, pipeline: Callable[[], Pipeline]) -> None:
    """Mount ``run`` and ``demo`` on ``app``."""
    app.command("run")(build_run_command(pipeline))
    app.command("demo")(build_demo_command(pipeline))
