"""The command line's consoles and the small helpers that print through them.

One place for the rich ``Console`` objects, imported by ``app``, ``slurm`` and any other command
module that prints through the shared consoles (standard output for results, standard error for
errors and progress lines).
"""

from __future__ import annotations

from typing import Any

from rich.console import Console

console = Console(stderr=False, highlight=False, soft_wrap=True)
err_console = Console(stderr=True, highlight=False, soft_wrap=True)


def print_outcome(outcome: Any, message: str | None) -> None:
    """Print what a stage run did (``outcome``), or a log ``message`` from it on stderr."""
    if message is not None:
        err_console.print(message)
        return
    m = outcome.manifest
    if not outcome.ran and outcome.reason == "fresh":
        console.print(f"{outcome.stage}: fresh, nothing to do (--force reruns)")
        return
    if not outcome.ran:  # a fanned stage run for some units: those are fresh, others are not
        console.print(
            f"{outcome.stage}: the selected units are fresh, nothing to do (--force reruns "
            f"them); the stage is not complete: {outcome.reason}"
        )
        return
    counts = ", ".join(f"{k}={v}" for k, v in m.summary.items() if not isinstance(v, dict | list))
    console.print(
        f"{outcome.stage}: done in {m.wall_time_s:.1f} s, peak RSS "
        f"{m.peak_rss_bytes / 2**20:.0f} MiB ({outcome.reason}){'; ' + counts if counts else ''}"
    )
