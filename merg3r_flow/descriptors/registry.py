"""The one explicit registry of global-descriptor backends: name -> (options model, factory).

``create_backend("aliked-vlad", {"clusters": 64})`` validates the options with the backend's
pydantic model and builds the backend. Unknown names and invalid options raise ConfigError.
Backend modules are imported only when their backend is created (torch, transformers are heavy).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel

from merg3r_flow.descriptors.base import DescriptorBackend
from merg3r_flow.errors import ConfigError

DEFAULT_BACKEND = "local-vlad"
"""The offline default: VLAD of embed's own local features, so that no image has its features
extracted twice (ordering quality measured by benchmarks/bench_ordering_quality.py; see
BENCHMARKS.md)."""


@dataclass(frozen=True)
class BackendSpec:
    """How to build one backend: its options model and a factory taking validated options."""

    options: Callable[[], type[BaseModel]]
    factory: Callable[[Any], DescriptorBackend]
    summary: str
    from_local_features: bool = False


def _tiny_options() -> type[BaseModel]:
    from merg3r_flow.descriptors.classic import TinyOptions

    return TinyOptions


def _tiny(o: Any) -> DescriptorBackend:
    from merg3r_flow.descriptors.classic import TinyBackend

    return TinyBackend(o)


def _hist_options() -> type[BaseModel]:
    from merg3r_flow.descriptors.classic import HistogramOptions

    return HistogramOptions


def _hist(o: Any) -> DescriptorBackend:
    from merg3r_flow.descriptors.classic import HistogramBackend

    return HistogramBackend(o)


def _vlad_options() -> type[BaseModel]:
    from merg3r_flow.descriptors.aliked_vlad import AlikedVladOptions

    return AlikedVladOptions


def _vlad(o: Any) -> DescriptorBackend:
    from merg3r_flow.descriptors.aliked_vlad import AlikedVladBackend

    return AlikedVladBackend(o)


def _local_options() -> type[BaseModel]:
    from merg3r_flow.descriptors.local_vlad import LocalVladOptions

    return LocalVladOptions


def _local(o: Any) -> Any:
    from merg3r_flow.descriptors.local_vlad import LocalVladBackend

    return LocalVladBackend(o)


def _dino_options() -> type[BaseModel]:
    from merg3r_flow.descriptors.dinov2 import Dinov2Options

    return Dinov2Options


def _dino(o: Any) -> DescriptorBackend:
    from merg3r_flow.descriptors.dinov2 import Dinov2Backend

    return Dinov2Backend(o)


BACKENDS: dict[str, BackendSpec] = {
    "local-vlad": BackendSpec(
        _local_options,
        _local,
        "VLAD over embed's own local features (embed.features), per-collection codebook",
        from_local_features=True,
    ),
    "aliked-vlad": BackendSpec(
        _vlad_options, _vlad, "VLAD over ALIKED features, per-collection codebook (offline)"
    ),
    "histogram": BackendSpec(
        _hist_options, _hist, "gradient-orientation + colour histograms + thumbnail (classical)"
    ),
    "tiny": BackendSpec(_tiny_options, _tiny, "16x16 gray thumbnail (classical baseline)"),
    "dinov2": BackendSpec(
        _dino_options, _dino, "DINOv2 mean patch token (needs local weights, transformers)"
    ),
}
"""Every backend, by name. Add a backend here and nowhere else."""


def backend_names() -> list[str]:
    """Registered backend names, sorted."""
    return sorted(BACKENDS)


def backend_options(name: str, options: Mapping[str, Any] | BaseModel | None = None) -> BaseModel:
    """Validated options object of backend ``name`` (ConfigError on unknown name/bad options)."""
    from merg3r_flow.config import validate_options

    return validate_options(_spec(name).options(), options, f"descriptor backend {name!r}")


def create_backend(
    name: str, options: Mapping[str, Any] | BaseModel | None = None
) -> DescriptorBackend:
    """Build backend ``name`` with ``options`` (a dict or the backend's options model)."""
    return _spec(name).factory(backend_options(name, options))


def _spec(name: str) -> BackendSpec:
    try:
        return BACKENDS[name]
    except KeyError:
        valid = ", ".join(backend_names())
        raise ConfigError(f"unknown descriptor backend {name!r}; valid names: {valid}") from None
