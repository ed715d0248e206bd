"""The runner never registers scans that are not neighbours (sparse scan folders)."""

import numpy as np
from conftest import KITTI

from kittiodom.dataset import KittiOdometry
from kittiodom.estimators.base import Estimator, Registration
from kittiodom.estimators.runner import run_sequence
from kittiodom.transforms import from_rt


class _Recorder(Estimator):
    name = "recorder"

    def __init__(self):
        super().__init__()
        self.pairs = []

    def preprocess(self, points):
        return self.current_frame  # the base sets it while preprocessing a frame of a sequence

    def register(self, source, target, init=None):
        self.pairs.append((source, target))
        return Registration(from_rt(np.eye(3), [-1.0, 0.0, 0.0]))  # 1 m forward per frame


def test_sparse_scans_are_registered_only_within_runs_of_neighbours():
    seq = KittiOdometry(KITTI)["00"]
    est = _Recorder()
    result = run_sequence(est, seq, show_progress=False)
    assert est.pairs == [(94, 95), (198, 199)]
    assert result.gaps == [{"after": 95, "frame": 198}]
    assert result.failures == []
    assert list(result.trajectory.frames) == [94, 95, 198, 199]
    # across the gap the last motion is repeated once per skipped frame: 1 + 103 + 1 metres forward
    Q_last = np.linalg.inv(seq.Tr) @ result.trajectory.poses[-1] @ seq.Tr
    np.testing.assert_allclose(Q_last[:3, 3], [105.0, 0.0, 0.0], atol=1e-6)
