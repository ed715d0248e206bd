"""Step 3 of ``prepare``: label the consecutive pairs of kept frames and rebalance them (:func:`label_pairs`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kittiodom.prepare.plan import SequencePlan
from kittiodom.rebalance import PAPER_COUNTS, RebalanceConfig, Rebalancing, rebalance


@dataclass
class Pairs:
    """Consecutive pairs ``(f, f+1)`` of kept frames, in sequence order (P rows)."""

    sequence: list[str]
    source: np.ndarray
    """(P,) int64 source frame indices; the target is ``source + 1``."""
    T: np.ndarray
    """(P, 4, 4) float64 velodyne labels ``T_{f,f+1}``; NaN without ground truth."""
    labelled: np.ndarray
    """(P,) bool."""

    @property
    def target(self) -> np.ndarray:
        return self.source + 1


def consecutive_pairs(plans: list[SequencePlan], kept: dict[str, list[int]]) -> Pairs:
    """Pairs ``(f, f+1)`` whose frames are both kept; labels are rows of each plan's ``frame_to_frame``."""
    seqs: list[str] = []
    src, T, labelled = [], [], []
    for plan in plans:
        frames = np.asarray(kept.get(plan.id, []), dtype=np.int64)
        first = frames[np.isin(frames + 1, frames)]
        seqs += [plan.id] * len(first)
        src.append(first)
        if plan.has_poses:
            # kept frames are posed and the posed frames strictly increase, so f + 1 is the next row
            T.append(plan.labels[np.searchsorted(plan.posed_frames, first)])
        else:
            T.append(np.full((len(first), 4, 4), np.nan))
        labelled.append(np.full(len(first), plan.has_poses))
    return Pairs(seqs, _concat(src, 0, np.int64), _concat(T, (0, 4, 4), np.float64), _concat(labelled, 0, bool))


def _concat(parts: list[np.ndarray], empty_shape, dtype) -> np.ndarray:
    return np.concatenate(parts).astype(dtype) if parts else np.zeros(empty_shape, dtype)


def _label_stats(vectors: np.ndarray, rows: np.ndarray, seqs: list[str]) -> dict:
    """Mean and population std of the 6-vectors of ``rows`` (identity statistics when there are none)."""
    if not rows.any():
        return {"mean": [0.0] * 6, "std": [1.0] * 6, "pairs": 0, "sequences": []}
    return {
        "mean": vectors[rows].mean(axis=0).tolist(),
        "std": vectors[rows].std(axis=0).tolist(),
        "pairs": int(rows.sum()),
        "sequences": sorted({s for s, r in zip(seqs, rows, strict=True) if r}),
    }


@dataclass
class LabelledPairs:
    """The consecutive pairs with their label vectors, statistics and rebalancing (P rows each)."""

    pairs: Pairs
    vectors: np.ndarray
    """(P, 6) float64 ``[alpha, beta, gamma, tx, ty, tz]`` of ``pairs.T``; NaN without a label."""
    label_stats: dict
    """Mean and std of the training pairs' vectors (all labelled pairs when none is a training one)."""
    rebalanced: dict[str, np.ndarray]
    """(P,) columns ``identity_of`` (bool: the pair gets an identity pair), ``both``,
    ``rotation_copies``, ``translation_copies``, ``repeats`` (1 without rebalancing)."""
    rebalancing: Rebalancing | None

    @property
    def identity_pairs(self) -> int:
        return int(self.rebalanced["identity_of"].sum())


def label_pairs(pairs: Pairs, train: set[str], config: RebalanceConfig, augment: bool, seed: int) -> LabelledPairs:
    """Label vectors and statistics of ``pairs``; with ``augment``, the rebalancing of the labelled
    pairs of the ``train`` sequences (seeded by ``seed``)."""
    from kittiodom.transforms import to_vector

    n = len(pairs.T)
    vectors = np.full((n, 6), np.nan)
    if pairs.labelled.any():
        vectors[pairs.labelled] = to_vector(pairs.T[pairs.labelled])
    is_train = np.array([s in train for s in pairs.sequence], bool) & pairs.labelled
    stats = _label_stats(vectors, is_train if is_train.any() else pairs.labelled, pairs.sequence)
    columns = {"identity_of": np.zeros(n, bool), "both": np.zeros(n, bool), "rotation_copies": np.zeros(n, np.int64),
               "translation_copies": np.zeros(n, np.int64), "repeats": np.ones(n, np.int64)}
    reb = None
    if augment and is_train.any():
        reb = rebalance(pairs.T[is_train], config, seed=seed)
        for name, values in (("identity_of", reb.identity), ("both", reb.both), ("rotation_copies", reb.rotation_copies),
                             ("translation_copies", reb.translation_copies), ("repeats", reb.repeats)):
            columns[name][is_train] = values
    return LabelledPairs(pairs, vectors, stats, columns, reb)


def rebalancing_record(labelled: LabelledPairs, config: RebalanceConfig, augment: bool, train: set[str]) -> dict:
    """The manifest's ``rebalancing``, ``augmentation``, ``augmentation_pairs`` and ``paper_augmentation``."""
    reb = labelled.rebalancing
    zero = {"rotation": 0, "translation": 0, "both": 0, "identity": 0}
    return {
        "rebalancing": {
            "enabled": augment,
            "rule": config.rule,
            "a": config.a,
            "D": config.D,
            "identity_probability": config.identity_probability,
            "train_sequences": sorted(train),
            "rotation": {"mean": reb.rotation_stats[0], "std": reb.rotation_stats[1]} if reb else None,
            "translation": {"mean": reb.translation_stats[0], "std": reb.translation_stats[1]} if reb else None,
        },
        "augmentation": reb.counts() if reb else dict(zero),
        "augmentation_pairs": reb.pair_counts() if reb else dict(zero),
        "paper_augmentation": PAPER_COUNTS,
    }
