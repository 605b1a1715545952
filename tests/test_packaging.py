"""pyproject.toml lists every package, with stages/ and schemas/ mapped under merg3r_flow."""

from __future__ import annotations

import tomllib

from tests.conftest import REPO_ROOT


def test_every_package_is_listed() -> None:
    conf = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(conf["packages"])
    mapping = conf["package-dir"]
    assert mapping["merg3r_flow.stages"] == "stages"
    assert mapping["merg3r_flow.schemas"] == "schemas"
    assert mapping["merg3r_flow.workflows"] == "workflows"
    found = set()
    for top, name in (
        ("merg3r_flow", "merg3r_flow"),
        ("stages", "merg3r_flow.stages"),
        ("schemas", "merg3r_flow.schemas"),
        ("workflows", "merg3r_flow.workflows"),
    ):
        for init in (REPO_ROOT / top).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO_ROOT / top).parts
            found.add(".".join((name, *rel)))
    assert found - listed == set(), "add these packages to pyproject.toml"
    assert listed - found == set(), "these listed packages do not exist"


def test_no_generic_top_level_packages(tmp_path) -> None:
    """Outside the source tree, only merg3r_flow is importable: no top-level stages/schemas."""
    import subprocess
    import sys

    code = (
        "import importlib.util as u, merg3r_flow.stages as s, merg3r_flow.schemas as c;"
        "print(u.find_spec('stages') is None, u.find_spec('schemas') is None,"
        " s.__file__.endswith('stages/__init__.py'), c.__file__.endswith('schemas/__init__.py'))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
        env={"PATH": "/usr/bin:/bin"},
    )
    assert out.stdout.split() == ["True", "True", "True", "True"]
