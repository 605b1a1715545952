"""The one explicit registry of geometry backends: name -> (options model, factory).

Backend modules are imported only when their backend is created (torch models are heavy, and
optional packages such as vggt are imported with an install hint).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel

from merg3r_flow.backends.base import GeometryBackend
from merg3r_flow.errors import ConfigError


@dataclass(frozen=True)
class BackendEntry:
    """Where a backend lives: ``module`` defines ``Options`` (pydantic) and ``Backend``.

    ``subsets`` is the partition strategy (``partition.strategy``) whose subsets the backend
    reconstructs best, the value of ``partition.strategy: auto``: ``interleave`` for a
    feed-forward network (the paper: every subset spans the whole scene, so the subsets share
    a global layout), ``sliding`` for classical structure-from-motion (contiguous stretches of
    the pseudo-video: neighbouring views match, where every K-th view of an interleaved subset
    is often too far from the next to map; measurements in BENCHMARKS.md, "Divide and
    conquer").
    """

    module: str
    help: str
    subsets: Literal["interleave", "sliding", "graph"] = "interleave"

    def load(self) -> tuple[type[BaseModel], Callable[[Any], GeometryBackend]]:
        mod = importlib.import_module(self.module)
        return mod.Options, mod.Backend


BACKENDS: dict[str, BackendEntry] = {
    "colmap": BackendEntry(
        "merg3r_flow.backends.colmap_sfm",
        "local structure-from-motion with pycolmap (offline, CPU, no weights; the default)",
        subsets="sliding",
    ),
    "simulated": BackendEntry(
        "merg3r_flow.backends.simulated",
        "ground truth of a synthetic scene in a random Sim(3) gauge with realistic errors "
        "(benchmarks and tests only)",
    ),
    "vggt": BackendEntry("merg3r_flow.backends.vggt", "VGGT (facebookresearch/vggt)"),
    "pi3": BackendEntry("merg3r_flow.backends.pi3", "Pi3 / Pi3X (yyfz/Pi3)"),
}
"""Every backend, by name. Add a backend here and nowhere else."""


def backend_names() -> list[str]:
    return sorted(BACKENDS)


def _entry(name: str) -> BackendEntry:
    try:
        return BACKENDS[name]
    except KeyError:
        valid = ", ".join(backend_names()) or "(none)"
        raise ConfigError(f"unknown geometry backend {name!r}; valid names: {valid}") from None


def backend_options(name: str, options: Mapping[str, Any] | BaseModel | None = None) -> BaseModel:
    """Validated options of backend ``name`` (ConfigError naming the bad option)."""
    from merg3r_flow.config import validate_options

    model, _factory = _entry(name).load()
    return validate_options(model, options, f"geometry backend {name!r}")


def preferred_subsets(name: str) -> str:
    """The partition strategy that backend ``name`` reconstructs best (``BackendEntry.subsets``)."""
    return _entry(name).subsets


def create_backend(
    name: str, options: Mapping[str, Any] | BaseModel | None = None
) -> GeometryBackend:
    """Build backend ``name`` with validated ``options``."""
    _model, factory = _entry(name).load()
    return factory(backend_options(name, options))


_SHARED: dict[str, tuple[str, GeometryBackend]] = {}


def shared_backend(
    name: str, options: Mapping[str, Any] | BaseModel | None = None
) -> GeometryBackend:
    """Backend ``name`` with ``options``, kept for the life of the process when the backend
    says so (``keep_loaded``: the neural backends, whose model then loads once per worker
    process, not once per subset). A call with other options for the same backend replaces
    (and frees) the kept one; backends that keep no state are built anew each call."""
    from merg3r_flow.hashing import canonical_json

    validated = backend_options(name, options)
    key = canonical_json(validated.model_dump(mode="json"))
    kept = _SHARED.get(name)
    if kept is not None and kept[0] == key:
        return kept[1]
    _SHARED.pop(name, None)
    backend = create_backend(name, validated)
    if getattr(backend, "keep_loaded", False):
        _SHARED[name] = (key, backend)
    return backend


def release_shared(name: str | None = None) -> None:
    """Drop the kept backend ``name`` (all when None), freeing its model and device memory."""
    if name is None:
        _SHARED.clear()
    else:
        _SHARED.pop(name, None)
