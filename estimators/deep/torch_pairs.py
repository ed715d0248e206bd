"""PyTorch ``Dataset`` over prepared shards (torch is imported when this module is).

Import it only where torch is wanted: ``from kittiodom.estimators.deep.torch_pairs import TorchPairs``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from kittiodom.shards import ShardDataset


class TorchPairs(Dataset):
    """Pairs of a :class:`~kittiodom.shards.ShardDataset` as dicts of tensors.

    With ``expand_repeats`` an epoch visits pair ``i`` ``ds.repeats[i]`` times (the rebalancing);
    otherwise once. Items: ``source_nonground``, ``source_ground``, ``target_nonground``,
    ``target_ground`` (n, 3) float32, ``T`` (4, 4) float32 (velodyne ``T_{i,i+1}``), ``vector`` (6,)
    float32, ``has_label`` bool, ``index`` int (the pair index in ``ds``).
    """

    def __init__(self, ds: ShardDataset | str, expand_repeats: bool = True):
        self.ds = ds if isinstance(ds, ShardDataset) else ShardDataset(ds)
        self.expand_repeats = expand_repeats
        self._order = self.ds.epoch_indices() if expand_repeats else np.arange(len(self.ds))

    def __len__(self) -> int:
        return len(self._order)

    def __getitem__(self, k: int) -> dict:
        i = int(self._order[k])
        p = self.ds.pair(i)
        return {
            "source_nonground": torch.from_numpy(p.source_nonground),
            "source_ground": torch.from_numpy(p.source_ground),
            "target_nonground": torch.from_numpy(p.target_nonground),
            "target_ground": torch.from_numpy(p.target_ground),
            "T": torch.from_numpy(p.T.astype(np.float32)),
            "vector": torch.from_numpy(p.vector.astype(np.float32)),
            "has_label": p.has_label,
            "index": i,
        }
