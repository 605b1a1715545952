"""One short text form of summary values, for the terminal tables and the HTML report."""

from __future__ import annotations

from typing import Any


def format_value(value: Any, *, max_items: int = 12, brackets: bool = True) -> str:
    """``value`` as short text: None as ``-``, booleans as yes/no, floats to 4 significant
    digits, dicts and lists truncated after ``max_items`` entries (with the total shown).
    ``brackets`` wraps dicts in ``{}`` and lists in ``[]`` (the terminal form); without them
    list entries are separated by ``;`` (the report form)."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"

    def fmt(v: Any) -> str:
        return format_value(v, max_items=max_items, brackets=brackets)

    if isinstance(value, dict):
        inner = ", ".join(f"{k}: {fmt(v)}" for k, v in list(value.items())[:max_items])
        more = ", ..." if len(value) > max_items else ""
        return "{" + inner + more + "}" if brackets else inner + more
    if isinstance(value, list):
        sep = ", " if brackets else "; "
        inner = sep.join(fmt(v) for v in value[:max_items])
        more = f", ... ({len(value)} in all)" if len(value) > max_items else ""
        return "[" + inner + more + "]" if brackets else inner + more
    return str(value)
