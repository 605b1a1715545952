"""A scene workspace: one directory with ``merg3r.yaml`` and one subdirectory per stage.

Layout::

    W/merg3r.yaml            optional configuration, one section per stage (or merg3r.toml)
    W/<stage>/manifest.json  written last by each run of the stage
    W/<stage>/...            the stage's artifacts (Zarr groups, Parquet tables)
    W/<stage>/<unit>/...     fanned-out stages (infer-subset) keep one directory per unit
    W/.stamps/<stage>.stamp  parameter stamps for Make (rewritten only when they change)
    W/.stamps/<stage>/<unit>.stamp   the stamp of one unit of a fanned-out stage
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from merg3r_flow.errors import ConfigError

CONFIG_NAMES = ("merg3r.yaml", "merg3r.yml", "merg3r.toml")


@dataclass(frozen=True)
class Workspace:
    """Paths of one scene workspace. Creating the object touches nothing on disk."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root).absolute())

    def stage_dir(self, stage: str, unit: str | None = None) -> Path:
        return self.root / stage / unit if unit else self.root / stage

    def artifact(self, stage: str, name: str, unit: str | None = None) -> Path:
        """Path of the declared artifact ``name`` of ``stage`` (of its unit ``unit`` for a
        per-unit artifact; see :mod:`merg3r_flow.artifacts`)."""
        from merg3r_flow.artifacts import artifact_spec

        spec = artifact_spec(stage, name)
        if spec.per_unit != (unit is not None):
            raise ValueError(f"{stage}/{spec.pattern}: give a unit exactly when it is per unit")
        return spec.at(self.stage_dir(stage, unit))

    def unit_dirs(self, stage: str, holding: str | None = None) -> list[Path]:
        """The unit folders of the fanned-out ``stage``, sorted (with ``holding``: those where
        that per-unit artifact exists)."""
        from merg3r_flow.artifacts import unit_dirs

        return unit_dirs(self.stage_dir(stage), stage, holding)

    def manifest_path(self, stage: str, unit: str | None = None) -> Path:
        return self.stage_dir(stage, unit) / "manifest.json"

    @property
    def stamps_dir(self) -> Path:
        return self.root / ".stamps"

    def stamp_path(self, stage: str, unit: str | None = None) -> Path:
        """The Make stamp of ``stage`` (of its unit named ``unit``); ``workflows/make`` names
        the same files."""
        if unit is None:
            return self.stamps_dir / f"{stage}.stamp"
        return self.stamps_dir / stage / f"{unit}.stamp"

    def config_path(self) -> Path | None:
        """The workspace's configuration file, if any (an error if there are several)."""
        found = [self.root / name for name in CONFIG_NAMES if (self.root / name).is_file()]
        if len(found) > 1:
            raise ConfigError(
                f"{self.root}: several configuration files ({', '.join(p.name for p in found)}); "
                "keep one"
            )
        return found[0] if found else None

    def read_config(self) -> dict[str, Any]:
        """The raw configuration mapping (section -> mapping); empty without a file."""
        path = self.config_path()
        return {} if path is None else load_config_file(path)


def load_config_file(path: Path) -> dict[str, Any]:
    """Parse a YAML or TOML configuration file into a mapping of sections.

    The file is data, never code: YAML is read with ``yaml.safe_load``.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read configuration ({exc})") from exc
    try:
        if path.suffix == ".toml":
            data: Any = tomllib.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:  # yaml.YAMLError / tomllib.TOMLDecodeError
        detail = " ".join(str(exc).split())
        raise ConfigError(f"{path}: not valid {path.suffix[1:].upper()}: {detail}") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of stage sections at the top level")
    for section, body in data.items():
        if body is not None and not isinstance(body, dict):
            raise ConfigError(f"{path}: section '{section}' must be a mapping of parameters")
    return {str(k): (v or {}) for k, v in data.items()}
