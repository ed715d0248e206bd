"""SimKITTI: simulated sequences 00-10 along the real KITTI trajectories, one world each."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import KITTI

from kittiodom import kitti
from kittiodom.app.cli import main
from kittiodom.sim.protocol import KITTI_FRAMES, PROTOCOLS, TEST, TRAIN, protocol


def test_protocols_follow_the_paper_split():
    for proto in PROTOCOLS.values():
        assert proto.train == TRAIN and proto.test == TEST
        assert set(proto.frames) == set(TRAIN) | set(TEST)
        for seq, (a, b) in proto.frames.items():
            assert 0 <= a < b <= KITTI_FRAMES[seq]
    v1 = protocol("simkitti-v1")
    assert v1.frames["09"] == (0, 1591) and v1.frames["10"] == (0, 1201)  # the test sequences whole
    seq, (a, b), seed = v1.validation
    assert b <= KITTI_FRAMES[seq] and a >= v1.frames[seq][1] and seed not in {int(s) for s in v1.frames}


def test_toy_root_follows_the_real_trajectories(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simkitti", "--out", str(out), "--protocol", "simkitti-toy", "--sequences", "04", "09",
                 "--workers", "1", "--no-progress"]) == 0
    assert sorted(p.name for p in (out / "sequences").iterdir()) == ["04", "09"]
    for seq in ("04", "09"):
        n = PROTOCOLS["simkitti-toy"].frames[seq][1]
        written = kitti.read_poses(out / "poses" / f"{seq}.txt").poses
        real = kitti.read_poses(KITTI / "poses" / f"{seq}.txt").poses[:n]
        real = np.linalg.inv(real[0]) @ real  # the simulator anchors the first written frame at I
        assert written.shape == (n, 4, 4)
        np.testing.assert_allclose(written, real, atol=2e-6)
        assert len(list((out / "sequences" / seq / "velodyne").glob("*.bin"))) == n
        assert (out / "sequences" / seq / "calib.txt").read_text().count("Tr:") == 1
    scan_04 = kitti.read_scan(out / "sequences" / "04" / "velodyne" / "000000.bin")
    scan_09 = kitti.read_scan(out / "sequences" / "09" / "velodyne" / "000000.bin")
    assert len(scan_04) > 1000 and len(scan_09) > 1000
    assert len(scan_04) != len(scan_09)  # a world of its own per sequence
    assert "seed 9" in capsys.readouterr().out


def test_validation_root_comes_with_its_sequence(tmp_path):
    out = tmp_path / "sim"
    assert main(["simkitti", "--out", str(out), "--protocol", "simkitti-toy", "--sequences", "04",
                 "--workers", "1", "--no-progress"]) == 0
    assert not (tmp_path / "sim-validation").exists()
    assert main(["simkitti", "--out", str(out), "--protocol", "simkitti-toy", "--sequences", "08",
                 "--workers", "1", "--no-progress"]) == 0
    assert len(kitti.read_poses(tmp_path / "sim-validation" / "poses" / "08.txt")) == 12


def test_whole_toy_protocol_writes_validation_root(tmp_path):
    out = tmp_path / "sim"
    assert main(["simkitti", "--out", str(out), "--protocol", "simkitti-toy", "--workers", "1", "--no-progress"]) == 0
    assert sorted(p.name for p in (out / "sequences").iterdir()) == sorted(TRAIN + TEST)
    val = kitti.read_poses(tmp_path / "sim-validation" / "poses" / "08.txt")
    assert len(val) == 12
    again = main(["simkitti", "--out", str(out), "--protocol", "simkitti-toy", "--workers", "1", "--no-progress"])
    assert again == 0  # a complete root is left as it is


@pytest.mark.parametrize("argv, message", [
    (["--protocol", "nope"], "unknown SimKITTI protocol 'nope'"),
    (["--sequences", "12"], "sequence 12 is not part of simkitti-toy"),
    (["--poses-root", "/nonexistent"], "needs the KITTI ground truth"),
])
def test_bad_input_is_one_line(tmp_path, capsys, argv, message):
    args = ["simkitti", "--out", str(tmp_path / "o"), "--protocol", "simkitti-toy", "--no-progress", *argv]
    if argv[0] == "--protocol":
        args = ["simkitti", "--out", str(tmp_path / "o"), "--no-progress", *argv]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_out_is_required_without_list(capsys):
    assert main(["simkitti", "--protocol", "simkitti-toy"]) == 2
    assert "--out KITTI_ROOT is required" in capsys.readouterr().err


def test_list_prints_the_frames(capsys):
    assert main(["simkitti", "--list"]) == 0
    out = capsys.readouterr().out
    assert "09  frames 0:1591" in out and "OUT-validation/08" in out
    assert list(PROTOCOLS) == ["simkitti-v1", "simkitti-full", "simkitti-toy"]
