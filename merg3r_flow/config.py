"""Parameter resolution: defaults < workspace configuration file < command-line options.

Each stage's parameters are one pydantic model that forbids unknown keys. Validation errors are
turned into one line that names the file or option, the key, and the valid keys.
"""

from __future__ import annotations

import difflib
import sys
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from merg3r_flow.errors import ConfigError

P = TypeVar("P", bound=BaseModel)


def deep_merge(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``top``; where both hold a mapping under a key, key by key."""
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """`` (did you mean X?)`` for the closest of ``choices``, or an empty string."""
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


def check_sections(config: Mapping[str, Any], valid: Iterable[str], where: str) -> None:
    """Reject unknown top-level sections of a configuration file."""
    valid = list(valid)
    for section in config:
        if section not in valid:
            raise ConfigError(
                f"{where}: unknown section '{section}'{did_you_mean(section, valid)}; valid "
                f"sections: {', '.join(valid)}"
            )


def _nested_model(model: type[BaseModel], loc: tuple[Any, ...]) -> type[BaseModel]:
    """The (nested) model that the location ``loc`` (without its last key) points into."""
    current = model
    for part in loc:
        field = current.model_fields.get(str(part))
        if field is None:
            break
        candidates = [field.annotation, *typing.get_args(field.annotation)]
        nested = [c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)]
        if not nested:
            break
        current = nested[0]
    return current


def format_validation_error(
    exc: ValidationError, model: type[BaseModel], where: str, section: str
) -> str:
    """One line describing the first error (and how many more there are)."""
    errors = exc.errors()
    first = errors[0]
    key = ".".join(str(p) for p in first["loc"])
    if first["type"] == "extra_forbidden":
        owner = _nested_model(model, tuple(first["loc"][:-1]))
        valid = list(owner.model_fields)
        scope = ".".join([section, *map(str, first["loc"][:-1])])
        msg = (
            f"{where}: unknown key '{section}.{key}'{did_you_mean(str(first['loc'][-1]), valid)}; "
            f"valid keys for {scope}: {', '.join(valid)}"
        )
    elif first["type"] == "missing":
        msg = f"{where}: '{section}.{key}' is required"
    else:
        msg = f"{where}: '{section}.{key}': {first['msg']} (got {first.get('input')!r})"
    if len(errors) > 1:
        msg += f" (and {len(errors) - 1} more error{'s' if len(errors) > 2 else ''})"
    return msg


#: ``json_schema_extra`` key of a ``str`` field that holds a path or one of a few keywords
#: (e.g. ``bundle-adjust.intrinsics_from``: a COLMAP model path or ``exif``): the value is the
#: list of keywords, which are left as they are.
PATH_OR_KEYWORDS = "path_or_keywords"


def _is_path_value(model: type[BaseModel], name: str, value: str) -> bool:
    """Whether ``value`` of field ``name`` is a path (so relative to the configuration file)."""
    field = model.model_fields.get(name)
    if field is None:
        return False
    if field.annotation is Path or Path in typing.get_args(field.annotation):
        return True
    extra = field.json_schema_extra if isinstance(field.json_schema_extra, dict) else {}
    keywords = extra.get(PATH_OR_KEYWORDS)
    return isinstance(keywords, list) and value.strip().lower() not in keywords


_WARNED: set[str] = set()


def forget_rename_warnings() -> None:
    """Let :func:`rename_keys` warn again (at the start of each command)."""
    _WARNED.clear()


def rename_keys(
    values: Mapping[str, Any],
    renamed: Sequence[tuple[str, str]],
    where: str | None = None,
) -> dict[str, Any]:
    """``values`` with each old parameter name of ``renamed`` ((old, new) pairs) replaced by
    its new name. ``where`` (e.g. "merg3r.yaml: embed") prints a one-line warning on stderr
    for each old name found, once per command; None renames silently (recorded manifests).

    Raises:
        ConfigError: both the old and the new name are given.
    """
    out = dict(values)
    for old, new in renamed:
        if old not in out:
            continue
        if new in out:
            raise ConfigError(f"{where or 'parameters'}: both {old!r} and its new name {new!r} "
                              f"are given; keep {new!r} only")  # fmt: skip
        out[new] = out.pop(old)
        if where is not None and f"{where}.{old}" not in _WARNED:
            _WARNED.add(f"{where}.{old}")
            print(f"warning: {where}.{old} is now {new} (the old name still works; rename it)",
                  file=sys.stderr, flush=True)  # fmt: skip
    return out


def resolve_params(
    model: type[P],
    section: str,
    file_values: Mapping[str, Any] | None,
    overrides: Mapping[str, Any] | None,
    *,
    file_name: str = "configuration",
    base_dir: Path | None = None,
    renamed: Sequence[tuple[str, str]] = (),
) -> P:
    """Merge defaults < file values < non-None overrides, validate once, return the model.

    Relative paths in the file are relative to ``base_dir`` (the file's folder). An error names
    the command-line option when the failing key was given there, the file otherwise. Old
    parameter names of ``renamed`` are accepted, with a warning (:func:`rename_keys`).
    """
    values = rename_keys(file_values or {}, renamed, f"{file_name}: {section}")
    if base_dir is not None:
        for name, value in values.items():
            if isinstance(value, str) and value and _is_path_value(model, name, value):
                values[name] = (
                    str(Path(base_dir, value)) if not Path(value).is_absolute() else value
                )
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    given = rename_keys(given, renamed, section)
    merged = deep_merge(values, given)  # a mapping given key by key keeps the file's others
    try:
        return model.model_validate(merged)
    except ValidationError as exc:
        loc = exc.errors()[0]["loc"]
        key = str(loc[0]) if loc else ""
        where = given_as(section, key) if key in given else file_name
        raise ConfigError(format_validation_error(exc, model, where, section)) from exc
    except ConfigError as exc:  # a cross-field check of the model
        sources = " and ".join(
            x for x in (file_name if values else "", "command-line options" if given else "") if x
        )
        raise ConfigError(f"{sources or 'defaults'}: {section}: {exc}") from exc


def given_as(section: str, key: str) -> str:
    """How the user gave ``section.key`` on this command line: ``--set section.key`` for
    ``merg3r run`` and ``demo``, ``option --key`` for a stage command."""
    from merg3r_flow.errors import option_hint

    hint = option_hint(section, key, "X")
    return hint[: -len("=X")] if hint.startswith("--set ") else f"option --{key.replace('_', '-')}"


def validate_options(model: type[P], options: Mapping[str, Any] | BaseModel | None, what: str) -> P:
    """``options`` (a mapping, or any options model) validated as ``model``; ConfigError naming
    the bad option and ``what`` they are for (e.g. "descriptor backend 'tiny'")."""
    if isinstance(options, model):
        return options
    if isinstance(options, BaseModel):
        options = options.model_dump()
    try:
        return model.model_validate(dict(options or {}))
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "options"
        raise ConfigError(f"invalid option {where!r} for {what}: {first['msg']}") from exc


#: ``json_schema_extra`` of a parameter that changes how a stage runs but never what it writes
#: (a worker count): it is left out of manifests and parameter hashes, so changing it makes
#: nothing stale
EXECUTION_ONLY: dict[str, Any] = {"affects_outputs": False}


def execution_only(model: type[BaseModel]) -> frozenset[str]:
    """The top-level fields of ``model`` marked :data:`EXECUTION_ONLY`."""
    return frozenset(
        name
        for name, field in model.model_fields.items()
        if isinstance(field.json_schema_extra, dict)
        and field.json_schema_extra.get("affects_outputs") is False
    )


def params_dict(params: BaseModel) -> dict[str, Any]:
    """The JSON form of resolved parameters, as recorded in manifests and stamps (without the
    :data:`EXECUTION_ONLY` ones)."""
    return params.model_dump(mode="json", exclude=set(execution_only(type(params))) or None)


AUTO = "auto"
"""The value of a parameter whose default is decided when the run starts (by the device, or by
another stage's parameter)."""


def replace_auto(
    params: P,
    keys: Iterable[str],
    decide: Callable[[str], Any],
    recorded: Mapping[str, Any] | None = None,
) -> tuple[P, dict[str, Any]]:
    """``params`` with every field of ``keys`` that is ``auto`` replaced by ``decide(key)`` (or
    by ``recorded[key]``, the value a previous run chose, where there is one), and the values
    chosen; validated once."""
    chosen: dict[str, Any] = {}
    for key in keys:
        if getattr(params, key) != AUTO:
            continue
        chosen[key] = recorded[key] if recorded is not None and key in recorded else decide(key)
    if not chosen:
        return params, {}
    values = params.model_dump()
    values.update(chosen)
    return type(params).model_validate(values), chosen
