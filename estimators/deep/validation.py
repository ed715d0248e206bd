"""The figures a training epoch's validation reports besides RTE / RRE: yaw error and drift.

Labels and estimates are velodyne-frame transforms ``T_{i,i+1}`` (B, 4, 4) of the validation
shards' pairs, in the pairs' order.
"""

from __future__ import annotations

import numpy as np

from kittiodom.eval.drift import segment_errors
from kittiodom.labels import integrate
from kittiodom.transforms import to_vector


def yaw_errors(T_gt: np.ndarray, T_est: np.ndarray) -> np.ndarray:
    """Absolute yaw errors (°): the difference of the rotations about the velodyne z axis (up;
    ``gamma`` of :func:`~kittiodom.transforms.to_vector`), wrapped to ±180°."""
    d = to_vector(T_est)[:, 2] - to_vector(T_gt)[:, 2]
    return np.abs(np.degrees(np.angle(np.exp(1j * d))))


def drift(pairs: dict[str, np.ndarray], T_gt: np.ndarray, T_est: np.ndarray) -> tuple[float, int]:
    """``(t_rel %, segments)``: the devkit's translational drift over the validation pairs.

    Each run of consecutive pairs (one sequence, frame ``i → i+1`` after ``i−1 → i``) is chained
    into a trajectory (:func:`~kittiodom.labels.integrate`) for the truth and for the estimates,
    and scored by the devkit's segments (100–800 m; velodyne frame, which differs from the
    camera frame's figure only by the calibration's lever arm). ``pairs``: the shards'
    ``pair_table`` (``sequence``, ``source_frame``, ``target_frame``). NaN with no segment (a
    validation set without 100 m of consecutive pairs).
    """
    seq = np.asarray(pairs["sequence"]).astype(str)
    src = np.asarray(pairs["source_frame"], np.int64)
    tgt = np.asarray(pairs["target_frame"], np.int64)
    chained = (tgt == src + 1)
    breaks = np.ones(len(seq), bool)
    breaks[1:] = (seq[1:] != seq[:-1]) | (src[1:] != tgt[:-1]) | ~chained[:-1]
    starts = np.flatnonzero(breaks)
    errors: list[np.ndarray] = []
    for a, b in zip(starts, [*starts[1:], len(seq)], strict=True):
        if not chained[a:b].all():
            continue
        segments = segment_errors(integrate(T_gt[a:b]), integrate(T_est[a:b]))
        errors.append(segments.t_err)
    t_err = np.concatenate(errors) if errors else np.empty(0)
    return (float(t_err.mean() * 100.0) if len(t_err) else float("nan")), len(t_err)
