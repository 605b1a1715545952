"""Typer commands generated from the stage registry: one ``merg3r <stage>`` per stage.

Every field of a stage's parameter model becomes an option (``subset_size`` -> ``--subset-size``)
whose default is "not given", so that values resolve as defaults < merg3r.yaml < command line.
Fields of types a command line cannot express (lists, nested models) are configuration-file only.
"""

from __future__ import annotations

import inspect
import os
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import typer
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from merg3r_flow.cli.workspace_arg import WorkspaceArgument, WorkspaceOption, workspace_of
from merg3r_flow.pipeline import Pipeline, StageSpec

_SIMPLE = (int, float, str, Path)
RENAMED = "renamed__"
"""Prefix of the hidden command-line parameters that take a renamed parameter's old name."""


def _unwrap(tp: Any) -> Any:
    if typing.get_origin(tp) in (Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return tp


def _literals_beside(tp: Any, base: type) -> tuple[Any, ...] | None:
    """The literals of a ``base | Literal[...]`` field (``None`` allowed too), else None."""
    if typing.get_origin(tp) not in (Union, types.UnionType):
        return None
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    literals = [a for a in args if typing.get_origin(a) is Literal]
    if len(args) != 2 or base not in args or len(literals) != 1:
        return None
    return typing.get_args(literals[0])


def _bool_or_choice(tp: Any) -> tuple[Any, ...] | None:
    """The choices of a ``bool | Literal[...]`` field (``true``, ``false`` and the literals),
    else None."""
    literals = _literals_beside(tp, bool)
    return None if literals is None else (*literals, "true", "false")


def _int_or_choice(tp: Any) -> tuple[Any, ...] | None:
    """The literals of an ``int | Literal[...]`` field (it also takes any integer), else None."""
    return _literals_beside(tp, int)


def _default_text(field: FieldInfo) -> str:
    if field.is_required():
        return "required"
    default = field.get_default(call_default_factory=True)
    return f"default: {default}"


def option_for_field(name: str, field: FieldInfo) -> inspect.Parameter | None:
    """The CLI option of one parameter field, or None when the field is file-only."""
    tp = _unwrap(field.annotation)
    flag = "--" + name.replace("_", "-")
    help_text = f"{field.description or ''} [{_default_text(field)}]".strip()
    if tp is bool:
        opt = typer.Option(f"{flag}/--no-{flag[2:]}", help=help_text, show_default=False)
        annotation: Any = Annotated[bool | None, opt]
    elif typing.get_origin(tp) is Literal or _bool_or_choice(tp):
        values = _bool_or_choice(tp) or typing.get_args(tp)
        choices = ", ".join(str(c) for c in values)
        opt = typer.Option(flag, help=f"{help_text} (one of: {choices})", show_default=False)
        annotation = Annotated[str | None, opt]
    elif int_literals := _int_or_choice(tp):
        choices = ", ".join(str(c) for c in int_literals)
        opt = typer.Option(
            flag, help=f"{help_text} (an integer or one of: {choices})", show_default=False
        )
        annotation = Annotated[str | None, opt]
    elif tp in _SIMPLE:
        opt = typer.Option(flag, help=help_text, show_default=False)
        annotation = Annotated[tp | None, opt]
    else:
        return None
    return inspect.Parameter(
        name, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=annotation
    )


def cli_fields(model: type[BaseModel]) -> list[str]:
    """Names of the parameter fields that have a command-line option."""
    return [n for n, f in model.model_fields.items() if option_for_field(n, f) is not None]


def parse_selection(text: str | None, label: str) -> list[int] | None:
    """``--subset`` value -> indices (None = all); defaults to $SLURM_ARRAY_TASK_ID."""
    from merg3r_flow.errors import ConfigError

    if text is None:
        text = os.environ.get("SLURM_ARRAY_TASK_ID")
        if text is None:
            return None
    if text.strip() == "all":
        return None
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"--{label} {text!r}: expected K, K,L,... or 'all'") from None
    if not values or min(values) < 0:
        raise ConfigError(f"--{label} {text!r}: expected non-negative numbers or 'all'")
    return values


def parse_devices(text: str | None) -> list[str] | None:
    """``--devices cuda:0,cuda:1`` -> ['cuda:0', 'cuda:1'] (None when not given)."""
    if text is None:
        return None
    devices = [d.strip() for d in text.split(",") if d.strip()]
    return devices or None


def make_stage_command(
    spec: StageSpec, pipeline: Callable[[], Pipeline], on_outcome: Callable[..., None]
) -> Callable[..., None]:
    """Build the typer command function of one stage."""

    def command(**kwargs: Any) -> None:
        from merg3r_flow.errors import ConfigError
        from merg3r_flow.runner import run_stage, write_stamp, write_unit_stamp
        from merg3r_flow.workspace import Workspace

        ws = Workspace(
            workspace_of(spec.name, kwargs.pop("workspace"), kwargs.pop("workspace_opt"))
        )
        force = kwargs.pop("force")
        device = kwargs.pop("device", None)
        stamp = kwargs.pop("write_stamp")
        select = parse_selection(kwargs.pop("select", None), spec.unit_label)
        devices = parse_devices(kwargs.pop("devices", None))
        overrides = {
            k.removeprefix(RENAMED): v for k, v in kwargs.items() if v is not None
        }  # an old name stays old here: resolve_params renames it, with its warning
        if stamp is not None:
            if select is None:
                write_stamp(ws, pipeline(), spec.name, overrides, stamp)
            elif len(select) == 1:
                write_unit_stamp(ws, pipeline(), spec.name, overrides, select[0], stamp)
            else:
                raise ConfigError(f"--write-stamp takes one --{spec.unit_label}, not several")
            return
        outcome = run_stage(
            ws,
            pipeline(),
            spec.name,
            overrides,
            force=force,
            device=device,
            log=lambda msg: on_outcome(None, msg),
            select=select,
            devices=devices,
        )
        on_outcome(outcome, None)

    params = [
        inspect.Parameter(
            "workspace", inspect.Parameter.KEYWORD_ONLY, default=None, annotation=WorkspaceArgument
        ),
        inspect.Parameter(
            "workspace_opt",
            inspect.Parameter.KEYWORD_ONLY,
            default=None,
            annotation=WorkspaceOption,
        ),
        inspect.Parameter(
            "force",
            inspect.Parameter.KEYWORD_ONLY,
            default=False,
            annotation=Annotated[bool, typer.Option("--force", help="rerun even when fresh")],
        ),
        inspect.Parameter(
            "write_stamp",
            inspect.Parameter.KEYWORD_ONLY,
            default=None,
            annotation=Annotated[
                Path | None,
                typer.Option(
                    "--write-stamp",
                    hidden=True,
                    help="write the Make parameter stamp to this file and exit",
                ),
            ],
        ),
    ]
    if spec.uses_device:
        params.append(
            inspect.Parameter(
                "device",
                inspect.Parameter.KEYWORD_ONLY,
                default=None,
                annotation=Annotated[
                    str | None, typer.Option("--device", help="torch device, e.g. cpu or cuda:0")
                ],
            )
        )
    if spec.fanned:
        label = spec.unit_label
        params.append(
            inspect.Parameter(
                "select",
                inspect.Parameter.KEYWORD_ONLY,
                default=None,
                annotation=Annotated[
                    str | None,
                    typer.Option(
                        f"--{label}",
                        help=f"which {label}s: K, K,L,..., or 'all' (default: "
                        f"$SLURM_ARRAY_TASK_ID when set, else all)",
                    ),
                ],
            )
        )
        params.append(
            inspect.Parameter(
                "devices",
                inspect.Parameter.KEYWORD_ONLY,
                default=None,
                annotation=Annotated[
                    str | None,
                    typer.Option(
                        "--devices",
                        help=f"comma-separated devices (e.g. cuda:0,cuda:1): one worker process "
                        f"per device, each {label} exactly once",
                    ),
                ],
            )
        )
    for name, field in spec.params.model_fields.items():
        option = option_for_field(name, field)
        if option is not None:
            params.append(option)
    for old, new in spec.renamed_params:  # the old spelling, hidden: resolve_params warns
        field = spec.params.model_fields.get(new)
        option = option_for_field(old, field) if field is not None else None
        if option is not None:
            typing.get_args(option.annotation)[1].hidden = True
            params.append(option.replace(name=RENAMED + old))
    command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    command.__name__ = spec.name.replace("-", "_")
    command.__doc__ = spec.help
    return command
