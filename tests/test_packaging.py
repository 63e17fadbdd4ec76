"""One import namespace: everything installs under photostereo."""

import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_every_package_is_under_photostereo():
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert all(name == "photostereo" or name.startswith("photostereo.") for name in config["packages"])
    assert config["package-dir"]["photostereo.cli"] == "cli"
    assert config["package-dir"]["photostereo.calibration"] == "calibration"
    # Every folder holding Python packages is listed, so nothing is left out of a wheel.
    listed = set(config["packages"])
    for init in REPO.glob("**/__init__.py"):
        rel = init.parent.relative_to(REPO)
        if rel.parts[0] in ("photostereo", "cli", "calibration"):
            head = {"photostereo": "photostereo", "cli": "photostereo.cli", "calibration": "photostereo.calibration"}
            name = ".".join([head[rel.parts[0]], *rel.parts[1:]])
            assert name in listed, name


def test_console_script_points_into_the_namespace():
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"photostereo": "photostereo.cli.main:main"}


def test_public_api_resolves():
    import photostereo

    for name in photostereo.__all__:
        assert getattr(photostereo, name) is not None, name
