"""ROS bags and MCAP files as datasets (``--dataset bag:PATH[?KEY=VALUE&…]``), read lazily through rosbags.

``PATH`` is a ROS 1 bag (``drive.bag``), a ROS 2 bag folder (``metadata.yaml`` and its ``.db3`` or
``.mcap`` files) or one storage file alone (``drive.mcap``, ``drive.db3``). Options follow a ``?``,
joined by ``&`` (quote the spec in a shell)::

    topic=/points            the sensor_msgs/PointCloud2 topic (default: the bag's only one)
    poses=/ground_truth      ground truth from a nav_msgs/Odometry, geometry_msgs/PoseStamped or
                             geometry_msgs/PoseWithCovarianceStamped topic of the bag …
    tum=FILE                 … or from a TUM file (``timestamp tx ty tz qx qy qz qw``, seconds)
    max_time_diff=0.1        seconds: how far a ground-truth pose may be from a scan's time
    id=NN                    the sequence id, 1 to 4 digits (default ``00``)

A bag is one sequence. Frame ``i`` is the ``i``-th message of the cloud topic in the bag's order
(receive time), its time the message's ``header.stamp`` (:attr:`BagSequence.stamps_ns`, and
:attr:`BagSequence.times` in seconds since the Unix epoch, or whatever clock the bag's stamps count).
The bag is read once to index the messages (receive time, stamp, layout check), none kept; each scan
is read again from the bag when asked for (:meth:`BagSequence.scan`).

Points: the fields ``x``, ``y``, ``z`` and the first of :data:`INTENSITY_FIELDS` (reflectance 0
without one) of any layout the message declares (``datatype``, ``offset``, ``point_step``,
``row_step``, ``is_bigendian``, ``height`` > 1), decoded with one numpy structured dtype, as
(N, 4) float32 like a KITTI scan. Non-finite points of a cloud that says ``is_dense: false`` (it may
hold invalid points, ROS's convention for no return) are dropped; in a cloud that says
``is_dense: true`` they make the message malformed.

Ground truth: the pose of the LiDAR (the clouds' frame) in any fixed world frame, as the
topic's messages or the TUM file give it (their ``header.stamp`` / timestamp). The pose of scan
time ``t`` is the pose stamped ``t`` (within :data:`SAME_TIME`, 1 µs), else the linear
interpolation of the two poses around ``t`` (position linearly, rotation along the shortest arc,
slerp), if each is at most ``max_time_diff`` from ``t``. Scans with no such pose are left out of the
run (:attr:`BagSequence.unposed_scan_frames`, gaps as for KITTI-360). The poses are the scanner's
own: ``Tr`` is the identity, as for a scan folder without ``calib.txt``.

Malformed messages are bad frames: :meth:`BagSequence.scan` raises an :class:`InputError` with one
line naming the bag, the frame, the topic and the reason. A bag that cannot be read (truncated,
not a bag), a topic that is missing or not of the right type, a malformed pose, are one-line
errors when the dataset is opened or first indexed.
"""

from __future__ import annotations

import functools
import math
import os
import re
from pathlib import Path

import numpy as np

from kittiodom import tum
from kittiodom.dataset import Sequence
from kittiodom.errors import InputError
from kittiodom.trajectory import Trajectory

PREFIX = "bag:"
INSTALL = "pip install 'kittiodom[bags]'"
"""How to install what ``bag:`` needs (the ``bags`` extra: rosbags)."""
OPTIONS = ("topic", "poses", "tum", "max_time_diff", "id")
DEFAULT_MAX_TIME_DIFF = 0.1
"""Seconds a ground-truth pose may be from the scan time it is used for (one KITTI scan period)."""
SAME_TIME = 1e-6
"""Seconds within which a pose counts as stamped at the scan time (used as is, not interpolated):
a TUM file's float seconds near 1.7e9 s keep about 0.2 µs."""
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
POSE_TYPES = {
    "nav_msgs/msg/Odometry": "pose.pose",
    "geometry_msgs/msg/PoseWithCovarianceStamped": "pose.pose",
    "geometry_msgs/msg/PoseStamped": "pose",
}
"""The message types a ground-truth topic may have, and where their pose is."""
INTENSITY_FIELDS = ("intensity", "scalar_intensity", "reflectance", "remission", "scalar_reflectance")
"""Fields read as reflectance, first present wins (the names :mod:`kittiodom.folder_dataset` reads in PCD/PLY)."""
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
"""``sensor_msgs/PointField`` datatypes (INT8 … FLOAT64) as numpy type codes (byte order added)."""
_TYPE_NAMES = {1: "int8", 2: "uint8", 3: "int16", 4: "uint16", 5: "int32", 6: "uint32", 7: "float32", 8: "float64"}
_ID = re.compile(r"\d{1,4}")
DEFAULT_ID = "00"
_SHOWN = 8


# --- the spec -------------------------------------------------------------------------------


def parse_spec(spec: str | os.PathLike) -> tuple[Path, dict[str, str]]:
    """``(bag path, options)`` of ``bag:PATH[?KEY=VALUE&…]`` (the prefix is optional here).

    A ``?`` splits path and options unless the whole text names an existing path. Keys are
    :data:`OPTIONS`; an unknown or repeated key, or one without a value, is an :class:`InputError`.
    """
    text = os.fspath(spec)
    text = text[len(PREFIX):] if text.startswith(PREFIX) else text
    options: dict[str, str] = {}
    if "?" in text and not Path(text).expanduser().exists():
        text, _, query = text.rpartition("?")
        for item in query.split("&"):
            key, sep, value = item.partition("=")
            key = key.strip()
            if not sep or not key or not value.strip():
                raise InputError(f"bag option {item!r}: expected KEY=VALUE (keys: {', '.join(OPTIONS)})")
            if key not in OPTIONS:
                raise InputError(f"unknown bag option {key!r} (known: {', '.join(OPTIONS)})")
            if key in options:
                raise InputError(f"bag option {key!r} given twice")
            options[key] = value.strip()
    if not text:
        raise InputError(f"no bag path in {os.fspath(spec)!r} (expected {PREFIX}PATH[?topic=NAME&poses=NAME])")
    return Path(text).expanduser(), options


def bag_root(spec: str | os.PathLike) -> Path:
    """The folder a ``bag:`` spec names: the ROS 2 bag folder, or the folder holding the bag file."""
    path, _ = parse_spec(spec)
    return path if path.is_dir() or not path.suffix else path.parent


def _msgtype(name: str | None) -> str | None:
    """``sensor_msgs/PointCloud2`` (ROS 1 style) as ``sensor_msgs/msg/PointCloud2``."""
    if name is None:
        return None
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def _listing(topics: dict) -> str:
    shown = [f"{name} ({_msgtype(info.msgtype) or 'mixed types'})" for name, info in list(topics.items())[:_SHOWN]]
    more = f", … {len(topics) - _SHOWN} more" if len(topics) > _SHOWN else ""
    return ", ".join(shown) + more if shown else "none"


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or "no detail"
    return f"{type(exc).__name__}: {text}"


# --- point clouds ---------------------------------------------------------------------------


def cloud_layout(msg) -> tuple[np.dtype, str | None] | str:
    """``(dtype, intensity field)`` that reads one point of the ``sensor_msgs/PointCloud2`` ``msg``,
    or why its layout cannot be read (a one-line reason).

    The dtype has fields ``x``, ``y``, ``z`` (and ``i`` for the intensity field), the message's own
    offsets and byte order, and ``point_step`` as its size.
    """
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    size = len(msg.data)
    if height * width == 0:
        return f"empty cloud (height {height} × width {width})"
    if point_step <= 0:
        return f"point_step {point_step}: not a positive number of bytes"
    if row_step < width * point_step:
        return f"row_step {row_step} < width {width} × point_step {point_step}"
    if size != height * row_step:
        return f"data holds {size} bytes, not height {height} × row_step {row_step} = {height * row_step}"
    fields: dict[str, object] = {}
    for field in msg.fields:
        if field.name in fields and field.name in ("x", "y", "z", *INTENSITY_FIELDS):
            return f"field {field.name!r} declared twice"
        fields.setdefault(field.name, field)
    missing = [name for name in ("x", "y", "z") if name not in fields]
    if missing:
        have = " ".join(str(f.name) for f in msg.fields) or "none"
        return f"no field {missing[0]!r} (fields: {have})"
    intensity = next((name for name in INTENSITY_FIELDS if name in fields), None)
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for key, name in (("x", "x"), ("y", "y"), ("z", "z"), ("i", intensity)):
        if name is None:
            continue
        field = fields[name]
        datatype, offset, count = int(field.datatype), int(field.offset), int(field.count)
        if datatype not in DATATYPES:
            return f"field {name!r} has unknown datatype {datatype} (known: 1–8, int8 … float64)"
        if count < 1:
            return f"field {name!r} has count {count}"
        item = np.dtype(DATATYPES[datatype]).itemsize
        if offset < 0 or offset + item > point_step:
            return (f"field {name!r} ({_TYPE_NAMES[datatype]} at offset {offset}) does not fit in point_step "
                    f"{point_step}")
        names.append(key)
        formats.append(order + DATATYPES[datatype])
        offsets.append(offset)
    try:
        dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    except (TypeError, ValueError) as exc:
        return f"fields x y z cannot be read with point_step {point_step} ({exc})"
    return dtype, intensity


def decode_cloud(msg) -> np.ndarray:
    """(N, 4) float32 ``x y z reflectance`` of a ``sensor_msgs/PointCloud2`` message, vectorised.

    Rows padded beyond ``width × point_step`` are cut; with ``is_dense: false`` points with a
    non-finite coordinate are dropped. Raises ``ValueError`` with the reason for a malformed message.
    """
    layout = cloud_layout(msg)
    if isinstance(layout, str):
        raise ValueError(layout)
    dtype, intensity = layout
    height, width, row_step = int(msg.height), int(msg.width), int(msg.row_step)
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if row_step != width * dtype.itemsize:
        data = np.ascontiguousarray(data.reshape(height, row_step)[:, : width * dtype.itemsize]).reshape(-1)
    cloud = data.view(dtype)
    points = np.empty((len(cloud), 4), dtype=np.float32)
    for k, name in enumerate(("x", "y", "z")):
        points[:, k] = cloud[name]
    points[:, 3] = cloud["i"] if intensity is not None else 0.0
    # float64 column sums are finite exactly when every coordinate is (float32 values cannot overflow them);
    # a row-wise test (slow on a 3-wide axis) only when one is not
    if math.isfinite(sum(float(points[:, k].sum(dtype=np.float64)) for k in range(3))):
        return points
    finite = np.isfinite(points[:, :3]).all(axis=1)
    if not finite.all():
        bad = int(len(finite) - finite.sum())
        if msg.is_dense:
            raise ValueError(f"is_dense, but {bad} of {len(points)} points have non-finite coordinates (NaN or inf)")
        points = points[finite]
    if not len(points):
        raise ValueError(f"no point with finite coordinates (is_dense false, {len(finite)} invalid points)")
    return points


# --- reading the bag ------------------------------------------------------------------------


def _rosbags():
    """The rosbags reader and type stores; a one-line :class:`InputError` with the install command without them."""
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise InputError(f"reading bags (--dataset {PREFIX}…) needs the rosbags package ({exc.name or exc} is "
                         f"missing): {INSTALL}") from None
    return AnyReader, get_typestore(Stores.LATEST)


def _stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _seconds(ns: int) -> str:
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d} s"


class BagSequence(Sequence):
    """The one sequence of a bag (see the module docstring): :class:`kittiodom.dataset.Sequence`'s
    interface, so ``evaluate`` runs and scores it as any other."""

    odometry_benchmark = False

    @property
    def pose_frame(self) -> str:
        """The frame of the poses (:data:`kittiodom.eval.style.POSE_FRAMES`): the LiDAR's own (``Tr`` = I)."""
        return "scanner"

    def __init__(self, path: Path, options: dict[str, str] | None = None):
        self.options = dict(options or {})
        self.root = Path(path)
        self.dir = self.root
        self.id = self.options.get("id", DEFAULT_ID)
        self.storage_files = self._storage_files()
        """The files holding the messages (the bag itself, or a ROS 2 folder's ``.db3`` / ``.mcap``)."""
        self.bag_file = self.storage_files[0]
        self.velodyne_dir = self.root
        self.labels_dir = self.root / "labels"
        self.times_file = self.bag_file
        self.calib_file = self.bag_file
        self.tum_file = Path(self.options["tum"]).expanduser() if "tum" in self.options else None
        self.max_time_diff = _positive(self.options.get("max_time_diff", DEFAULT_MAX_TIME_DIFF), "max_time_diff")
        self._reader = None
        self.topic, self.pose_topic = self._choose_topics()
        self.poses_file = self.tum_file if self.tum_file is not None else self.bag_file
        """Where the ground truth is: the TUM file, or the bag."""

    def __repr__(self) -> str:
        return f"BagSequence({str(self.root)!r}, topic={self.topic!r})"

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_reader"] = None  # an open bag does not travel; it is opened again on first use
        return state

    def _storage_files(self) -> list[Path]:
        if not self.root.is_dir():
            return [self.root]
        files = sorted(p for p in self.root.iterdir() if p.suffix in (".db3", ".mcap", ".zstd") and p.is_file())
        if not files:
            raise InputError("a ROS 2 bag folder without .db3 or .mcap files", self.root)
        return files

    # --- the reader

    def reader(self):
        """The open ``rosbags.highlevel.AnyReader`` of the bag (opened on first use)."""
        if self._reader is None:
            AnyReader, store = _rosbags()
            try:
                reader = AnyReader([self.root], default_typestore=store)
                reader.open()
            except Exception as exc:  # a truncated or foreign file: whatever rosbags raises, one line
                raise InputError(f"cannot read the bag ({_one_line(exc)})", self.root) from None
            self._reader = reader
        return self._reader

    def close(self) -> None:
        """Close the bag (it is opened again when needed)."""
        if self._reader is not None:
            reader, self._reader = self._reader, None
            reader.close()

    def _choose_topics(self) -> tuple[str, str | None]:
        topics = self.reader().topics
        topic = self.options.get("topic")
        if topic is not None:
            if topic not in topics:
                raise InputError(f"no topic {topic!r} in the bag (topics: {_listing(topics)})", self.root)
            if _msgtype(topics[topic].msgtype) != POINTCLOUD2:
                raise InputError(f"topic {topic} is {_msgtype(topics[topic].msgtype) or 'of mixed types'}, not "
                                 f"{POINTCLOUD2}", self.root)
        else:
            clouds = [name for name, info in topics.items() if _msgtype(info.msgtype) == POINTCLOUD2]
            if not clouds:
                raise InputError(f"no {POINTCLOUD2} topic in the bag (topics: {_listing(topics)})", self.root)
            if len(clouds) > 1:
                raise InputError(f"{len(clouds)} {POINTCLOUD2} topics ({', '.join(clouds)}): choose one with "
                                 f"{PREFIX}PATH?topic=NAME", self.root)
            topic = clouds[0]
        poses = self.options.get("poses")
        if poses is not None and self.tum_file is not None:
            raise InputError("bag options poses= and tum= both name a ground truth: give one")
        if poses is not None:
            if poses not in topics:
                raise InputError(f"no topic {poses!r} for the ground truth in the bag (topics: {_listing(topics)})",
                                 self.root)
            if _msgtype(topics[poses].msgtype) not in POSE_TYPES:
                raise InputError(f"ground-truth topic {poses} is {_msgtype(topics[poses].msgtype) or 'of mixed types'}"
                                 f", not one of {', '.join(POSE_TYPES)}", self.root)
        if self.tum_file is not None and not self.tum_file.is_file():
            raise InputError("TUM ground-truth file not found" if not self.tum_file.exists()
                             else "TUM ground truth is a folder, not a file", self.tum_file)
        return topic, poses

    def _connections(self, topic: str) -> list:
        return [c for c in self.reader().connections if c.topic == topic]

    # --- the index

    @functools.cached_property
    def index(self) -> dict[str, np.ndarray | list]:
        """One pass over the bag: per cloud message its receive time (``log_ns``), its rank among
        the messages received at that time (``rank``), its header stamp (``stamp_ns``, -1 when
        unreadable or not increasing), its problem (``problems``, ``None`` when it looks fine) and the
        clouds' ``frame_ids``; and the ground-truth messages' stamps (``pose_ns``) and
        ``x y z qx qy qz qw`` (``pose_rows``), in bag order. No cloud is kept."""
        reader = self.reader()
        clouds = self._connections(self.topic)
        wanted = clouds + (self._connections(self.pose_topic) if self.pose_topic else [])
        log_ns: list[int] = []
        rank: list[int] = []
        stamps: list[int] = []
        problems: list[str | None] = []
        frame_ids: list[str] = []
        pose_ns: list[int] = []
        pose_rows: list[tuple[float, ...]] = []
        count = 0
        latest = (-1, -1)  # (stamp, frame) of the latest frame with a usable stamp
        try:
            for conn, t, raw in reader.messages(connections=wanted):
                if conn.topic == self.topic:
                    count += 1
                    same = rank[-1] + 1 if log_ns and log_ns[-1] == t else 0
                    log_ns.append(int(t))
                    rank.append(same)
                    stamp, problem = self._inspect(reader, raw, conn.msgtype, frame_ids)
                    if stamp >= 0 and latest[1] >= 0 and stamp <= latest[0]:
                        problem = (f"header stamp {_seconds(stamp)} is not after frame {latest[1]}'s "
                                   f"{_seconds(latest[0])} (repeated or out of order)")
                        stamp = -1
                    if stamp >= 0:
                        latest = (stamp, len(stamps))
                    stamps.append(stamp)
                    problems.append(problem)
                else:
                    pose_ns.append(self._pose(reader, raw, conn.msgtype, len(pose_ns), pose_rows))
        except InputError:
            raise
        except Exception as exc:  # a truncated chunk, a corrupt record: the bag cannot be read through
            raise InputError(f"cannot read the bag past message {count} of {self.topic} ({_one_line(exc)})",
                             self.root) from None
        if not log_ns:
            raise InputError(f"topic {self.topic} holds no message", self.root)
        return {"log_ns": np.array(log_ns, dtype=np.int64), "rank": np.array(rank, dtype=np.int64),
                "stamp_ns": np.array(stamps, dtype=np.int64), "problems": problems, "frame_ids": sorted(set(frame_ids)),
                "pose_ns": np.array(pose_ns, dtype=np.int64), "pose_rows": np.array(pose_rows, dtype=np.float64)}

    @staticmethod
    def _inspect(reader, raw, msgtype: str, frame_ids: list[str]) -> tuple[int, str | None]:
        """``(header stamp, problem)`` of a cloud message from its header and declared layout (no decoding)."""
        try:
            msg = reader.deserialize(raw, msgtype)
        except Exception as exc:
            return -1, f"cannot deserialize the message ({_one_line(exc)})"
        if msg.header.frame_id not in frame_ids:
            frame_ids.append(msg.header.frame_id)
        stamp = _stamp_ns(msg)
        if stamp < 0:
            return -1, f"negative header stamp ({int(msg.header.stamp.sec)} s)"
        layout = cloud_layout(msg)
        return stamp, layout if isinstance(layout, str) else None

    def _pose(self, reader, raw, msgtype: str, k: int, rows: list) -> int:
        where = f"ground-truth topic {self.pose_topic} message {k}"
        try:
            msg = reader.deserialize(raw, msgtype)
        except Exception as exc:
            raise InputError(f"{where}: cannot deserialize it ({_one_line(exc)})", self.root) from None
        pose = msg
        for attr in POSE_TYPES[_msgtype(msgtype)].split("."):
            pose = getattr(pose, attr)
        p, q = pose.position, pose.orientation
        row = tuple(float(v) for v in (p.x, p.y, p.z, q.x, q.y, q.z, q.w))
        if not all(math.isfinite(v) for v in row):
            raise InputError(f"{where}: NaN or infinite value", self.root)
        rows.append(row)
        return _stamp_ns(msg)

    # --- frames and times

    @property
    def stamps_ns(self) -> np.ndarray:
        """Header stamp of each frame in nanoseconds (-1 where unreadable or not increasing)."""
        return self.index["stamp_ns"]

    @property
    def frame_problems(self) -> dict[int, str]:
        """Why each bad frame is bad (frames that look fine are not in it)."""
        return {i: p for i, p in enumerate(self.index["problems"]) if p is not None}

    @property
    def cloud_frame_ids(self) -> list[str]:
        """The ``header.frame_id`` values of the clouds (the frame the ground truth must be the pose of)."""
        return self.index["frame_ids"]

    def __len__(self) -> int:
        """The number of cloud messages (frames 0..N-1)."""
        return len(self.index["log_ns"])

    @functools.cached_property
    def times(self) -> np.ndarray:
        """Header stamps in seconds (float64; NaN where a frame has none), indexed by frame."""
        ns = self.stamps_ns
        return np.where(ns >= 0, ns / 1e9, np.nan)

    @property
    def has_poses(self) -> bool:
        """True when a ground truth is named (``poses=`` or ``tum=``)."""
        return self.pose_topic is not None or self.tum_file is not None

    @functools.cached_property
    def all_scan_frames(self) -> np.ndarray:
        """Every frame 0..N-1 (one per cloud message)."""
        return np.arange(len(self), dtype=np.int64)

    @functools.cached_property
    def scan_frames(self) -> np.ndarray:
        """The frames to run: every message, or with ground truth those with a pose (others are gaps)."""
        if not self.has_poses:
            return self.all_scan_frames
        return self.ground_truth.frames

    @property
    def unposed_scan_frames(self) -> np.ndarray:
        """Frames left out for want of a ground-truth pose within ``max_time_diff``."""
        return np.setdiff1d(self.all_scan_frames, self.scan_frames)

    def timed_frames(self) -> tuple[np.ndarray, np.ndarray]:
        """``(frames, times)`` of the scans run that have a time: what a TUM estimate is matched to."""
        frames = self.scan_frames[np.isfinite(self.times[self.scan_frames])]
        return frames, self.times[frames]

    def line_frames(self, lines: int) -> np.ndarray:
        """Frames of a per-line file: the scans run, in order, when it has one line per scan run, else 0..lines-1."""
        if lines == len(self.scan_frames):
            return self.scan_frames
        return np.arange(lines, dtype=np.int64)

    def scan_file(self, frame: int) -> Path:
        """The file the scan is in (the bag, for every frame)."""
        return self.bag_file

    def where(self, frame: int) -> str:
        """``frame 5 (/points, stamp 1700000000.500000000 s)``: a frame as errors name it."""
        ns = int(self.stamps_ns[frame])
        return f"frame {frame} ({self.topic}" + (f", stamp {_seconds(ns)})" if ns >= 0 else ")")

    def scan(self, frame: int, mmap: bool = False) -> np.ndarray:
        """Scan of ``frame`` as (N, 4) float32 ``x y z reflectance`` (the cloud's frame), read from the bag now.

        A malformed message is an :class:`InputError` naming the bag, the frame and the reason.
        """
        frame = int(frame)
        if not 0 <= frame < len(self):
            raise InputError(f"no frame {frame}: {self.topic} has {len(self)} messages", self.root)
        problem = self.index["problems"][frame]
        if problem is not None:
            raise InputError(f"{self.where(frame)}: {problem}", self.root)
        reader = self.reader()
        t, rank = int(self.index["log_ns"][frame]), int(self.index["rank"][frame])
        try:
            found = [(conn, raw) for conn, _, raw in reader.messages(self._connections(self.topic), start=t, stop=t + 1)]
            conn, raw = found[rank]
            msg = reader.deserialize(raw, conn.msgtype)
        except Exception as exc:
            raise InputError(f"{self.where(frame)}: cannot read the message again ({_one_line(exc)})", self.root) from None
        try:
            return decode_cloud(msg)
        except ValueError as exc:
            raise InputError(f"{self.where(frame)}: {exc}", self.root) from None

    # --- ground truth

    @functools.cached_property
    def Tr(self) -> np.ndarray:
        """Scanner → pose frame: the identity (the ground truth is the LiDAR's pose)."""
        return np.eye(4)

    def _timed_poses(self, ref_ns: int) -> tuple[np.ndarray, np.ndarray, object]:
        """``(seconds after ref_ns, poses, where)`` of the ground truth, sorted by time, no time repeated."""
        if self.tum_file is not None:
            traj = tum.read_tum(self.tum_file)
            return traj.times - ref_ns / 1e9, traj.poses, self.tum_file
        ns, rows = self.index["pose_ns"], self.index["pose_rows"]
        where = f"{self.root}: ground-truth topic {self.pose_topic}"
        if not len(ns):
            raise InputError(f"ground-truth topic {self.pose_topic} holds no message", self.root)
        norm = np.linalg.norm(rows[:, 3:7], axis=1)
        bad = np.abs(norm - 1.0) > tum.QUATERNION_TOLERANCE
        if bad.any():
            k = int(np.argmax(bad))
            raise InputError(f"ground-truth topic {self.pose_topic} message {k}: orientation is not a unit quaternion "
                             f"(norm {norm[k]:.6g})", self.root)
        order = np.argsort(ns, kind="stable")
        ns, rows = ns[order], rows[order]
        same = np.flatnonzero(np.diff(ns) == 0)
        conflict = same[(rows[same + 1] != rows[same]).any(axis=1)]
        if len(conflict):
            k = int(conflict[0])
            raise InputError(f"ground-truth topic {self.pose_topic}: two different poses stamped {_seconds(int(ns[k]))}",
                             self.root)
        keep = np.ones(len(ns), dtype=bool)
        keep[same + 1] = False
        ns, rows = ns[keep], rows[keep]
        poses = tum.to_poses(rows[:, :3], rows[:, 3:7] / np.linalg.norm(rows[:, 3:7], axis=1, keepdims=True))
        return (ns - ref_ns) / 1e9, poses, where

    @functools.cached_property
    def ground_truth(self) -> Trajectory:
        """LiDAR poses of the frames that have one (the module docstring's rule), sparse where frames lack one."""
        if not self.has_poses:
            raise InputError(f"sequence {self.id} has no ground truth (name one with {PREFIX}PATH?poses=TOPIC or "
                             "?tum=FILE)", self.root)
        frames = np.flatnonzero(self.stamps_ns >= 0)
        ref = int(self.stamps_ns[frames[0]]) if len(frames) else 0
        pose_t, poses, where = self._timed_poses(ref)  # seconds after the first scan: differences kept to the ns
        scan_t = (self.stamps_ns[frames] - ref) / 1e9
        found, matched = interpolate_poses(pose_t, poses, scan_t, self.max_time_diff)
        if not found.any():
            span = f"{(ref / 1e9 + scan_t[0]):.3f}..{(ref / 1e9 + scan_t[-1]):.3f} s" if len(frames) else "none"
            raise InputError(f"no scan has a ground-truth pose within max_time_diff {self.max_time_diff:g} s (scans "
                             f"{span}, poses {ref / 1e9 + pose_t[0]:.3f}..{ref / 1e9 + pose_t[-1]:.3f} s): another "
                             "clock, or a larger max_time_diff?", where)
        return Trajectory(matched, frames[found])


def interpolate_poses(pose_times: np.ndarray, poses: np.ndarray, times: np.ndarray,
                      max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """``(found, poses at times[found])``: for each of the increasing ``times`` (seconds), the pose of
    sorted ``pose_times`` within :data:`SAME_TIME` as is, else the interpolation of the two poses
    around it (position linearly, rotation by slerp) when each is at most ``max_diff`` away."""
    from scipy.spatial.transform import Rotation

    pose_times = np.asarray(pose_times, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    n = len(pose_times)
    after = np.searchsorted(pose_times, times, side="left")  # first pose at or after t
    a = np.clip(after - 1, 0, n - 1)
    b = np.clip(after, 0, n - 1)
    same = np.full(len(times), -1, dtype=np.int64)
    same = np.where(np.abs(pose_times[b] - times) <= SAME_TIME, b, same)
    same = np.where((same < 0) & (np.abs(pose_times[a] - times) <= SAME_TIME), a, same)
    limit = max_diff + 1e-9  # to the nanosecond: 0.4 − 0.3 is 0.10000000000000003 in float64
    around = (same < 0) & (after > 0) & (after < n) & (times - pose_times[a] <= limit) & (pose_times[b] - times <= limit)
    found = (same >= 0) | around
    out = np.empty((len(times), 4, 4))
    out[same >= 0] = poses[same[same >= 0]]
    if around.any():
        ia, ib = a[around], b[around]
        s = (times[around] - pose_times[ia]) / (pose_times[ib] - pose_times[ia])
        Ra = Rotation.from_matrix(poses[ia, :3, :3])
        step = (Ra.inv() * Rotation.from_matrix(poses[ib, :3, :3])).as_rotvec()
        mid = np.tile(np.eye(4), (len(s), 1, 1))
        mid[:, :3, :3] = (Ra * Rotation.from_rotvec(step * s[:, None])).as_matrix()
        mid[:, :3, 3] = poses[ia, :3, 3] + s[:, None] * (poses[ib, :3, 3] - poses[ia, :3, 3])
        out[around] = mid
    return found, out[found]


def _positive(value: object, name: str) -> float:
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(f"bag option {name}={value!r}: not a number") from None
    if not math.isfinite(number) or number <= 0:
        raise InputError(f"bag option {name}={value!r}: must be a positive number of seconds")
    return number


# --- the dataset ----------------------------------------------------------------------------


class BagDataset:
    """``bag:PATH[?…]``: one bag, one sequence (see the module docstring)."""

    def __init__(self, spec: str | os.PathLike):
        self.spec = os.fspath(spec)
        self.path, self.options = parse_spec(spec)
        if not self.path.exists():
            raise InputError("bag not found", self.path)
        if self.path.is_dir():
            if not (self.path / "metadata.yaml").is_file():
                raise InputError("a folder without metadata.yaml: not a ROS 2 bag (give the .bag, .mcap or .db3 "
                                 "file, or the ROS 2 bag folder)", self.path)
        elif self.path.suffix not in (".bag", ".mcap", ".db3"):
            raise InputError(f"not a bag ({self.path.suffix or 'no suffix'}): give a ROS 1 .bag, an .mcap or .db3 "
                             "file, or a ROS 2 bag folder", self.path)
        if "id" in self.options and not _ID.fullmatch(self.options["id"]):
            raise InputError(f"bag option id={self.options['id']!r}: 1 to 4 digits (sequence ids name result files "
                             "and are read back as numbers, e.g. 00)")
        self.seq = BagSequence(self.path, self.options)

    def __repr__(self) -> str:
        return f"BagDataset({self.spec!r})"

    def sequence_ids(self) -> list[str]:
        return [self.seq.id]

    def sequence(self, sequence_id: str | int) -> BagSequence:
        if str(sequence_id) != self.seq.id:
            raise InputError(f"sequence {sequence_id} not found: the bag is one sequence, {self.seq.id} (its id "
                             "can be set with ?id=NAME)", self.path)
        return self.seq

    def __getitem__(self, sequence_id: str | int) -> BagSequence:
        return self.sequence(sequence_id)

    def select(self, specs: list[str] | str | None) -> list[str]:
        """The bag's one sequence; each of ``specs`` (if any) must name it."""
        for spec in [specs] if isinstance(specs, str) else list(specs or []):
            for part in str(spec).replace(",", " ").split():
                self.sequence(part)
        return self.sequence_ids()
