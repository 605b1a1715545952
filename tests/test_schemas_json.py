"""The committed JSON Schema files match the models (regenerate with `merg3r schemas`)."""

from __future__ import annotations

import json

from merg3r_flow.schemas.registry import JSON_DIR, artifact_schemas, stale_documents


def test_committed_json_schemas_are_up_to_date() -> None:
    assert stale_documents() == [], "run `merg3r schemas` and commit schemas/json/"


def test_every_artifact_has_a_versioned_schema_file() -> None:
    for schema in artifact_schemas():
        path = JSON_DIR / f"{schema.SCHEMA_NAME}.v{schema.SCHEMA_VERSION}.json"
        doc = json.loads(path.read_text())
        assert doc["x-merg3r"]["name"] == schema.SCHEMA_NAME
        assert doc["x-merg3r"]["kind"] == schema.KIND
    names = [s.SCHEMA_NAME for s in artifact_schemas()]
    assert len(names) == len(set(names))


def test_config_schema_forbids_unknown_sections() -> None:
    doc = json.loads((JSON_DIR / "merg3r-config.json").read_text())
    assert doc["additionalProperties"] is False


def test_schemas_command_writes_and_checks(tmp_path, capsys) -> None:
    from merg3r_flow.cli.app import build_app, run_cli

    out = tmp_path / "json"
    assert run_cli(build_app(), ["schemas", "--check", "--out", str(out)]) == 2
    assert "out of date" in capsys.readouterr().err
    assert run_cli(build_app(), ["schemas", "--out", str(out)]) == 0
    assert run_cli(build_app(), ["schemas", "--check", "--out", str(out)]) == 0
    (out / "stale.v9.json").write_text("{}")
    assert run_cli(build_app(), ["schemas", "--check", "--out", str(out)]) == 2
    assert "stale.v9.json" in capsys.readouterr().err
