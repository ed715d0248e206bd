"""Official KITTI odometry extrinsics ``Tr`` (velodyne → camera-0), per sequence group."""

from __future__ import annotations

import numpy as np


def _tr(values: list[float]) -> np.ndarray:
    M = np.eye(4)
    M[:3, :] = np.array(values).reshape(3, 4)
    return M


TR_00_02 = _tr(
    [
        4.276802385584e-04,
        -9.999672484946e-01,
        -8.084491683471e-03,
        -1.198459927713e-02,
        -7.210626507497e-03,
        8.081198471645e-03,
        -9.999413164504e-01,
        -5.403984729748e-02,
        9.999738645903e-01,
        4.859485810390e-04,
        -7.206933692422e-03,
        -2.921968648686e-01,
    ]
)
TR_03 = _tr(
    [
        2.347736981471e-04,
        -9.999441545438e-01,
        -1.056347781105e-02,
        -2.796816941295e-03,
        1.044940741659e-02,
        1.056535364138e-02,
        -9.998895741176e-01,
        -7.510879138296e-02,
        9.999453885620e-01,
        1.243653783865e-04,
        1.045130299567e-02,
        -2.721327964059e-01,
    ]
)
TR_04_10 = _tr(
    [
        -1.857739385241e-03,
        -9.999659513510e-01,
        -8.039975204516e-03,
        -4.784029760483e-03,
        -6.481465826011e-03,
        8.051860151134e-03,
        -9.999466081774e-01,
        -7.337429464231e-02,
        9.999773098287e-01,
        -1.805528627661e-03,
        -6.496203536139e-03,
        -3.339968064433e-01,
    ]
)

DEFAULT_TR = TR_00_02
"""The extrinsic of sequences 00–02, the default for simulated sequences."""


def official_tr(sequence: str | int) -> np.ndarray:
    """The official ``Tr`` of KITTI odometry sequence 00–10."""
    n = int(sequence)
    if 0 <= n <= 2:
        return TR_00_02.copy()
    if n == 3:
        return TR_03.copy()
    if 4 <= n <= 10:
        return TR_04_10.copy()
    raise KeyError(f"no official Tr known for sequence {sequence}")
