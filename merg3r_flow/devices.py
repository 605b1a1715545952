"""Parameters whose best default depends on the hardware, resolved once per run.

A stage declares such a field in :attr:`merg3r_flow.pipeline.StageSpec.device_defaults`; the
field's default is ``"auto"``, and :func:`resolve_device_defaults` replaces it by the CUDA or the
CPU value before the parameters are hashed. The manifest therefore records the value that ran
(``params``) and which keys were resolved so (``device_defaults``): staleness stays exact, and a
workspace computed on a CPU becomes stale for exactly those stages on a CUDA machine.

``merg3r status`` resolves ``auto`` with the values the last run recorded, so it never imports
torch and reports what was run.
"""

from __future__ import annotations

import functools
import glob
import os
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel

from merg3r_flow.config import AUTO, replace_auto
from merg3r_flow.errors import ConfigError

Kind = Literal["cuda", "cpu"]


@dataclass(frozen=True)
class DeviceDefault:
    """One parameter whose ``auto`` value depends on the device.

    Attributes:
        key: the field name in the stage's parameter model (its default is ``"auto"``).
        cuda: the value on a machine with a CUDA device.
        cpu: the value without one.
        why: why the CPU value differs, in a few words (shown to the user).
    """

    key: str
    cuda: Any
    cpu: Any
    why: str

    def value(self, kind: Kind) -> Any:
        return self.cuda if kind == "cuda" else self.cpu


def usable_cpus() -> int:
    """CPUs this process may run on: its affinity mask (a SLURM allocation, ``taskset``), not
    every core of the node."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # no affinity masks on this platform
        return max(1, os.cpu_count() or 1)


@functools.cache
def cuda_available() -> bool:
    """Whether torch sees a CUDA device. On Linux without an NVIDIA device node
    (``/dev/nvidia0``, ...) the answer is no without importing torch (about 3 s on a small
    CPU); otherwise torch is imported on the first call only."""
    if sys.platform.startswith("linux") and not glob.glob("/dev/nvidia[0-9]*"):
        return False
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a core dependency
        return False
    return bool(torch.cuda.is_available())


def device_kind(device: str | None) -> Kind:
    """``cuda`` for an explicit ``cuda*`` device, ``cpu`` for ``cpu``/``mps``, else detected."""
    if device is None or device == AUTO:
        return "cuda" if cuda_available() else "cpu"
    text = device.strip().lower()
    if text.startswith("cuda"):
        return "cuda"
    if text.split(":")[0] in ("cpu", "mps"):
        return "cpu"
    raise ConfigError(f"--device {device!r}: expected cpu, cuda, cuda:N or auto")


def require_device(device: str) -> None:
    """ConfigError unless ``device`` is a known kind that this machine has (``cuda*`` needs
    torch to see a CUDA device)."""
    if device_kind(device) == "cuda" and device.strip().lower() != AUTO and not cuda_available():
        raise ConfigError(
            f"--device {device}: no CUDA device is available on this machine (torch sees "
            "none); use --device cpu, or leave --device out"
        )


def resolve_device_defaults(
    defaults: Iterable[DeviceDefault],
    params: BaseModel,
    device: str | None,
    recorded: Mapping[str, Any] | None = None,
) -> tuple[BaseModel, dict[str, Any]]:
    """``params`` with every ``auto`` device default replaced, and the values chosen.

    Args:
        defaults: the stage's device-dependent fields.
        params: resolved parameters (defaults < file < command line).
        device: the ``--device`` given (None: detect CUDA).
        recorded: values a previous run chose (status re-applies them instead of detecting).

    Returns:
        (parameters with no ``auto`` left in those fields, {key: chosen value}).
    """
    by_key = {d.key: d for d in defaults}
    return replace_auto(
        params, by_key, lambda key: by_key[key].value(device_kind(device)), recorded
    )


def device_line(
    kind: Kind,
    resolved: Mapping[str, Mapping[str, Any]],
    defaults: Mapping[str, Iterable[DeviceDefault]],
) -> str:
    """The one line that says what ``auto`` became, e.g. ``no CUDA device: embed.features=sift
    (ALIKED+LightGlue is slow on a CPU; see BENCHMARKS.md); --set embed.features=aliked to
    force``.

    Args:
        kind: the device kind they were resolved for.
        resolved: per stage, the values chosen (from :func:`resolve_device_defaults`).
        defaults: per stage, its :class:`DeviceDefault` tuple.
    """
    parts, forces = [], []
    for stage, values in resolved.items():
        by_key = {d.key: d for d in defaults[stage]}
        for key, value in values.items():
            d = by_key[key]
            other = d.value("cpu" if kind == "cuda" else "cuda")
            why = f" ({d.why})" if kind == "cpu" and d.cpu != d.cuda else ""
            parts.append(f"{stage}.{key}={value}{why}")
            if other != value:
                forces.append(f"--set {stage}.{key}={other}")
    head = "CUDA device" if kind == "cuda" else "no CUDA device"
    tail = f"; {' '.join(forces)} to force" if forces else ""
    return f"{head}: {', '.join(parts)}{tail}"
