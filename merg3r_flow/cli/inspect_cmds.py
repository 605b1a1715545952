"""``merg3r inspect``, ``merg3r report`` and ``merg3r view``: looking at a workspace."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from merg3r_flow.cli.workspace_arg import WorkspaceArgument, WorkspaceOption, workspace_of
from merg3r_flow.inspect.text import format_value
from merg3r_flow.pipeline import Pipeline

_COLOUR = {"fresh": "green", "stale": "yellow", "missing": "red"}


def _fmt(value: Any) -> str:
    return format_value(value)


def _mib(n: int | None) -> str:
    return "-" if n is None else f"{n / 2**20:.0f} MiB"


def _size(n: int) -> str:
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} B"


def _artifact_shape(a: dict[str, Any]) -> str:
    if a["rows"] is not None:
        return f"{a['rows']} rows"
    if a["arrays"]:
        return ", ".join(f"{x['name']} {tuple(x['shape'])} {x['dtype']}" for x in a["arrays"])
    if a["content"] is not None and a["kind"] == "colmap":
        return f"{len(a['content']['files'])} files"
    return ""


def _range_text(entry: dict[str, Any]) -> str:
    if entry.get("min") is None:
        return "-"
    text = f"{_fmt(entry['min'])} .. {_fmt(entry['max'])}"
    return text + (f" ({entry['nonfinite']} non-finite)" if entry.get("nonfinite") else "")


def _print_stage(console: Console, st: dict[str, Any], detail: bool) -> None:
    colour = _COLOUR.get(st["state"], "white")
    console.rule(f"[bold]{st['stage']}[/] [{colour}]{st['state']}[/]: {st['reason']}")
    m = st["manifest"]
    if st["manifest_error"]:
        console.print(f"[red]manifest: {st['manifest_error']}[/]")
    if m is not None:
        console.print(
            f"finished {m['finished_at']}, {m['wall_time_s']:.1f} s, peak RSS "
            f"{_mib(m['peak_rss_bytes'])}, GPU {_mib(m['peak_gpu_bytes'])}, device {m['device']}"
        )
        if detail:
            console.print(f"parameters: {json.dumps(m['params'], sort_keys=True)}")
    if st["artifacts"]:
        table = Table(show_edge=False, title="artifacts", title_justify="left")
        for col in ("artifact", "schema", "size", "contents", "status"):
            table.add_column(col, overflow="fold")
        for a in st["artifacts"]:
            schema = f"{a['schema']} v{a['version']}" if a["schema"] else a["kind"]
            status = "[green]ok[/]" if a["ok"] else f"[red]{a['error']}[/]"
            table.add_row(a["path"], schema, _size(a["bytes"]), _artifact_shape(a), status)
        console.print(table)
        if detail:
            _print_ranges(console, st["artifacts"])
    if st["summary_error"]:
        console.print(f"[red]summary: {st['summary_error']}[/]")
    if st["summary"]:
        table = Table(show_edge=False, show_header=False, title="summary", title_justify="left")
        table.add_column("key", style="bold")
        table.add_column("value", overflow="fold")
        for key, value in st["summary"].items():
            table.add_row(key, _fmt(value))
        console.print(table)


def _print_ranges(console: Console, artifacts: list[dict[str, Any]]) -> None:
    table = Table(show_edge=False, title="columns and arrays", title_justify="left")
    for col in ("artifact", "name", "type / shape", "range", "nulls"):
        table.add_column(col, overflow="fold")
    for a in artifacts:
        for c in a["columns"] or []:
            kind = c["type"] + (f" {tuple(c['shape'])}" if "shape" in c else "")
            table.add_row(a["path"], c["name"], kind, _range_text(c), str(c.get("nulls", "-")))
        for x in a["arrays"] or []:
            table.add_row(
                a["path"], x["name"], f"{x['dtype']} {tuple(x['shape'])}", _range_text(x), "-"
            )
    console.print(table)


def register(app: typer.Typer, pipeline: Callable[[], Pipeline]) -> None:
    """Add ``inspect``, ``report`` and ``view`` to ``app``."""

    @app.command("inspect")
    def inspect_command(
        workspace: WorkspaceArgument = None,
        stage: Annotated[
            str | None, typer.Argument(help="only this stage (default: every stage)")
        ] = None,
        workspace_opt: WorkspaceOption = None,
        as_json: Annotated[
            bool, typer.Option("--json", help="print one JSON document for scripts")
        ] = False,
    ) -> None:
        """Artifacts (schema, sizes, shapes, value ranges), manifests and stage summaries."""
        from merg3r_flow.inspect.collect import inspect_workspace
        from merg3r_flow.workspace import Workspace

        if workspace_opt is not None and workspace is not None and stage is None:
            workspace, stage = None, str(workspace)  # `inspect -w W STAGE`
        workspace = workspace_of("inspect", workspace, workspace_opt)

        doc = inspect_workspace(Workspace(workspace), pipeline(), stage)
        if as_json:
            typer.echo(json.dumps(doc, indent=2, sort_keys=False, allow_nan=False))
            return
        console = Console(highlight=False, soft_wrap=False)
        console.print(f"[bold]workspace[/] {doc['workspace']}")
        for st in doc["stages"]:
            _print_stage(console, st, detail=stage is not None)
        if doc["eval"] is not None:
            console.rule("[bold]eval[/] (eval/metrics.json)")
            for key, value in doc["eval"].items():
                console.print(f"{key}: {_fmt(value)}")
        if doc["eval_error"]:
            console.print(f"[red]eval: {doc['eval_error']}[/]")

    @app.command("report")
    def report_command(
        workspace: WorkspaceArgument = None,
        workspace_opt: WorkspaceOption = None,
        out: Annotated[
            Path | None,
            typer.Option("--out", help="HTML file to write (default: W/report/index.html)"),
        ] = None,
    ) -> None:
        """Write a self-contained HTML report with a section per finished stage."""
        from merg3r_flow.inspect.report import write_report
        from merg3r_flow.workspace import Workspace

        workspace = workspace_of("report", workspace, workspace_opt)

        ws = Workspace(workspace)
        path = write_report(ws, pipeline(), out or ws.root / "report" / "index.html")
        typer.echo(f"report: {path}")

    @app.command("view")
    def view_command(
        workspace: WorkspaceArgument = None,
        workspace_opt: WorkspaceOption = None,
        out: Annotated[
            Path | None,
            typer.Option("--out", help="HTML file to write (default: W/report/view.html)"),
        ] = None,
        max_points: Annotated[
            int, typer.Option("--max-points", min=1, help="most points kept per cloud")
        ] = 200_000,
        open_browser: Annotated[
            bool, typer.Option("--open/--no-open", help="open the page in a web browser")
        ] = False,
    ) -> None:
        """Write a self-contained 3D viewer page (cameras by subset, point clouds by stage)."""
        from merg3r_flow.inspect.viewer import write_viewer
        from merg3r_flow.workspace import Workspace

        workspace = workspace_of("view", workspace, workspace_opt)

        ws = Workspace(workspace)
        path = write_viewer(ws, out or ws.root / "report" / "view.html", max_points=max_points)
        typer.echo(f"viewer: {path}")
        if open_browser:
            import webbrowser

            webbrowser.open(path.resolve().as_uri())
