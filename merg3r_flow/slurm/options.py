"""The options of ``merg3r slurm submit``: resources of the jobs and what they run."""

from __future__ import annotations

import os
import re
import shlex
import sys
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from merg3r_flow.errors import ConfigError, InputError

# SLURM time formats: M, M:S, H:M:S, D-H, D-H:M, D-H:M:S, or INFINITE/UNLIMITED
_TIME = re.compile(r"^(\d+-\d+(:\d{1,2}){0,2}|\d+(:\d{1,2}){0,2}|INFINITE|UNLIMITED)$")
_MEM = re.compile(r"^\d+[KMGT]?$", re.IGNORECASE)
_NAME = re.compile(r"^[A-Za-z0-9_.,:-]+$")


class SlurmOptions(BaseModel):
    """Resources requested for every job of a submission, and what the jobs run.

    Attributes:
        partition: SLURM partition(s), comma-separated; None = the cluster's default.
        time: wall-clock limit per job (``01:00:00``, ``90``, ``1-12:00:00``); None = default.
        mem: memory per node (``16G``, ``4000M``); None = the cluster's default.
        cpus_per_task: CPUs per job (and per array task); None = the cluster's default.
        gpus: GPUs per job whose stages run models (every array task, and the front and tail
            jobs when one of their stages uses a device), as ``--gres=gpu:N``; 0 = no gres.
        max_parallel: most array tasks running at once (``--array=...%N``); None = no limit.
        images: the input images (folder or video) passed to the stage that reads them (embed).
        merg3r: the ``merg3r`` executable the jobs call; None = the one next to this Python.
        extra_sbatch: further ``#SBATCH`` options for every job, e.g. ``--account=abc``.
        templates: folder of the job-script templates; None = ``workflows/slurm/``.
    """

    model_config = ConfigDict(extra="forbid")

    partition: str | None = Field(None, description="SLURM partition(s)")
    time: str | None = Field(None, description="time limit per job, e.g. 01:00:00")
    mem: str | None = Field(None, description="memory per node, e.g. 16G")
    cpus_per_task: int | None = Field(None, ge=1, description="CPUs per job / array task")
    gpus: int = Field(0, ge=0, description="GPUs per job that runs models (0 = no gres)")
    max_parallel: int | None = Field(None, ge=1, description="most array tasks at once")
    images: Path | None = Field(None, description="input images (passed to embed)")
    merg3r: Path | None = Field(None, description="the merg3r executable the jobs run")
    extra_sbatch: list[str] = Field(default_factory=list, description="extra #SBATCH options")
    templates: Path | None = Field(None, description="folder of the job-script templates")

    @field_validator("partition")
    @classmethod
    def _partition(cls, value: str | None) -> str | None:
        if value is not None and not _NAME.match(value):
            raise ValueError("expected a partition name (or a comma-separated list)")
        return value

    @field_validator("time")
    @classmethod
    def _time(cls, value: str | None) -> str | None:
        if value is not None and not _TIME.match(value):
            raise ValueError("expected a SLURM time such as 01:00:00, 90 or 1-12:00:00")
        return value

    @field_validator("mem")
    @classmethod
    def _mem(cls, value: str | None) -> str | None:
        if value is not None and not _MEM.match(value):
            raise ValueError("expected a size such as 16G or 4000M")
        return value

    @field_validator("extra_sbatch")
    @classmethod
    def _extra(cls, value: list[str]) -> list[str]:
        for item in value:
            if not item.startswith("-") or "\n" in item:
                raise ValueError(f"{item!r} is not an sbatch option (e.g. --account=abc)")
        return value

    @field_validator("images", "merg3r", "templates")
    @classmethod
    def _absolute(cls, value: Path | None) -> Path | None:
        return None if value is None else Path(os.path.abspath(value))

    def executable(self) -> Path:
        """The ``merg3r`` executable the jobs run (checked to exist and be executable)."""
        path = self.merg3r or Path(sys.executable).with_name("merg3r")
        if not path.is_file() or not os.access(path, os.X_OK):
            raise InputError(
                f"{path}: no merg3r executable there; pass --merg3r PATH (a merg3r that the "
                "compute nodes can run)"
            )
        return path

    def argv(self) -> list[str]:
        """These options as ``merg3r slurm submit`` command-line options (for the front job)."""
        out: list[str] = []
        flags: dict[str, Any] = {
            "--partition": self.partition,
            "--time": self.time,
            "--mem": self.mem,
            "--cpus-per-task": self.cpus_per_task,
            "--gpus": self.gpus or None,
            "--max-parallel": self.max_parallel,
            "--images": self.images,
            "--merg3r": self.merg3r,
            "--templates": self.templates,
        }
        for flag, value in flags.items():
            if value is not None:
                out += [flag, str(value)]
        for item in self.extra_sbatch:
            out.append(f"--extra-sbatch={item}")
        return out

    def shell_argv(self) -> str:
        """``argv()`` quoted for a shell script."""
        return " ".join(shlex.quote(a) for a in self.argv())


def make_options(**values: Any) -> SlurmOptions:
    """SlurmOptions from command-line values (None = not given); ConfigError naming the option."""
    given = {k: v for k, v in values.items() if v is not None}
    try:
        return SlurmOptions.model_validate(given)
    except ValidationError as exc:
        first = exc.errors()[0]
        key = str(first["loc"][0]) if first["loc"] else "options"
        msg = str(first["msg"]).removeprefix("Value error, ")
        raise ConfigError(
            f"option --{key.replace('_', '-')}: {msg} (got {first.get('input')!r})"
        ) from exc
