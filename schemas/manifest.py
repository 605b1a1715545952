"""The manifest every stage run writes last, next to its outputs (``<stage>/manifest.json``)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.schemas.base import JsonSchema


class OutputRecord(BaseModel):
    """One artifact a stage wrote: its content hash, size and modification time on disk."""

    model_config = ConfigDict(extra="forbid")

    hash: str = Field(description="content hash of the file or directory tree (b2:...)")
    bytes: int = Field(ge=0, description="total size in bytes")
    mtime_ns: int | None = Field(
        None,
        description="latest modification time of its files (ns since the epoch): a later one "
        "makes freshness checks rehash the output (None: sizes only)",
    )


class Manifest(JsonSchema):
    """What one stage run did, read and wrote. Written atomically after all outputs."""

    SCHEMA_NAME: ClassVar[str] = "manifest"
    SCHEMA_VERSION: ClassVar[int] = 1

    stage: str = Field(description="stage name, e.g. 'order'")
    unit: str | None = Field(None, description="unit of a fanned-out stage, e.g. 'subset_0003'")
    params: dict[str, Any] = Field(description="resolved parameters (defaults < file < CLI)")
    params_hash: str = Field(description="hash of the canonical JSON of params")
    cli_overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="the parameters given on the command line (status re-applies them)",
    )
    inputs: dict[str, str] = Field(
        description="input name -> hash: an upstream stage's output_hash, or a fingerprint of "
        "user files for the first stage"
    )
    outputs: dict[str, OutputRecord] = Field(description="path relative to the stage dir -> record")
    output_hash: str = Field(description="hash over all outputs; what downstream stages record")
    package_version: str
    started_at: datetime
    finished_at: datetime
    wall_time_s: float = Field(ge=0)
    peak_rss_bytes: int = Field(ge=0, description="peak resident memory of the run")
    device: str = Field(description="'cpu' or the torch device used, e.g. 'cuda:0'")
    device_defaults: dict[str, Any] = Field(
        default_factory=dict,
        description="parameters whose 'auto' default was resolved by the device, and the value "
        "chosen (also in params; status re-applies them)",
    )
    peak_gpu_bytes: int | None = Field(None, description="peak GPU memory when a GPU was used")
    summary: dict[str, Any] = Field(default_factory=dict, description="key counts of the run")
