"""One installed name: a built wheel holds the package ``kittiodom`` and nothing else, and works
on its own (without the repository on ``sys.path``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(out),
                    str(ROOT)], check=True, capture_output=True, text=True, cwd=out)
    (found,) = out.glob("kittiodom-*.whl")
    return found


@pytest.fixture(scope="module")
def unpacked(wheel, tmp_path_factory) -> Path:
    target = tmp_path_factory.mktemp("site")
    with zipfile.ZipFile(wheel) as z:
        z.extractall(target)
    return target


def _isolated(site: Path, code: str, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    """Run ``code`` (with ``args``) with the unpacked wheel first on the path and the editable install
    switched off: site-packages is added without processing its .pth files (the editable finder is one)."""
    import sysconfig

    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = os.pathsep.join([str(site), sysconfig.get_paths()["purelib"]])
    return subprocess.run([sys.executable, "-S", "-P", "-c", code, *args], cwd=cwd, env=env, capture_output=True,
                          text=True)


def test_the_wheel_installs_one_top_level_name(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        tops = {n.split("/")[0] for n in names}
        record = next(n for n in names if n.endswith(".dist-info/RECORD"))
        recorded = {line.split(",")[0].split("/")[0] for line in z.read(record).decode().splitlines() if line}
    dist_info = {t for t in tops if t.endswith(".dist-info")}
    assert tops - dist_info == {"kittiodom"}
    assert recorded - dist_info == {"kittiodom"}
    assert "kittiodom/estimators/base.py" in names and "kittiodom/eval/metrics.py" in names
    assert "kittiodom/data/literature.json" in names
    shipped = "kittiodom/data/pretrained/simkitti-v1-small/"
    assert {shipped + f for f in ("run.json", "MODEL_CARD.md", "iter_1/best.pt", "iter_2/best.pt")} <= set(names)


def test_the_wheel_works_alone_and_the_old_names_are_gone(unpacked, tmp_path):
    code = (
        "import importlib.util, json, kittiodom, kittiodom.estimators.base as b, kittiodom.eval.metrics as m\n"
        "print(json.dumps({'file': kittiodom.__file__, 'estimators': importlib.util.find_spec('estimators') is None,\n"
        "  'eval': importlib.util.find_spec('eval') is None, 'base': b.__file__}))\n"
    )
    out = _isolated(unpacked, code, tmp_path)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert Path(info["file"]).is_relative_to(unpacked) and Path(info["base"]).is_relative_to(unpacked)
    assert info["estimators"] and info["eval"]


def test_the_wheel_runs_the_command_line(unpacked, tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    (results / "00.txt").write_bytes((DATA / "trajectories" / "kitti00_orb_slam2.txt").read_bytes())
    code = ("import sys\nfrom kittiodom.app.cli import main\n"
            f"sys.exit(main(['evaluate', '--estimator', 'file:{results}', '--dataset', '{DATA / 'kitti'}',"
            f" '--sequences', '00', '--out', '{tmp_path / 'out'}', '--no-plots']))\n")
    out = _isolated(unpacked, code, tmp_path)
    assert out.returncode == 0, out.stderr
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert abs(metrics["sequences"]["00"]["t_rel_pct"] - 0.700) < 5e-4


def test_the_editable_install_hides_the_old_names(tmp_path):
    code = "import importlib.util as u; print(u.find_spec('estimators') is None, u.find_spec('eval') is None)"
    out = subprocess.run([sys.executable, "-P", "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True"]


SMOKE = '''
import json, sys
from pathlib import Path
from kittiodom.app.cli import COMMANDS, main
w = Path(sys.argv[1])
scans = sorted((Path(sys.argv[2]) / "sequences" / "00" / "velodyne").glob("*.bin"))
steps = [
    ["simulate", "--out", w / "sim", "--frames", "0:6", "--azimuth-steps", "300", "--workers", "1", "--no-progress"],
    ["simkitti", "--protocol", "simkitti-toy", "--list"],
    ["prepare", "--dataset", w / "sim", "--sequences", "00", "--train-sequences", "00", "--sampling", "300+150",
     "--out", w / "shards"],
    ["train", "--shards", w / "shards", "--out", w / "run", "--preset", "tiny", "--iterations", "1", "--epochs", "1"],
    ["train-temporal", "--from", w / "run", "--features", "fclf", "--shards", w / "shards", "--out", w / "temporal",
     "--window", "3", "--epochs", "1"],
    ["train-refine", "--shards", w / "shards", "--out", w / "run" / "refine", "--epochs", "1", "--no-progress"],
    ["evaluate", "--estimator", "identity", "--estimator", f"deep:{w / 'run'}", "--dataset", w / "sim",
     "--sequences", "00", "--out", w / "eval", "--quiet"],
    ["report", w / "eval", "--out", w / "report"],
    ["register", "--estimator", "icp", scans[0], scans[1]],
    ["estimators", "--json"],
    ["demo", "--help"],
]
done = {}
for argv in steps:
    name = argv[0].replace("-", "_")
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:  # --help
        code = exc.code
    done[name] = code
missing = sorted(set(COMMANDS) - set(done))
print(json.dumps({"codes": done, "missing": missing}))
'''


@pytest.mark.slow
def test_the_wheel_runs_every_command(unpacked, tmp_path):
    """A smoke test of every command from the wheel alone: a tiny simulate → prepare → train → train-temporal →
    train-refine → evaluate → report chain, register on real scans, the listings, and the demo's --help."""
    out = _isolated(unpacked, SMOKE, tmp_path, str(tmp_path), str(DATA / "kitti"))
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["missing"] == []
    assert all(code == 0 for code in result["codes"].values()), result["codes"]
    assert (tmp_path / "report" / "report.html").is_file()
    assert json.loads((tmp_path / "eval" / "comparison.json").read_text())
