"""Parameter resolution: defaults < workspace configuration file < command-line options.

Each stage's parameters are one pydantic model that forbids unknown keys. Validation errors are
turned into one line that names the file or option, the key, and the valid keys.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from merg3r_flow.errors import ConfigError

P = TypeVar("P", bound=BaseModel)


def _suggest(word: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


def check_sections(config: Mapping[str, Any], valid: Iterable[str], where: str) -> None:
    """Reject unknown top-level sections of a configuration file."""
    valid = list(valid)
    for section in config:
        if section not in valid:
            raise ConfigError(
                f"{where}: unknown section '{section}'{_suggest(section, valid)}; valid sections: "
                f"{', '.join(valid)}"
            )


def format_validation_error(
    exc: ValidationError, model: type[BaseModel], where: str, section: str
) -> str:
    """One line describing the first error (and how many more there are)."""
    errors = exc.errors()
    first = errors[0]
    key = ".".join(str(p) for p in first["loc"])
    valid = list(model.model_fields)
    if first["type"] == "extra_forbidden":
        msg = (
            f"{where}: unknown key '{section}.{key}'{_suggest(str(first['loc'][-1]), valid)}; "
            f"valid keys for {section}: {', '.join(valid)}"
        )
    elif first["type"] == "missing":
        msg = f"{where}: '{section}.{key}' is required"
    else:
        msg = f"{where}: '{section}.{key}': {first['msg']} (got {first.get('input')!r})"
    if len(errors) > 1:
        msg += f" (and {len(errors) - 1} more error{'s' if len(errors) > 2 else ''})"
    return msg


def resolve_params(
    model: type[P],
    section: str,
    file_values: Mapping[str, Any] | None,
    overrides: Mapping[str, Any] | None,
    *,
    file_name: str = "configuration",
) -> P:
    """Validate file values, then apply non-None overrides, and return the resolved model."""
    try:
        base = model.model_validate(dict(file_values or {}))
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, model, file_name, section)) from exc
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    if not given:
        return base
    merged = base.model_dump()
    merged.update(given)
    try:
        return model.model_validate(merged)
    except ValidationError as exc:
        key = str(exc.errors()[0]["loc"][0]) if exc.errors()[0]["loc"] else ""
        where = f"option --{key.replace('_', '-')}" if key in given else file_name
        raise ConfigError(format_validation_error(exc, model, where, section)) from exc


def params_dict(params: BaseModel) -> dict[str, Any]:
    """The JSON form of resolved parameters, as recorded in manifests and stamps."""
    return params.model_dump(mode="json")
