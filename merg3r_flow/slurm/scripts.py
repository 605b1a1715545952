"""Job scripts: the templates of ``workflows/slurm/`` and how they are filled in.

A template is a bash script with ``{{ name }}`` holes; ``render`` fills them and refuses unknown
names, so an edited template fails at submit time, not on the cluster. Paths are shell-quoted;
the ``sbatch`` hole receives the ``#SBATCH`` lines and ``commands`` the stage command lines.
"""

from __future__ import annotations

import re
import shlex
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from merg3r_flow.errors import ConfigError
from merg3r_flow.slurm.options import SlurmOptions


def _template_dir() -> Path:
    """``workflows/slurm`` of this install (package data of ``merg3r_flow.workflows``)."""
    from importlib.resources import files

    return Path(str(files("merg3r_flow.workflows") / "slurm"))


TEMPLATES = {"front": "front.sh.tmpl", "array": "array.sh.tmpl", "tail": "tail.sh.tmpl"}
_HOLE = re.compile(r"\{\{\s*([A-Za-z_][A-Za-z0-9_]*)\s*\}\}")
_SAFE_NAME = re.compile(r"[^A-Za-z0-9_.-]+")


def template_path(role: str, directory: Path | None = None) -> Path:
    """The template file of a job role ('front', 'array' or 'tail')."""
    folder = directory or _template_dir()
    path = folder / TEMPLATES[role]
    if not path.is_file():
        raise ConfigError(
            f"{path}: job-script template not found; pass --templates DIR (a folder with "
            f"{', '.join(TEMPLATES.values())}, e.g. a copy of workflows/slurm/ of merg3r-flow)"
        )
    return path


def render(template: str, values: Mapping[str, str], where: str = "template") -> str:
    """Fill every ``{{ name }}`` of ``template``; ConfigError for a name without a value."""

    def fill(match: re.Match[str]) -> str:
        name = match.group(1)
        if name not in values:
            raise ConfigError(
                f"{where}: unknown placeholder {{{{ {name} }}}}; known: {', '.join(sorted(values))}"
            )
        return values[name]

    return _HOLE.sub(fill, template)


def array_spec(indices: Iterable[int], max_parallel: int | None = None) -> str:
    """The ``--array`` value of unit indices, as ranges ([0, 1, 2, 5, 7, 8] -> '0-2,5,7-8')."""
    ordered = sorted(set(int(i) for i in indices))
    if not ordered:
        raise ValueError("an array needs at least one index")
    parts: list[str] = []
    start = prev = ordered[0]
    for i in [*ordered[1:], None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        parts.append(str(start) if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    spec = ",".join(parts)
    return f"{spec}%{max_parallel}" if max_parallel else spec


def job_name(workspace: Path, role: str) -> str:
    """``merg3r-<workspace folder>-<role>``, with characters SLURM may not like replaced."""
    scene = _SAFE_NAME.sub("_", workspace.name) or "workspace"
    return f"merg3r-{scene}-{role}"


def sbatch_lines(
    options: SlurmOptions,
    *,
    name: str,
    log: Path,
    workdir: Path,
    gpus: int,
    array: str | None = None,
) -> str:
    """The ``#SBATCH`` header of one job (``gpus`` > 0 adds ``--gres=gpu:N``)."""
    opts = [
        f"--job-name={name}",
        f"--output={shlex.quote(str(log))}",
        f"--chdir={shlex.quote(str(workdir))}",
    ]
    if array is not None:
        opts.append(f"--array={array}")
    if options.partition:
        opts.append(f"--partition={options.partition}")
    if options.time:
        opts.append(f"--time={options.time}")
    if options.mem:
        opts.append(f"--mem={options.mem}")
    if options.cpus_per_task:
        opts.append(f"--cpus-per-task={options.cpus_per_task}")
    if gpus > 0:
        opts.append(f"--gres=gpu:{gpus}")
    opts += options.extra_sbatch
    return "\n".join(f"#SBATCH {o}" for o in opts)


def stage_command(stage: str, options: Sequence[str] = ()) -> str:
    """One stage command line of a job script: ``"$MERG3R" STAGE "$W" [options]``."""
    extra = "".join(" " + shlex.quote(o) for o in options)
    return f'"$MERG3R" {stage} "$W"{extra}'


def render_job(
    role: str,
    options: SlurmOptions,
    *,
    workspace: Path,
    merg3r: Path,
    values: Mapping[str, str],
) -> str:
    """Render the template of ``role`` with the common values (merg3r, workspace) and ``values``."""
    path = template_path(role, options.templates)
    common = {"merg3r": shlex.quote(str(merg3r)), "workspace": shlex.quote(str(workspace))}
    return render(path.read_text(), {**common, **values}, where=str(path))
