"""SimKITTI: simulated sequences 00-10 along the real KITTI trajectories, one world each."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import KITTI

from kittiodom import kitti
from kittiodom.app.cli import main
from kittiodom.errors import InputError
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


@pytest.mark.parametrize("name, ids", [("simkitti-v1", "00-08"), ("simkitti-v1-mw", "11-77")])
def test_train_ids_print_what_prepare_takes(capsys, name, ids):
    assert main(["simkitti", "--protocol", name, "--train-ids"]) == 0
    assert capsys.readouterr().out.strip() == ids


def test_list_prints_the_frames(capsys):
    assert main(["simkitti", "--list"]) == 0
    out = capsys.readouterr().out
    assert "09  frames 0:1591" in out and "OUT-validation/08" in out


def test_world_frames_cut_each_training_trajectory_into_worlds_of_their_own():
    mw, v1 = protocol("simkitti-v1-mw"), protocol("simkitti-v1")
    pieces = mw.pieces()
    ids = [p.id for p in pieces]
    assert len(set(ids)) == len(ids) and len({p.seed for p in pieces}) == len(pieces)
    assert mw.train_ids() == [f"{n:02d}" for n in range(11, 78)]
    for seq in TRAIN:  # the pieces tile the same frames as simkitti-v1, in order, 100 at a time
        own = [p for p in pieces if p.trajectory == seq]
        assert own[0].frames[0] == v1.frames[seq][0] and own[-1].frames[1] == v1.frames[seq][1]
        assert all(a.frames[1] == b.frames[0] for a, b in zip(own[:-1], own[1:], strict=True))
        assert all(p.frames[1] - p.frames[0] <= 100 for p in own) and all(int(p.id) >= 11 for p in own)
    for seq in TEST:  # never cut, same world as simkitti-v1
        assert [(p.id, p.frames, p.seed) for p in pieces if p.trajectory == seq] == [(seq, v1.frames[seq], int(seq))]
    assert mw.validation == v1.validation and mw.validation[2] not in {p.seed for p in pieces}
    assert [p.id for p in v1.pieces()] == list(v1.frames)  # without world_frames nothing changes
    short_tail = dataclasses.replace(v1, frames={"04": (0, 271)}, world_frames=90)
    assert [p.frames for p in short_tail.pieces()] == [(0, 90), (90, 180), (180, 271)]  # 1 frame joins the last
    with pytest.raises(InputError, match="at most 89 fit"):
        dataclasses.replace(v1, world_frames=5).pieces()


def test_pieces_are_simulated_along_their_frames_in_a_world_each(tmp_path, monkeypatch, capsys):
    toy = PROTOCOLS["simkitti-toy"]
    monkeypatch.setitem(PROTOCOLS, "toy-mw", dataclasses.replace(toy, name="toy-mw", world_frames=6))
    out = tmp_path / "sim"
    assert main(["simkitti", "--out", str(out), "--protocol", "toy-mw", "--sequences", "04", "09",
                 "--workers", "1", "--no-progress"]) == 0
    pieces = [p for p in PROTOCOLS["toy-mw"].pieces() if p.trajectory == "04"]
    assert [p.frames for p in pieces] == [(0, 6), (6, 12)]
    assert sorted(p.name for p in (out / "sequences").iterdir()) == sorted([p.id for p in pieces] + ["09"])
    real = kitti.read_poses(KITTI / "poses" / "04.txt").poses
    for p in pieces:
        a, b = p.frames
        written = kitti.read_poses(out / "poses" / f"{p.id}.txt").poses
        np.testing.assert_allclose(written, np.linalg.inv(real[a]) @ real[a:b], atol=2e-6)
    # the second piece's first scan is frame 6 of 04, in another world than the whole sequence's
    whole = tmp_path / "whole"
    assert main(["simkitti", "--out", str(whole), "--protocol", "simkitti-toy", "--sequences", "04",
                 "--workers", "1", "--no-progress"]) == 0
    piece_scan = kitti.read_scan(out / "sequences" / pieces[1].id / "velodyne" / "000000.bin")
    whole_scan = kitti.read_scan(whole / "sequences" / "04" / "velodyne" / "000006.bin")
    assert len(piece_scan) > 1000 and (len(piece_scan) != len(whole_scan) or not np.allclose(piece_scan, whole_scan))
    assert f"train {pieces[0].id},{pieces[1].id}, test 09" in capsys.readouterr().out
