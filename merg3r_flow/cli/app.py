"""The ``merg3r`` application: stage commands, ``status``, and the error policy.

Error policy: a ``UserError`` prints one line (``error: ...``) on stderr and exits with code 2;
``--verbose`` adds the traceback. Any other exception is a bug: it propagates with its traceback
and a non-zero exit.
"""

from __future__ import annotations

import importlib.abc
import importlib.util
import json
import os
import signal
import sys
import traceback
from collections.abc import Callable
from typing import Annotated, Any

import typer
from rich.table import Table

from merg3r_flow import __version__, interrupts
from merg3r_flow.cli.console import console, err_console, print_outcome
from merg3r_flow.cli.eval import eval_command
from merg3r_flow.cli.inspect_cmds import register as register_inspect_commands
from merg3r_flow.cli.make_cmds import register as register_make_commands
from merg3r_flow.cli.run_cmds import register as register_run_commands
from merg3r_flow.cli.schemas_cmd import schemas_command
from merg3r_flow.cli.slurm import build_slurm_app
from merg3r_flow.cli.stage_commands import make_stage_command
from merg3r_flow.cli.synth import synth_command
from merg3r_flow.cli.workspace_arg import WorkspaceArgument, WorkspaceOption, workspace_of
from merg3r_flow.config import forget_rename_warnings
from merg3r_flow.errors import UserError, os_error_message, set_hint_style
from merg3r_flow.pipeline import Pipeline, default_pipeline

_state = {"verbose": False}


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"merg3r-flow {__version__}")
        raise typer.Exit(0)


def _status_command(pipeline: Callable[[], Pipeline]) -> Callable[..., None]:
    def status(
        workspace: WorkspaceArgument = None,
        workspace_opt: WorkspaceOption = None,
        as_json: Annotated[bool, typer.Option("--json", help="print JSON for scripts")] = False,
        verify: Annotated[
            bool, typer.Option("--verify", help="also rehash every output (slower)")
        ] = False,
    ) -> None:
        """Show each stage as fresh, stale (with the reason) or missing."""
        from merg3r_flow.staleness import pipeline_status
        from merg3r_flow.workspace import Workspace

        workspace = workspace_of("status", workspace, workspace_opt)

        ws = Workspace(workspace)
        if not ws.root.is_dir():
            raise UserError(f"{workspace}: no such workspace directory")
        states = pipeline_status(ws, pipeline(), verify=verify)
        if as_json:
            rows = [
                {
                    "stage": s.stage,
                    "state": s.state,
                    "reason": s.reason,
                    "finished_at": s.manifest.finished_at.isoformat() if s.manifest else None,
                    "wall_time_s": s.manifest.wall_time_s if s.manifest else None,
                }
                for s in states
            ]
            typer.echo(json.dumps(rows, indent=2))
            return
        table = Table(title=f"workspace {ws.root}")
        for col in ("stage", "state", "reason", "finished", "time"):
            table.add_column(col)
        colour = {"fresh": "green", "stale": "yellow", "missing": "red"}
        for s in states:
            finished = s.manifest.finished_at.strftime("%Y-%m-%d %H:%M") if s.manifest else ""
            took = f"{s.manifest.wall_time_s:.1f} s" if s.manifest else ""
            table.add_row(s.stage, f"[{colour[s.state]}]{s.state}[/]", s.reason, finished, took)
        console.print(table)

    return status


def build_app(pipeline: Callable[[], Pipeline] = default_pipeline) -> typer.Typer:
    """The typer application for ``pipeline`` (tests pass a pipeline of test stages)."""
    app = typer.Typer(
        name="merg3r",
        help="merg3r-flow: divide-and-conquer 3D reconstruction from large image collections.",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
        rich_markup_mode=None,
    )

    @app.callback()
    def _root(
        verbose: Annotated[
            bool, typer.Option("--verbose", "-v", help="show tracebacks of errors")
        ] = False,
        version: Annotated[
            bool,
            typer.Option(
                "--version", help="print the version", is_eager=True, callback=_print_version
            ),
        ] = False,
    ) -> None:
        _state["verbose"] = verbose

    for spec in pipeline().stages:
        app.command(spec.name, help=spec.help)(make_stage_command(spec, pipeline, print_outcome))
    app.command("status")(_status_command(pipeline))
    register_run_commands(app, pipeline)
    register_make_commands(app, pipeline)
    _register_tools(app, pipeline)
    app.add_typer(build_slurm_app(pipeline), name="slurm", help="Run a workspace on SLURM.")
    return app


def _register_tools(app: typer.Typer, pipeline: Callable[[], Pipeline]) -> None:
    """Commands that are not pipeline stages."""
    app.command("synth")(synth_command)
    app.command("eval")(eval_command)
    app.command("schemas")(schemas_command)
    register_inspect_commands(app, pipeline)


def run_cli(app: typer.Typer, argv: list[str] | None = None) -> int:
    """Run ``app`` with the project's error policy; returns the exit code."""
    set_hint_style("stage")  # `run` and `demo` switch it for their own fixes
    forget_rename_warnings()  # each command says once that an old parameter name was used
    try:
        return _run_cli(app, argv)
    finally:
        set_hint_style("stage")


def _run_cli(app: typer.Typer, argv: list[str] | None) -> int:
    _state["verbose"] = False
    interrupts.reset()
    code = _run_app(app, argv)
    if code == 0 and interrupts.received():  # a KeyboardInterrupt that something swallowed
        err_console.print(INTERRUPTED)
        return 130
    return code


def _run_app(app: typer.Typer, argv: list[str] | None) -> int:
    try:
        # typer turns Ctrl-C inside a command into a returned 130 (not an exception)
        returned = app(args=argv, prog_name="merg3r", standalone_mode=False)
        if isinstance(returned, int) and not isinstance(returned, bool) and returned != 0:
            if returned == 130:
                err_console.print(INTERRUPTED)
            return returned
    except typer.Exit as exc:
        return exc.exit_code
    except typer.TyperException as exc:  # usage errors: unknown option, missing argument, ...
        exc.show()  # type: ignore[attr-defined]
        return int(getattr(exc, "exit_code", 2))
    except typer.Abort:
        err_console.print(INTERRUPTED)
        return 130
    except UserError as exc:
        if _state["verbose"]:
            traceback.print_exc()
        message = " ".join(str(exc).split())
        err_console.print(f"error: {message}", markup=False, highlight=False, soft_wrap=True)
        return exc.exit_code
    except OSError as exc:
        message = os_error_message(exc)
        if message is None:
            raise
        if _state["verbose"]:
            traceback.print_exc()
        err_console.print(f"error: {message}", markup=False, highlight=False, soft_wrap=True)
        return 2
    except KeyboardInterrupt:
        err_console.print(INTERRUPTED)
        return 130
    return 0


#: the one line printed on Ctrl-C or SIGTERM (exit code 130)
INTERRUPTED = (
    "interrupted: nothing half-written was kept; rerun the same command to resume (finished "
    "stages and subsets are kept)"
)


class _KeepTerminateHandler(importlib.abc.MetaPathFinder):
    """pycolmap's glog installs its own SIGTERM handler when pycolmap is imported (it prints a
    C stack and kills the process); this finder re-registers :func:`interrupts.on_signal` right
    after that import, without importing pycolmap up front (a quarter second for every command)."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> Any:
        if name != "pycolmap":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        loader = getattr(spec, "loader", None)
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        run = loader.exec_module

        def exec_module(module: Any) -> None:
            import threading

            run(module)
            if threading.current_thread() is threading.main_thread():  # the only one allowed
                signal.signal(signal.SIGTERM, interrupts.on_signal)

        loader.exec_module = exec_module
        return spec


def install_signal_handlers() -> None:
    """SIGTERM behaves like Ctrl-C for the rest of the process, pycolmap or not, and both are
    recorded when they arrive (:mod:`merg3r_flow.interrupts`)."""
    interrupts.install()
    if "pycolmap" not in sys.modules and not any(
        isinstance(f, _KeepTerminateHandler) for f in sys.meta_path
    ):
        sys.meta_path.insert(0, _KeepTerminateHandler())


def main(argv: list[str] | None = None) -> int:
    """Console-script entry point.

    Arrow's default mimalloc pool keeps freed memory resident, which made a stage's peak memory
    grow with the size of tables it only read; the system allocator returns it (unless the user
    chose a pool). Set before pyarrow is first imported.
    """
    os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")
    install_signal_handlers()  # SIGTERM behaves like Ctrl-C
    code = run_cli(build_app(), argv)
    if argv is None:
        sys.exit(code)
    return code
