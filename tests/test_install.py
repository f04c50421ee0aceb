"""What `make install` puts in .venv is pinned: every distribution there has its version in
constraints.txt, and the build backend that installs td3lab itself is pinned too."""

import re
import sys
import sysconfig
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from conftest import ROOT

# pip comes with the interpreter's venv (ensurepip), not from the index.
NOT_INSTALLED_BY_US = {"pip", "td3lab"}


def _name(text: str) -> str:
    return re.sub(r"[-_.]+", "-", text).lower()


def _constraints() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep, f"constraints.txt: {line!r} is not pinned with =="
            pins[_name(name)] = version.strip()
    return pins


def test_every_installed_distribution_is_pinned():
    if Path(sys.prefix).resolve() != (ROOT / ".venv").resolve():
        pytest.skip("not the .venv that `make install` creates")
    pins = _constraints()
    off = []
    # site-packages itself: setuptools, once imported, puts its vendored copies on sys.path
    site = {sysconfig.get_paths()[k] for k in ("purelib", "platlib")}
    for dist in metadata.distributions(path=sorted(site)):
        name = _name(dist.metadata["Name"])
        if name in NOT_INSTALLED_BY_US:
            continue
        # a local label (torch's +cpu) names the build, not the release pinned
        version = dist.version.split("+", 1)[0]
        if pins.get(name) != version:
            off.append(f"{name} {dist.version} (constraints.txt: {pins.get(name)})")
    assert not off, "installed but not pinned as installed: " + ", ".join(sorted(off))


def test_the_build_backend_is_pinned_as_in_constraints():
    build = tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"]["requires"]
    pins = _constraints()
    for requirement in build:
        name, sep, version = requirement.partition("==")
        assert sep, f"pyproject.toml build-system: {requirement!r} is not pinned with =="
        assert pins.get(_name(name)) == version, requirement
