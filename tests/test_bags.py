"""``--dataset bag:PATH``: ROS 1 bags, ROS 2 bags (sqlite3 and mcap storage) and plain ``.mcap`` files,
written here with rosbags' own writers from a small simulated drive and its LiDAR poses, must give
what the same drive gives as a KITTI root: the same scans (bit for bit), times (the header stamps),
ground truth and ``evaluate`` figures. Malformed bags are one-line errors, malformed messages bad
frames with their reason. Without rosbags, ``bag:`` says how to install it and nothing else changes."""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from kittiodom import kitti, tum
from kittiodom.app.cli import main
from kittiodom.errors import InputError
from kittiodom.folder_dataset import dataset_root, open_dataset, select_sequences

HAVE_ROSBAGS = importlib.util.find_spec("rosbags") is not None
needs_rosbags = pytest.mark.skipif(not HAVE_ROSBAGS, reason="rosbags is not installed (pip install 'kittiodom[bags]')")

T0 = 1_700_000_000_123_456_789
"""The first scan's header stamp (ns): an absolute clock, as a recording's."""
KINDS = ("ros1", "sqlite3", "mcap", "mcap-file")
CLOUD = "sensor_msgs/msg/PointCloud2"
FRAME = "velodyne"


@pytest.fixture(autouse=True)
def _quiet(monkeypatch):
    monkeypatch.setenv("KITTIODOM_NO_PROGRESS", "1")


# --- writing bags -----------------------------------------------------------------------------


def typestore(kind: str):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.LATEST)


def header(ts, kind: str, ns: int, frame_id: str = FRAME):
    T = ts.types
    stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
    if kind == "ros1":
        return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def field(ts, name: str, offset: int, datatype: int, count: int = 1):
    return ts.types["sensor_msgs/msg/PointField"](name=name, offset=offset, datatype=datatype, count=count)


def cloud(ts, kind: str, ns: int, data: np.ndarray, fields: list, point_step: int, width: int, height: int = 1,
          row_step: int | None = None, bigendian: bool = False, dense: bool = True):
    """A PointCloud2 of raw ``data`` bytes and the given layout (no check: malformed ones too)."""
    return ts.types[CLOUD](header=header(ts, kind, ns), height=height, width=width, fields=fields,
                           is_bigendian=bigendian, point_step=point_step,
                           row_step=width * point_step if row_step is None else row_step,
                           data=np.ascontiguousarray(data).view(np.uint8).reshape(-1), is_dense=dense)


def xyzi(ts, kind: str, ns: int, points: np.ndarray, dense: bool = True):
    """The plain layout: float32 x y z intensity, 16 bytes a point, as a KITTI scan."""
    fields = [field(ts, n, 4 * k, 7) for k, n in enumerate(("x", "y", "z", "intensity"))]
    return cloud(ts, kind, ns, np.ascontiguousarray(points, np.float32), fields, 16, len(points), dense=dense)


def pose_message(ts, kind: str, msgtype: str, ns: int, T: np.ndarray):
    types = ts.types
    q = tum.to_quaternions(T[None])[0]
    pose = types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
        orientation=types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return types[msgtype](header=header(ts, kind, ns, "map"), pose=pose)
    covariance = types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
    if msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped":
        return types[msgtype](header=header(ts, kind, ns, "map"), pose=covariance)
    twist = types["geometry_msgs/msg/TwistWithCovariance"](
        twist=types["geometry_msgs/msg/Twist"](linear=types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                              angular=types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
        covariance=np.zeros(36))
    return types[msgtype](header=header(ts, kind, ns, "map"), child_frame_id=FRAME, pose=covariance, twist=twist)


def write_bag(path: Path, kind: str, topics: dict[str, tuple[str, list]], ts=None) -> Path:
    """A bag of ``kind`` at ``path`` (a ``.bag``, a ROS 2 folder, or a ``.mcap`` file) holding, per topic,
    ``(msgtype, [(receive ns, message object or raw bytes), …])``; returns the path."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    ts = ts or typestore(kind)
    serialize = ts.serialize_ros1 if kind == "ros1" else ts.serialize_cdr
    folder = path.with_suffix("") if kind == "mcap-file" else path
    if kind == "ros1":
        writer = Writer1(path)
    else:
        plugin = StoragePlugin.SQLITE3 if kind == "sqlite3" else StoragePlugin.MCAP
        writer = Writer2(folder, version=9, storage_plugin=plugin)
    with writer:
        messages = []
        for topic, (msgtype, items) in topics.items():
            conn = writer.add_connection(topic, msgtype, typestore=ts)
            messages += [(ns, len(messages) + k, conn, msgtype, msg) for k, (ns, msg) in enumerate(items)]
        for ns, _, conn, msgtype, msg in sorted(messages, key=lambda m: (m[0], m[1])):
            writer.write(conn, ns, msg if isinstance(msg, bytes) else serialize(msg, msgtype))
    if kind == "mcap-file":
        shutil.move(next(folder.glob("*.mcap")), path)
        shutil.rmtree(folder)
    return path


def bag_name(kind: str) -> str:
    return {"ros1": "drive.bag", "mcap-file": "drive.mcap"}.get(kind, "drive")


def storage_file(bag: Path) -> Path:
    return next(p for p in sorted(bag.iterdir()) if p.suffix in (".db3", ".mcap")) if bag.is_dir() else bag


# --- the drive --------------------------------------------------------------------------------


class Drive:
    """A simulated 8-frame drive as a KITTI root (camera-0 poses, the simulator's ``Tr``) and, for the
    bags, its LiDAR poses ``Q_i = Tr⁻¹ P_i Tr`` as a bag holds them (through a unit quaternion)."""

    def __init__(self, root: Path):
        self.root = root
        seq = open_dataset(root).sequence("00")
        self.Tr = seq.Tr
        self.scans = [kitti.read_scan(seq.scan_file(f)) for f in seq.scan_frames]
        self.stamps = T0 + np.round(seq.times * 1e9).astype(np.int64)
        Q = seq.lidar_poses
        self.Q = tum.to_poses(Q[:, :3, 3], tum.to_quaternions(Q))  # what a pose message or a TUM line holds
        self.Q_file = Q


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Drive:
    if not HAVE_ROSBAGS:
        pytest.skip("rosbags is not installed")
    root = tmp_path_factory.mktemp("sim") / "kitti"
    assert main(["simulate", "--out", str(root), "--frames", "0:8", "--azimuth-steps", "300", "--no-progress"]) == 0
    return Drive(root)


@pytest.fixture(scope="module")
def scanner_root(drive, tmp_path_factory) -> Path:
    """The same drive as a KITTI root in the LiDAR's frame: ``Tr`` = I, the poses ``Q_i`` of the bags
    (17 digits), the same scans and times."""
    root = tmp_path_factory.mktemp("scanner") / "kitti"
    shutil.copytree(drive.root / "sequences", root / "sequences")
    (root / "sequences" / "00" / "simulation.json").unlink(missing_ok=True)
    kitti.write_calib(root / "sequences" / "00" / "calib.txt", np.eye(4))
    (root / "poses").mkdir()
    (root / "poses" / "00.txt").write_text(
        "".join(" ".join(repr(float(v)) for v in T[:3].ravel()) + "\n" for T in drive.Q))
    return root


def drive_topics(drive: Drive, kind: str, gt: str | None = "nav_msgs/msg/Odometry", cloud_topic: str = "/points") -> dict:
    ts = typestore(kind)
    topics = {cloud_topic: (CLOUD, [(int(ns), xyzi(ts, kind, int(ns), p)) for ns, p in zip(drive.stamps, drive.scans,
                                                                                             strict=True)])}
    if gt is not None:
        topics["/gt"] = (gt, [(int(ns), pose_message(ts, kind, gt, int(ns), T)) for ns, T in zip(drive.stamps, drive.Q,
                                                                                                strict=True)])
    return topics


GROUND_TRUTH = {"ros1": "nav_msgs/msg/Odometry", "sqlite3": "geometry_msgs/msg/PoseStamped",
                "mcap": "geometry_msgs/msg/PoseWithCovarianceStamped", "mcap-file": None}
"""Each kind of bag with another source of ground truth; the plain .mcap with a TUM file."""


@pytest.fixture(scope="module")
def bags(drive, tmp_path_factory) -> dict[str, str]:
    """``kind → --dataset spec`` of the drive in each kind of bag, with its ground truth."""
    out = {}
    for kind in KINDS:
        folder = tmp_path_factory.mktemp(kind)
        bag = write_bag(folder / bag_name(kind), kind, drive_topics(drive, kind, GROUND_TRUTH[kind]))
        if GROUND_TRUTH[kind] is None:
            tum.write_tum(folder / "gt.tum", drive.stamps / 1e9, drive.Q)
            out[kind] = f"bag:{bag}?tum={folder / 'gt.tum'}"
        else:
            out[kind] = f"bag:{bag}?poses=/gt"
    return out


# --- the same drive ---------------------------------------------------------------------------


@needs_rosbags
@pytest.mark.parametrize("kind", KINDS)
def test_a_bag_reads_as_the_drive_does_as_a_kitti_root(drive, bags, kind):
    dataset = open_dataset(bags[kind])
    assert select_sequences(dataset, None) == ["00"]
    seq = dataset.sequence("00")
    assert len(seq) == 8 and list(seq.scan_frames) == list(range(8)) and seq.frame_problems == {}
    for frame, scan in enumerate(drive.scans):
        assert np.array_equal(seq.scan(frame), scan)  # bit for bit
    assert np.array_equal(seq.stamps_ns, drive.stamps)
    assert np.allclose(seq.times - T0 / 1e9, (drive.stamps - T0) / 1e9, atol=1e-6)
    assert np.array_equal(seq.Tr, np.eye(4)) and seq.pose_frame == "scanner" and seq.cloud_frame_ids == [FRAME]
    gt = seq.ground_truth
    assert list(gt.frames) == list(range(8))
    assert np.allclose(gt.poses, drive.Q, rtol=0, atol=1e-12)
    assert np.allclose(gt.poses, drive.Q_file, rtol=0, atol=1e-9)  # the KITTI root's LiDAR poses
    assert np.allclose(seq.lidar_poses, drive.Q_file, rtol=0, atol=1e-9)
    assert np.allclose(drive.Tr @ gt.poses @ np.linalg.inv(drive.Tr), open_dataset(drive.root).sequence("00").poses,
                       rtol=0, atol=1e-9)  # and its camera-0 poses, with the root's Tr


def _metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())["sequences"]


SCORES = ("ate_m", "rte_m", "rte_rmse_m", "rre_deg", "rre_rmse_deg", "path_length_m")


@needs_rosbags
@pytest.mark.parametrize("kind", KINDS)
def test_evaluate_on_a_bag_scores_as_on_the_kitti_root(drive, bags, scanner_root, kind, tmp_path):
    common = ["--estimator", "icp", "--no-plots", "--quiet"]
    assert main(["evaluate", *common, "--dataset", bags[kind], "--out", str(tmp_path / "bag"),
                 "--save-format", "kitti", "tum"]) == 0
    assert main(["evaluate", *common, "--dataset", str(scanner_root), "--sequences", "00",
                 "--out", str(tmp_path / "root")]) == 0
    assert main(["evaluate", *common, "--dataset", str(drive.root), "--sequences", "00",
                 "--out", str(tmp_path / "camera")]) == 0
    bag, root, camera = _metrics(tmp_path / "bag")["00"], _metrics(tmp_path / "root")["00"], \
        _metrics(tmp_path / "camera")["00"]
    assert bag["frames"] == root["frames"] == 8 and bag["failed_frames"] == 0
    for key in SCORES:
        assert bag[key] == pytest.approx(root[key], rel=1e-9, abs=1e-12), key
    for key in ("rre_deg", "rre_rmse_deg"):  # rotations do not depend on the frame they are seen in
        assert bag[key] == pytest.approx(camera[key], rel=1e-7, abs=1e-10), key
    est = kitti.read_poses(tmp_path / "bag" / "00.txt").poses
    assert np.allclose(est, kitti.read_poses(tmp_path / "root" / "00.txt").poses, rtol=0, atol=1e-9)
    assert np.allclose(drive.Tr @ est @ np.linalg.inv(drive.Tr), kitti.read_poses(tmp_path / "camera" / "00.txt").poses,
                       rtol=0, atol=1e-9)  # the camera-0 estimate of the KITTI root
    stamps = tum.read_tum(tmp_path / "bag" / "00.tum").times
    assert np.allclose(stamps, drive.stamps / 1e9, rtol=0, atol=1e-6)  # TUM output in the bag's clock


@needs_rosbags
def test_a_file_estimate_of_the_bags_scans_scores_alike(drive, bags, tmp_path):
    """A trajectory written for the bag reads back on it (KITTI by line, TUM by the header stamps), and
    ``report`` reads the bag's evaluation."""
    first = tmp_path / "first"
    assert main(["evaluate", "--estimator", "constant-velocity", "--dataset", bags["ros1"], "--out", str(first),
                 "--no-plots", "--quiet", "--save-format", "kitti", "tum"]) == 0
    for fmt in ("kitti", "tum"):
        again = tmp_path / fmt
        assert main(["evaluate", "--estimator", f"file:{first}", "--format", fmt, "--dataset", bags["ros1"],
                     "--out", str(again), "--no-plots", "--quiet"]) == 0
        for key in SCORES:
            assert _metrics(again)["00"][key] == pytest.approx(_metrics(first)["00"][key], rel=1e-9, abs=1e-12)
    assert main(["report", str(first), "--out", str(tmp_path / "report"), "--intervals", "none"]) == 0
    assert "Sequence 00" in (tmp_path / "report" / "report.md").read_text()
    run = json.loads((first / "run.json").read_text())
    assert run["dataset"]["root"].startswith("bag:/") and run["dataset"]["root"].endswith(Path(bags["ros1"][4:]).name)
    assert run["dataset"]["sequences"]["00"]["pose_frame"] == "scanner"  # the LiDAR's poses, drawn as a top view
    codes = {w["code"] for w in _metrics(first)["00"].get("warnings", [])}
    assert "no-ground-truth" not in codes  # no 'KITTI 00 has public ground truth' warning for a bag


# --- time matching ----------------------------------------------------------------------------


@needs_rosbags
def test_ground_truth_between_poses_is_interpolated(drive, tmp_path):
    """Poses at every other scan only, stamped 20 ms late: a scan's pose is interpolated between the two
    around it (slerp) when both are within max_time_diff; scans outside the poses' span are left out."""
    from scipy.spatial.transform import Rotation, Slerp

    kind = "mcap"
    ts = typestore(kind)
    topics = drive_topics(drive, kind, gt=None)
    stamps = drive.stamps[::2] + 20_000_000  # scans at 0.0 … 0.7 s, poses at 0.02, 0.22, 0.42, 0.62 s
    topics["/gt"] = ("nav_msgs/msg/Odometry", [(int(ns), pose_message(ts, kind, "nav_msgs/msg/Odometry", int(ns), T))
                                               for ns, T in zip(stamps, drive.Q[::2], strict=True)])
    bag = write_bag(tmp_path / "drive", kind, topics)
    seq = open_dataset(f"bag:{bag}?poses=/gt&max_time_diff=0.2").sequence("00")
    # scan 0 lies before the first pose, scan 7 after the last
    assert list(seq.scan_frames) == [1, 2, 3, 4, 5, 6] and list(seq.unposed_scan_frames) == [0, 7]
    t = (stamps - T0) / 1e9
    slerp = Slerp(t, Rotation.from_matrix(drive.Q[::2, :3, :3]))
    at = (drive.stamps[1:7] - T0) / 1e9
    gt = seq.ground_truth.poses
    assert np.allclose(gt[:, :3, :3], slerp(at).as_matrix(), rtol=0, atol=1e-12)
    for k in range(3):
        assert np.allclose(gt[:, k, 3], np.interp(at, t, drive.Q[::2, k, 3]), rtol=0, atol=1e-12)
    # 0.15 s: scans 1, 3, 5 have poses 80 and 120 ms away; scans 2, 4, 6 one 180 ms before them
    assert list(open_dataset(f"bag:{bag}?poses=/gt&max_time_diff=0.15").sequence("00").scan_frames) == [1, 3, 5]
    with pytest.raises(InputError, match=r"no scan has a ground-truth pose within max_time_diff 0.1 s"):
        _ = open_dataset(f"bag:{bag}?poses=/gt").sequence("00").ground_truth  # the default tolerance


@needs_rosbags
def test_a_pose_at_the_scan_time_is_used_as_is_and_gaps_are_gaps(drive, tmp_path):
    """Poses stamped at the scan times except frame 4's: 3 and 5 keep their own poses exactly; 4 is
    interpolated (its neighbours 0.1 s away) by default and is a gap with max_time_diff 0.05."""
    kind = "ros1"
    ts = typestore(kind)
    topics = drive_topics(drive, kind, gt=None)
    keep = [0, 1, 2, 3, 5, 6, 7]
    topics["/gt"] = ("geometry_msgs/msg/PoseStamped",
                     [(int(drive.stamps[i]), pose_message(ts, kind, "geometry_msgs/msg/PoseStamped", int(drive.stamps[i]),
                                                         drive.Q[i])) for i in keep])
    bag = write_bag(tmp_path / "drive.bag", kind, topics)
    seq = open_dataset(f"bag:{bag}?poses=/gt").sequence("00")
    assert list(seq.scan_frames) == list(range(8))
    assert np.array_equal(seq.ground_truth.select(np.array(keep)).poses[:, :3, 3], drive.Q[keep, :3, 3])
    gapped = open_dataset(f"bag:{bag}?poses=/gt&max_time_diff=0.05").sequence("00")
    assert list(gapped.scan_frames) == keep and list(gapped.unposed_scan_frames) == [4]
    out = tmp_path / "out"
    assert main(["evaluate", "--estimator", "icp", "--dataset", f"bag:{bag}?poses=/gt&max_time_diff=0.05",
                 "--out", str(out), "--no-plots", "--quiet"]) == 0
    values = _metrics(out)["00"]
    assert values["skipped_pairs"] == 1 and values["frames"] == 7


# --- point layouts ----------------------------------------------------------------------------


def _layout_cloud(ts, kind: str, ns: int, xyz: np.ndarray, intensity: np.ndarray | None = None,
                  bigendian: bool = True, height: int = 2):
    """float64 x y z (and uint16 intensity) with padding fields between them, big-endian, in ``height``
    rows padded by 8 bytes each: the layout of no KITTI scan."""
    order = ">" if bigendian else "<"
    names = ["pad0", "x", "ring", "y", "z"] + (["intensity"] if intensity is not None else [])
    formats = [f"{order}u4", f"{order}f8", f"{order}u2", f"{order}f8", f"{order}f8"] + \
        ([f"{order}u2"] if intensity is not None else [])
    offsets = [0, 4, 12, 16, 24] + ([34] if intensity is not None else [])
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": 40})
    points = np.zeros(len(xyz), dtype)
    points["pad0"], points["ring"] = 0xDEADBEEF, 7
    points["x"], points["y"], points["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if intensity is not None:
        points["intensity"] = intensity
    width = len(xyz) // height
    rows = np.zeros((height, width * 40 + 8), np.uint8)
    rows[:, : width * 40] = points.view(np.uint8).reshape(height, width * 40)
    fields = [field(ts, "pad0", 0, 6), field(ts, "x", 4, 8), field(ts, "ring", 12, 4), field(ts, "y", 16, 8),
              field(ts, "z", 24, 8)] + ([field(ts, "intensity", 34, 4)] if intensity is not None else [])
    return cloud(ts, kind, ns, rows, fields, 40, width, height=height, row_step=width * 40 + 8, bigendian=bigendian)


@needs_rosbags
@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_any_declared_layout_is_decoded(kind, tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(0, 20, (600, 3))
    refl = rng.integers(0, 65535, 600).astype(np.uint16)
    ts = typestore(kind)
    topics = {"/points": (CLOUD, [(T0, _layout_cloud(ts, kind, T0, xyz, refl)),
                                  (T0 + 10**8, _layout_cloud(ts, kind, T0 + 10**8, xyz[:400], None, bigendian=False,
                                                             height=4))])}
    bag = write_bag(tmp_path / bag_name(kind), kind, topics)
    seq = open_dataset(f"bag:{bag}").sequence("00")
    first, second = seq.scan(0), seq.scan(1)
    assert first.dtype == np.float32 and first.shape == (600, 4)
    assert np.array_equal(first[:, :3], xyz.astype(np.float32)) and np.array_equal(first[:, 3], refl.astype(np.float32))
    assert np.array_equal(second[:, :3], xyz[:400].astype(np.float32)) and not second[:, 3].any()  # no intensity: 0


# --- malformed messages: bad frames -----------------------------------------------------------


def _bad_drive(drive: Drive, kind: str) -> tuple[dict, dict[int, str]]:
    """The drive with malformed clouds in frames 2–7, and the reason each must give."""
    ts = typestore(kind)
    topics = drive_topics(drive, kind)
    clouds = topics["/points"][1]
    s = drive.scans
    ns = [int(n) for n in drive.stamps]
    nan = s[2].copy()
    nan[:10, 0] = np.nan
    clouds[2] = (ns[2], xyzi(ts, kind, ns[2], nan))  # is_dense, but NaN
    f32 = [field(ts, n, 4 * k, 7) for k, n in enumerate(("x", "y", "z", "intensity"))]
    clouds[3] = (ns[3], cloud(ts, kind, ns[3], s[3], f32, 12, len(s[3]), row_step=16 * len(s[3])))  # point_step 12
    clouds[4] = (ns[4], cloud(ts, kind, ns[4], s[4][:-1], f32, 16, len(s[4])))  # a point short
    clouds[5] = (ns[5], cloud(ts, kind, ns[5], s[5], f32[:2] + [field(ts, "i", 8, 7)], 16, len(s[5])))  # no z
    clouds[6] = (ns[6], cloud(ts, kind, ns[6], s[6], [field(ts, "x", 0, 9)] + f32[1:], 16, len(s[6])))
    clouds[7] = (ns[6], xyzi(ts, kind, ns[6], s[7]))  # frame 6's stamp again
    reasons = {2: "is_dense, but 10 of", 3: "field 'intensity' (float32 at offset 12) does not fit in point_step 12",
               4: f"data holds {16 * len(s[4]) - 16} bytes, not height 1 × row_step {16 * len(s[4])}",
               5: "no field 'z' (fields: x y i)", 6: "field 'x' has unknown datatype 9",
               7: "is not after frame 6's"}
    return topics, reasons


@needs_rosbags
@pytest.mark.parametrize("kind", ["ros1", "sqlite3"])
def test_malformed_messages_are_bad_frames_with_their_reason(drive, kind, tmp_path):
    topics, reasons = _bad_drive(drive, kind)
    bag = write_bag(tmp_path / bag_name(kind), kind, topics)
    seq = open_dataset(f"bag:{bag}?poses=/gt").sequence("00")
    assert sorted(seq.frame_problems) == [3, 4, 5, 6, 7]  # frame 2's NaN are found when it is decoded
    assert list(seq.scan_frames) == [0, 1, 2, 3, 4, 5, 6]  # frame 7 has no time, so no ground truth: left out
    for frame, reason in reasons.items():
        with pytest.raises(InputError) as err:
            seq.scan(frame)
        message = str(err.value)
        assert reason in message and f"frame {frame} (/points" in message and "\n" not in message, message
        assert message.startswith(str(bag)), message
    assert np.array_equal(seq.scan(1), drive.scans[1])


@needs_rosbags
def test_evaluate_refuses_or_counts_a_bad_frame(drive, tmp_path, capsys):
    topics, _ = _bad_drive(drive, "ros1")
    topics["/points"][1][3:] = [(int(n), xyzi(typestore("ros1"), "ros1", int(n), p))
                                for n, p in zip(drive.stamps[3:], drive.scans[3:], strict=True)]  # only frame 2 bad
    bag = write_bag(tmp_path / "drive.bag", "ros1", topics)
    args = ["evaluate", "--estimator", "icp", "--dataset", f"bag:{bag}?poses=/gt", "--no-plots", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "frame 2 (/points" in err and "non-finite" in err, err
    assert not (tmp_path / "a").exists()
    assert main([*args, "--out", str(tmp_path / "b"), "--keep-going"]) == 0
    failures = json.loads((tmp_path / "b" / "failures.json").read_text())
    assert failures[0]["frame"] == 2 and failures[0]["stage"] == "load"
    assert _metrics(tmp_path / "b")["00"]["failed_frames"] >= 1


@needs_rosbags
def test_invalid_points_of_a_cloud_that_is_not_dense_are_dropped(drive, tmp_path):
    ts = typestore("mcap")
    points = drive.scans[0].copy()
    points[::3, 1] = np.nan
    topics = {"/points": (CLOUD, [(T0, xyzi(ts, "mcap", T0, points, dense=False)),
                                  (T0 + 1, xyzi(ts, "mcap", T0 + 1, np.full((5, 4), np.nan, np.float32), dense=False))])}
    bag = write_bag(tmp_path / "drive.mcap", "mcap-file", topics, ts)
    seq = open_dataset(f"bag:{bag}").sequence("00")
    assert np.array_equal(seq.scan(0), drive.scans[0][np.isfinite(points).all(axis=1)])
    with pytest.raises(InputError, match="frame 1 .*no point with finite coordinates"):
        seq.scan(1)


# --- malformed bags: one-line errors ----------------------------------------------------------


@needs_rosbags
@pytest.mark.parametrize("kind", KINDS)
def test_a_truncated_bag_is_a_one_line_error(drive, kind, tmp_path, cli_refuses):
    bag = write_bag(tmp_path / bag_name(kind), kind, drive_topics(drive, kind))
    target = storage_file(bag)
    data = target.read_bytes()
    target.write_bytes(data[: len(data) // 2])
    cli_refuses(["evaluate", "--estimator", "icp", "--dataset", f"bag:{bag}", "--out", str(tmp_path / "out"),
                 "--no-plots", "--quiet"], "cannot read the bag", tmp_path / "out")


@needs_rosbags
def test_a_bag_without_point_clouds_names_its_topics(tmp_path, cli_refuses):
    """A topic of a message type no ROS distribution knows (defined in the bag only), and a string topic:
    neither is a point cloud."""
    from rosbags.typesys import get_types_from_msg

    ts = typestore("ros1")
    ts.register(get_types_from_msg("uint32 count\nfloat32[] ranges\n", "my_msgs/msg/Sweep"))
    sweep = ts.types["my_msgs/msg/Sweep"](count=3, ranges=np.ones(3, np.float32))
    chatter = ts.types["std_msgs/msg/String"](data="hello")
    bag = write_bag(tmp_path / "odd.bag", "ros1", {"/sweep": ("my_msgs/msg/Sweep", [(T0, sweep)]),
                                                   "/chatter": ("std_msgs/msg/String", [(T0, chatter)])}, ts)
    out = tmp_path / "out"
    args = ["evaluate", "--estimator", "icp", "--out", str(out), "--no-plots", "--quiet", "--dataset"]
    cli_refuses([*args, f"bag:{bag}"], f"no {CLOUD} topic in the bag (topics: /chatter (std_msgs/msg/String), "
                "/sweep (my_msgs/msg/Sweep))", out)
    cli_refuses([*args, f"bag:{bag}?topic=/sweep"], f"topic /sweep is my_msgs/msg/Sweep, not {CLOUD}", out)
    cli_refuses([*args, f"bag:{bag}?topic=/none"], "no topic '/none' in the bag", out)


@needs_rosbags
def test_the_topic_option_chooses_among_point_cloud_topics(drive, tmp_path, cli_refuses):
    kind = "sqlite3"
    topics = drive_topics(drive, kind)
    topics["/front"] = topics.pop("/points")
    topics["/rear"] = (CLOUD, topics["/front"][1][:3])
    bag = write_bag(tmp_path / "two", kind, topics)
    out = tmp_path / "out"
    args = ["evaluate", "--estimator", "icp", "--out", str(out), "--no-plots", "--quiet", "--dataset"]
    cli_refuses([*args, f"bag:{bag}"], f"2 {CLOUD} topics (/front, /rear): choose one with bag:PATH?topic=NAME", out)
    cli_refuses([*args, f"bag:{bag}?topic=/front&poses=/front"], "ground-truth topic /front is sensor_msgs", out)
    cli_refuses([*args, f"bag:{bag}?topic=/front&poses=/gt&tum=x.tum"], "poses= and tum= both", out)
    cli_refuses([*args, f"bag:{bag}?topic=/front&colour=red"], "unknown bag option 'colour'", out)
    cli_refuses([*args, f"bag:{bag}?topic=/front&max_time_diff=-1"], "must be a positive number", out)
    cli_refuses([*args, f"bag:{bag}?topic=/front", "--sequences", "01"], "the bag is one sequence, 00", out)
    cli_refuses([*args, f"bag:{bag}?topic=/front&id=run1"], "1 to 4 digits", out)
    assert len(open_dataset(f"bag:{bag}?topic=/rear").sequence("00")) == 3
    seq = open_dataset(f"bag:{bag}?topic=/front&poses=/gt&id=0007").sequence("0007")
    assert len(seq) == 8 and np.array_equal(seq.scan(7), drive.scans[7])


@needs_rosbags
def test_a_malformed_pose_is_a_one_line_error(drive, tmp_path):
    kind = "mcap"
    ts = typestore(kind)
    topics = drive_topics(drive, kind)
    bad = drive.Q[3].copy()
    bad[0, 3] = np.nan
    topics["/gt"][1][3] = (int(drive.stamps[3]), pose_message(ts, kind, "nav_msgs/msg/Odometry", int(drive.stamps[3]), bad))
    bag = write_bag(tmp_path / "drive", kind, topics)
    with pytest.raises(InputError, match=r"ground-truth topic /gt message 3: NaN or infinite value"):
        _ = open_dataset(f"bag:{bag}?poses=/gt").sequence("00").ground_truth


def test_not_a_bag_is_a_one_line_error(tmp_path, cli_refuses):
    (tmp_path / "scans").mkdir()
    (tmp_path / "notes.txt").write_text("x")
    out = tmp_path / "out"
    args = ["evaluate", "--estimator", "icp", "--out", str(out), "--no-plots", "--quiet", "--dataset"]
    cli_refuses([*args, f"bag:{tmp_path / 'none.bag'}"], "bag not found", out)
    cli_refuses([*args, f"bag:{tmp_path / 'scans'}"], "a folder without metadata.yaml", out)
    cli_refuses([*args, f"bag:{tmp_path / 'notes.txt'}"], "not a bag (.txt)", out)
    cli_refuses([*args, "bag:"], "no bag path", out)


# --- the spec, laziness, and rosbags missing --------------------------------------------------


def test_the_spec_grammar(tmp_path):
    from kittiodom.bag_dataset import parse_spec

    assert parse_spec("bag:/d/x.bag") == (Path("/d/x.bag"), {})
    assert parse_spec("bag:/d/x.bag?topic=/points&poses=/gt&max_time_diff=0.05") == (
        Path("/d/x.bag"), {"topic": "/points", "poses": "/gt", "max_time_diff": "0.05"})
    odd = tmp_path / "what?.mcap"
    odd.write_bytes(b"")
    assert parse_spec(f"bag:{odd}") == (odd, {})  # an existing path keeps its '?'
    for bad, message in (("bag:x.bag?topic", "expected KEY=VALUE"), ("bag:x.bag?topic=/a&topic=/b", "given twice"),
                         ("bag:x.bag?frame=lidar", "unknown bag option 'frame'")):
        with pytest.raises(InputError, match=message):
            parse_spec(bad)
    assert dataset_root(f"bag:{tmp_path / 'd' / 'x.bag'}?topic=/p") == tmp_path / "d"
    (tmp_path / "ros2").mkdir()
    assert dataset_root(f"bag:{tmp_path / 'ros2'}") == tmp_path / "ros2"


@needs_rosbags
def test_a_scan_is_read_from_the_bag_when_asked_for(drive, bags):
    """The index pass keeps no cloud; a scan reads just its own message, by receive time."""
    seq = open_dataset(bags["ros1"]).sequence("00")
    _ = seq.index
    assert all(np.asarray(v).nbytes < 1000 for v in seq.index.values())
    reader = seq.reader()
    calls = []
    real = reader.messages

    def spy(*args, **kwargs):
        for item in real(*args, **kwargs):
            calls.append((kwargs.get("start"), item[1]))
            yield item

    reader.messages = spy
    assert np.array_equal(seq.scan(5), drive.scans[5])
    assert calls == [(int(seq.index["log_ns"][5]), int(seq.index["log_ns"][5]))]


def test_without_rosbags_a_bag_says_how_to_install_it(tmp_path, monkeypatch, cli_refuses):
    for name in [m for m in sys.modules if m == "rosbags" or m.startswith("rosbags.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "rosbags", None)  # import rosbags → ImportError
    bag = tmp_path / "drive.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n")
    out = tmp_path / "out"
    cli_refuses(["evaluate", "--estimator", "icp", "--dataset", f"bag:{bag}", "--out", str(out), "--no-plots",
                 "--quiet"], "needs the rosbags package", out)
    with pytest.raises(InputError, match=r"pip install 'kittiodom\[bags\]'"):
        open_dataset(f"bag:{bag}")
