"""What the benchmark scripts share: the stage list and how to call the CLI.

The scripts run as ``python benchmarks/NAME.py``, so this folder is on ``sys.path`` and they
import this module as ``common``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path
from typing import Any

from merg3r_flow.pipeline import default_pipeline

#: the pipeline's stages in run order (the registry, not a copy of it)
STAGES: list[str] = list(default_pipeline().names)


def merg3r() -> list[str]:
    """The CLI, as the interpreter running this benchmark sees it."""
    exe = Path(sys.executable).with_name("merg3r")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "merg3r_flow.cli"]


def machine() -> dict[str, Any]:
    """The machine a result was measured on (processor, CPU count, Python version)."""
    return {
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }


def write_results(
    out: Path, args: argparse.Namespace, skip: tuple[str, ...] = (), **fields: Any
) -> None:
    """Write a benchmark's JSON results: ``machine``, ``args`` (as strings, without ``skip``)
    and ``fields``, in that order; written to a temporary sibling, then renamed onto ``out``."""
    out.parent.mkdir(parents=True, exist_ok=True)
    document = {
        "machine": machine(),
        "args": {k: str(v) for k, v in vars(args).items() if k not in skip},
        **fields,
    }
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(document, indent=1) + "\n")
    os.replace(tmp, out)


def infer_units(ws: Path) -> list[dict[str, Any]]:
    """The manifests of ``W/infer-subset``'s units (one per subset), in subset order."""
    return [
        json.loads(p.read_text()) for p in sorted((ws / "infer-subset").glob("*/manifest.json"))
    ]


def unit_stats(units: list[dict[str, Any]]) -> dict[str, Any]:
    """``units``, ``unit_median_s`` and ``unit_peak_mib`` (the largest) of unit manifests."""
    times = sorted(float(u["wall_time_s"]) for u in units)
    peak = max((float(u["peak_rss_bytes"]) for u in units), default=0.0)
    return {
        "units": len(units),
        "unit_median_s": round(times[len(times) // 2], 3) if times else 0.0,
        "unit_peak_mib": round(peak / 2**20, 1),
    }
