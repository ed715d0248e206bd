"""Dask as the executor of prepare, simulate and evaluate (``--scheduler``): byte-identical outputs
to the process pool, a worker killed mid-run, and the one-line errors (docs/scale.md).

One ``LocalCluster`` of two single-threaded worker processes serves the module (the machine's
cores are shared); its address is passed as ``--scheduler ADDRESS``, and one test starts its own
cluster with ``--scheduler local:2``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from kittiodom.app.cli import main

distributed = pytest.importorskip("distributed", reason="the cluster extra: pip install 'kittiodom[cluster]'")

DATA = Path(__file__).parent / "data" / "kitti"
REAL = (94, 95, 198, 199)
FRAMES = list(range(12))
PREPARE = ["--sequences", "00", "--sampling", "1024+512", "--max-shard-mb", "0.05"]  # 2 frames a shard: 6 shards
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"KITTIODOM_NO_PROGRESS": "1"}
"""Subprocesses run in a temporary folder: the installed kittiodom only, never the checkout's folder."""


@pytest.fixture(autouse=True)
def _quiet(monkeypatch):
    monkeypatch.setenv("KITTIODOM_NO_PROGRESS", "1")


@pytest.fixture(scope="module")
def cluster():
    import logging

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  silence_logs=logging.ERROR) as c, distributed.Client(c) as client:
        yield c, client


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """Sequence 00 frames 0–11 with their real poses; the scans are the 4 real ones, cyclically."""
    from test_prepare_cli import make_root

    return make_root(tmp_path_factory.mktemp("kitti") / "kitti", FRAMES, {f: REAL[f % 4] for f in FRAMES})


@pytest.fixture(scope="module")
def pool_shards(root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pool") / "shards"
    assert main(["prepare", "--dataset", str(root), "--out", str(out), *PREPARE, "--workers", "2"]) == 0
    return out


def files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


MANIFEST_DIFFERS = ("provenance",)
"""The manifest fields that legitimately differ between two runs: the time and the command line."""


def assert_same_shards(a: Path, b: Path) -> None:
    fa, fb = files(a), files(b)
    assert sorted(fa) == sorted(fb)
    ma, mb = json.loads(fa.pop("manifest.json")), json.loads(fb.pop("manifest.json"))
    for key in MANIFEST_DIFFERS:
        ma.pop(key), mb.pop(key)
    assert ma == mb
    assert len([n for n in fa if n.startswith("frames/")]) == 6
    for name in fa:
        assert fa[name] == fb[name], name  # every frame shard and index.h5, byte for byte


def test_prepare_on_a_dask_cluster_is_byte_identical_to_the_pool(root, pool_shards, cluster, tmp_path, capsys):
    out = tmp_path / "shards"
    address = cluster[0].scheduler_address
    assert main(["prepare", "--dataset", str(root), "--out", str(out), *PREPARE, "--scheduler", address]) == 0
    assert "12 frames, 11 pairs" in capsys.readouterr().out
    assert_same_shards(pool_shards, out)
    # resume as with the pool: a removed shard is written again, the others are reused
    (out / "frames" / "00_000004.h5").unlink()
    assert main(["prepare", "--dataset", str(root), "--out", str(out), *PREPARE, "--scheduler", address]) == 0
    assert "10 frames already prepared, 2 to go" in capsys.readouterr().err
    assert_same_shards(pool_shards, out)


class KillOnce(distributed.WorkerPlugin):
    """Kills its worker process (``os._exit``, as a crash or an OOM kill would) 50 ms into the
    second sampling task it starts, once in the whole cluster (a marker file says it happened)."""

    def __init__(self, marker: str):
        self.marker = marker
        self.started = 0

    def transition(self, key, start, finish, **kwargs):
        import threading

        name = key[0] if isinstance(key, tuple) else str(key)
        if finish != "executing" or not name.startswith("run_chunk"):
            return
        self.started += 1
        if self.started == 2:
            try:
                fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                return
            os.close(fd)
            threading.Timer(0.05, os._exit, (1,)).start()


def test_a_worker_killed_mid_prepare_still_ends_complete_and_identical(root, pool_shards, tmp_path):
    import logging

    marker = tmp_path / "killed"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  silence_logs=logging.CRITICAL) as c, distributed.Client(c) as client:
        client.register_plugin(KillOnce(str(marker)), name="kill-once")
        out = tmp_path / "shards"
        code = main(["prepare", "--dataset", str(root), "--out", str(out), *PREPARE, "--scheduler", c.scheduler_address])
    assert marker.exists(), "no worker was killed"
    assert code == 0
    assert not list((out / "frames").glob(".*"))  # no temporary part left behind
    assert_same_shards(pool_shards, out)


def test_local_n_from_the_command_line(root, pool_shards, tmp_path):
    out = tmp_path / "shards"
    cmd = [sys.executable, "-m", "kittiodom", "prepare", "--dataset", str(root), "--out", str(out), *PREPARE,
           "--scheduler", "local:2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert_same_shards(pool_shards, out)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["provenance"]["command"][-2:] == ["--scheduler", "local:2"]


def one_line_error(proc) -> str:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    return lines[0]


def test_unreachable_scheduler_is_one_line_and_writes_nothing(root, tmp_path):
    out = tmp_path / "shards"
    env = ENV | {"DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "1s"}
    cmd = [sys.executable, "-m", "kittiodom", "prepare", "--dataset", str(root), "--out", str(out), *PREPARE,
           "--scheduler", "tcp://127.0.0.1:9"]
    line = one_line_error(subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path))
    assert "cannot reach the Dask scheduler" in line and "tcp://127.0.0.1:9" in line
    assert not out.exists() and not list(tmp_path.glob(".shards*"))


def test_without_dask_the_flag_says_what_to_install(root, tmp_path):
    out = tmp_path / "shards"
    code = ("import sys; sys.modules['distributed'] = None; from kittiodom.app.cli import main; "
            f"sys.exit(main({['prepare', '--dataset', str(root), '--out', str(out), '--scheduler', 'local:2']!r}))")
    line = one_line_error(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV,
                                         timeout=120, cwd=tmp_path))
    assert "pip install 'kittiodom[cluster]'" in line
    assert not out.exists()


def _hidden_worker(address: str, hide: Path) -> subprocess.Popen | None:
    """A ``dask worker`` in its own mount namespace where ``hide`` is an empty tmpfs (it cannot see
    what is there); None where mount namespaces are not permitted."""
    unshare = shutil.which("unshare")
    if unshare is None or subprocess.run([unshare, "-m", "true"], capture_output=True).returncode != 0:
        return None
    script = f"mount -t tmpfs none '{hide}' && exec '{sys.executable}' -m distributed.cli.dask_worker {address} " \
             "--nthreads 1 --no-nanny"
    return subprocess.Popen([unshare, "-m", "sh", "-c", script], env=ENV, cwd="/", stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def test_a_worker_that_cannot_see_the_dataset_is_one_line_and_writes_nothing(root, tmp_path):
    import logging

    with distributed.LocalCluster(n_workers=0, processes=True, dashboard_address=":0",
                                  silence_logs=logging.CRITICAL) as c, distributed.Client(c) as client:
        worker = _hidden_worker(c.scheduler_address, root.parent)
        if worker is None:
            pytest.skip("unshare -m (a mount namespace) is not permitted here")
        try:
            client.wait_for_workers(1, timeout=60)
            out = tmp_path / "shards"
            cmd = [sys.executable, "-m", "kittiodom", "prepare", "--dataset", str(root), "--out", str(out),
                   *PREPARE, "--scheduler", c.scheduler_address]
            line = one_line_error(subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=120,
                                                 cwd=tmp_path))
        finally:
            worker.terminate()
            worker.wait(30)
    assert "--dataset: Dask worker" in line and "cannot see this path" in line and str(root) in line
    assert not out.exists()


EVALUATE = ["--estimator", "kiss-icp", "--param", "max_num_threads=1", "--estimator", "constant-velocity",
            "--sequences", "00", "--no-plots"]
"""kiss-icp on one thread: with more, its TBB reductions make even two serial runs differ in the last digits."""
RUN_DIFFERS = ("created", "command")
"""Fields of run.json / comparison.json that legitimately differ: the time and the command line."""
TIMING = ("runtime_ms_per_frame", "fps")
"""Metrics that legitimately differ: wall-clock time per frame (and the *_timings.csv files)."""


def _without_timing(name: str, data: bytes):
    import io

    import pandas as pd

    if name.endswith("_timings.csv"):
        return None
    if name.startswith(".estimates/") and name.endswith(".json"):  # evaluate --reuse's store: frames, not seconds
        doc = json.loads(data)
        return {**doc, "timings": [row[0] for row in doc["timings"] or []]}
    if name.endswith(".csv"):
        table = pd.read_csv(io.BytesIO(data), dtype=str)
        return table.drop(columns=[c for c in TIMING if c in table]).to_csv(index=False)
    if name.endswith(".json"):
        def strip(v):
            if isinstance(v, dict):
                return {k: strip(x) for k, x in v.items() if k not in TIMING + RUN_DIFFERS}
            return [strip(x) for x in v] if isinstance(v, list) else v
        return strip(json.loads(data))
    return data


def test_evaluate_on_a_dask_cluster_matches_the_pool(root, cluster, tmp_path, capsys):
    a, b = tmp_path / "pool", tmp_path / "dask"
    assert main(["evaluate", *EVALUATE, "--dataset", str(root), "--out", str(a), "--workers", "2"]) == 0
    assert main(["evaluate", *EVALUATE, "--dataset", str(root), "--out", str(b),
                 "--scheduler", cluster[0].scheduler_address]) == 0
    fa, fb = files(a), files(b)
    assert sorted(fa) == sorted(fb) and "kiss-icp/metrics.json" in fa and "kiss-icp/00_timings.csv" in fa
    identical = [n for n in fa if fa[n] == fb[n]]
    assert {"kiss-icp/00.txt", "constant-velocity/00.txt", "kiss-icp/00_errors.csv"} <= set(identical)
    for name in fa:
        assert _without_timing(name, fa[name]) == _without_timing(name, fb[name]), name
    assert json.loads(fb["kiss-icp/metrics.json"])["sequences"]["00"]["frames"] == 12
    assert not list(tmp_path.glob(".*partial*"))  # the cache of estimates is gone once the results are written


def test_simulate_on_a_dask_cluster_writes_the_same_sequence(cluster, tmp_path):
    a, b = tmp_path / "pool", tmp_path / "dask"
    common = ["--frames", "0:6", "--azimuth-steps", "200", "--no-progress"]
    assert main(["simulate", "--out", str(a), *common, "--workers", "2"]) == 0
    assert main(["simulate", "--out", str(b), *common, "--scheduler", cluster[0].scheduler_address]) == 0
    fa, fb = files(a), files(b)
    assert len([n for n in fa if n.endswith(".bin")]) == 6
    manifests = [json.loads(f.pop("sequences/00/simulation.json")) for f in (fa, fb)]
    assert fa == fb  # scans, labels, poses, calib and times, byte for byte
    for m in manifests:
        assert m.pop("provenance")["kind"] == "kittiodom-simulate"  # when and by which command line
    assert manifests[0] == manifests[1]


def test_shard_bytes_do_not_depend_on_who_holds_its_datasets(tmp_path, monkeypatch):
    """A Dask worker's sampling profiler can hold h5py objects for a while; an open dataset keeps its
    chunks cached and they would land elsewhere in the file (seen once in CI as one differing shard)."""
    import h5py
    import numpy as np

    from kittiodom.shards import Storage, write_frame_shard

    rng = np.random.default_rng(0)
    args = ("00", np.arange(2), rng.normal(size=(2, 1024, 3)), rng.normal(size=(2, 512, 3)), np.ones((2, 5)),
            np.zeros(2), np.zeros(2), "k" * 64, [], Storage(max_shard_mb=0.05))
    write_frame_shard(tmp_path / "a.h5", *args)
    held, create = [], h5py.Group.create_dataset
    monkeypatch.setattr(h5py.Group, "create_dataset", lambda self, *a, **k: held.append(create(self, *a, **k))
                        or held[-1])
    write_frame_shard(tmp_path / "b.h5", *args)
    assert len(held) == 6
    assert (tmp_path / "a.h5").read_bytes() == (tmp_path / "b.h5").read_bytes()
