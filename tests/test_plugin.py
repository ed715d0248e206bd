"""The ``kittiodom.estimators`` entry point: the example package in tests/plugin_example.

Two routes, both offline: a real ``pip install --target`` of the example package (needs
setuptools in the environment, which builds kittiodom itself), and an in-process check that puts the
package and a ``*.dist-info/entry_points.txt`` written from its ``pyproject.toml`` on ``sys.path``.
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from kittiodom.app.cli import main
from kittiodom.errors import InputError
from kittiodom.estimators import registry

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = Path(__file__).resolve().parent / "plugin_example"
VELO = Path(__file__).resolve().parent / "data" / "kitti" / "sequences" / "00" / "velodyne"
PACKAGE = "kittiodom_plugin_example"


def declared_entry_points() -> dict[str, str]:
    meta = tomllib.loads((EXAMPLE / "pyproject.toml").read_text())
    return meta["project"]["entry-points"][registry.ENTRY_POINT_GROUP]


@pytest.fixture()
def plugin_on_path(tmp_path, monkeypatch):
    """The example package importable and its entry points visible, as an installed distribution would be."""
    site = tmp_path / "site"
    shutil.copytree(EXAMPLE / PACKAGE, site / PACKAGE)
    dist = site / "kittiodom_plugin_example-0.1.0.dist-info"
    dist.mkdir()
    dist.joinpath("METADATA").write_text("Metadata-Version: 2.1\nName: kittiodom-plugin-example\nVersion: 0.1.0\n")
    lines = [f"[{registry.ENTRY_POINT_GROUP}]"] + [f"{k} = {v}" for k, v in declared_entry_points().items()]
    dist.joinpath("entry_points.txt").write_text("\n".join(lines) + "\n")
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    yield site
    sys.modules.pop(PACKAGE, None)


def test_example_declares_an_entry_point():
    assert declared_entry_points() == {"example-centroid": f"{PACKAGE}:CentroidEstimator"}


def test_plugin_is_listed_and_usable(plugin_on_path, capsys, tmp_path):
    assert "example-centroid" not in registry.BUILTIN
    assert registry.available()["example-centroid"] == f"{PACKAGE}:CentroidEstimator"
    assert main(["estimators", "--verbose"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("example-centroid"))
    assert "centroids" in line and "plugin" in line
    assert "radius" in out and "20.0" in out and "> 0" in out  # its parameter, with the default and range
    est = registry.create("example-centroid", {"radius": "30"})
    assert est.config.radius == 30.0 and est.pairwise
    with pytest.raises(InputError, match="invalid radius='-1': radius must be a finite number > 0"):
        registry.create("example-centroid", {"radius": "-1"})
    # the plugin runs through the same CLI as the built-ins
    assert main(["register", "--estimator", "example-centroid", "--json",
                 str(VELO / "000094.bin"), str(VELO / "000095.bin")]) == 0
    result = json.loads(capsys.readouterr().out)
    T = np.array(result["T"])
    assert np.allclose(T[:3, :3], np.eye(3)) and np.isfinite(T).all()
    assert result["info"]["centroid_distance_m"] == pytest.approx(np.linalg.norm(T[:3, 3]))


def test_the_plugins_distribution_is_recorded_and_keys_its_estimates(plugin_on_path, tmp_path):
    """benchmark.csv's packages and the resume / --reuse key hold the plugin's distribution and
    version: an upgraded plugin is estimated afresh."""
    from kittiodom.app.evaluation import producer_state

    assert registry.wrapped_packages("example-centroid") == ("kittiodom-plugin-example",)
    before = producer_state(registry.create("example-centroid", {}))
    assert before["packages"] == "kittiodom-plugin-example 0.1.0"
    metadata = next(plugin_on_path.glob("*.dist-info")) / "METADATA"
    metadata.write_text(metadata.read_text().replace("0.1.0", "0.2.0"))
    importlib.invalidate_caches()
    assert producer_state(registry.create("example-centroid", {}))["packages"] == "kittiodom-plugin-example 0.2.0"
    # an optional system records the packages its own runs on
    assert registry.wrapped_packages("kiss-slam") == ("kiss-slam", "kiss-icp", "map_closures")


def test_broken_plugin_is_reported_not_fatal(plugin_on_path, capsys):
    dist = next(plugin_on_path.glob("*.dist-info"))
    with dist.joinpath("entry_points.txt").open("a") as f:
        f.write("example-missing = kittiodom_plugin_example:NoSuchClass\n")
    assert main(["estimators"]) == 0
    out = capsys.readouterr().out
    assert "example-centroid" in out and "icp" in out
    assert "example-missing" in out and "cannot load" in out
    assert main(["register", "--estimator", "example-missing", str(VELO / "000094.bin"), str(VELO / "000095.bin")]) == 2
    assert "NoSuchClass" in capsys.readouterr().err


def test_pip_installed_plugin(tmp_path):
    """``pip install --no-deps --no-build-isolation --target`` the example, then the CLI in a fresh interpreter."""
    pytest.importorskip("setuptools", reason="building the example needs setuptools (pip --no-build-isolation)")
    src = tmp_path / "src"
    shutil.copytree(EXAMPLE, src)  # build in a copy: setuptools writes build/ and *.egg-info next to the sources
    target = tmp_path / "site"
    env = {**os.environ, "PIP_NO_INDEX": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--target",
         str(target), str(src)],
        check=True, env=env, capture_output=True, timeout=300,
    )
    assert (target / PACKAGE / "__init__.py").is_file()
    env["PYTHONPATH"] = str(target)  # kittiodom itself: the installed package (editable or wheel)
    listing = subprocess.run(
        [sys.executable, "-m", "kittiodom", "estimators"], env=env, cwd=tmp_path, capture_output=True, text=True,
        timeout=120,
    )
    assert listing.returncode == 0, listing.stderr
    assert any(ln.startswith("example-centroid") and "plugin" in ln for ln in listing.stdout.splitlines())
    # and without the plugin on the path, it is gone
    env.pop("PYTHONPATH")
    bare = subprocess.run([sys.executable, "-m", "kittiodom", "estimators"], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert bare.returncode == 0 and "example-centroid" not in bare.stdout
