"""kittiodom: a KITTI LiDAR odometry toolkit.

Dataset I/O, frame-to-frame labels, sampling into HDF5 shards, pluggable estimators and
devkit-exact evaluation. Frames and label definitions follow ``docs/conventions.md``.
"""

__version__ = "0.1.0"
