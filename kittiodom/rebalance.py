"""Rebalancing of training pairs by repetition (the paper's Section 3; ``docs/prepare.md``).

For each label the rotation norm ``x_r`` (norm of the xyz Euler vector, radians) and the
translation norm ``x_t`` (metres) are compared with their mean ``μ`` and standard deviation ``σ``
over the training pairs. The paper's copy count is ``N_x = ceil(2^(d/(a·σ)) / D)``; its printed
selection rule (``x < |μ − aσ|``) cannot be meant literally, so the rule is a choice:

- ``two-sided`` (default): a pair is selected when ``d = |x − μ| > a·σ`` — unusually large *or*
  small motions (turns; stops and fast driving) — and gets ``N_x`` extra copies computed from d;
- ``upper``: selected when ``d = x − μ > a·σ`` (only large motions);
- ``printed``: the printed rule literally, ``x < |μ − a·σ|``, copies from ``d = x − μ``.

A pair selected by both rules gets one more copy. Separately, identity pairs (a frame with itself,
``T = I``) are added for a random ``identity_probability`` share of the pairs (seeded).
Repetition is stored as a count per pair (``repeats = 1 + N_r + N_t + both``), never as copies.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kittiodom.config import configuration
from kittiodom.errors import InputError
from kittiodom.transforms import to_vector, translation_norm

RULES = ("two-sided", "upper", "printed")

MAX_MEAN_REPEATS = 100
"""Most uses of a pair per epoch, on average, that a rebalancing may give (the paper's a = 0.75 gives
2.2 on KITTI 00–08, a = 0.3 96; a = 0.2 would give 9245, and smaller values overflow)."""
PAPER_COUNTS = {"rotation": 10000, "translation": 6000, "both": 2000, "identity": 2000}
"""Copies the paper reports adding on sequences 00–08 (approximate figures)."""


@configuration
class RebalanceConfig:
    """Rebalancing options; defaults give counts of the paper's order on KITTI 00–08."""

    a: float = 0.75
    """Ratio ``a``: selection threshold and copy scale in units of σ."""
    D: float = 4.0
    """Divisor ``D`` of the copy count (the paper's value)."""
    identity_probability: float = 0.1
    """Share of pairs for which an identity pair is added (the paper: about 10%)."""
    rule: str = "two-sided"

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise InputError(f"unknown rebalancing rule {self.rule!r} (expected one of {', '.join(RULES)})")
        if self.a <= 0 or self.D <= 0:
            raise InputError("rebalancing a and D must be positive")
        if not 0.0 <= self.identity_probability <= 1.0:
            raise InputError("identity probability must be within [0, 1]")


@dataclass
class Rebalancing:
    """Per-pair result of :func:`rebalance` (arrays of the input's length)."""

    rotation_copies: np.ndarray
    translation_copies: np.ndarray
    both: np.ndarray
    identity: np.ndarray
    """True where an identity pair (source frame with itself) is added."""
    rotation_stats: tuple[float, float]
    translation_stats: tuple[float, float]

    @property
    def repeats(self) -> np.ndarray:
        """Uses per epoch of each pair: ``1 + N_r + N_t + both`` (int64, ≥ 1)."""
        return 1 + self.rotation_copies.astype(np.int64) + self.translation_copies + self.both.astype(np.int64)

    def counts(self) -> dict[str, int]:
        """Added samples per rule, the manifest's ``augmentation`` entry."""
        return {
            "rotation": int(self.rotation_copies.sum()),
            "translation": int(self.translation_copies.sum()),
            "both": int(self.both.sum()),
            "identity": int(self.identity.sum()),
        }

    def pair_counts(self) -> dict[str, int]:
        """Pairs selected per rule (each may get several copies)."""
        return {
            "rotation": int((self.rotation_copies > 0).sum()),
            "translation": int((self.translation_copies > 0).sum()),
            "both": int(self.both.sum()),
            "identity": int(self.identity.sum()),
        }


def motion_norms(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation norms (radians, norm of the xyz Euler vector) and translation norms (metres) of (P, 4, 4)."""
    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    return np.linalg.norm(to_vector(T)[:, :3], axis=1), translation_norm(T)


def copies(x: np.ndarray, mean: float, std: float, a: float, D: float, rule: str = "two-sided") -> np.ndarray:
    """Extra copies per value: ``ceil(2^(d/(a·σ)) / D)`` where the rule selects it, else 0."""
    x = np.asarray(x, dtype=np.float64)
    scale = a * std
    if scale <= 0:
        return np.zeros(len(x), dtype=np.int64)
    if rule == "two-sided":
        d = np.abs(x - mean)
        selected = d > scale
    elif rule == "upper":
        d = x - mean
        selected = d > scale
    elif rule == "printed":
        d = x - mean
        selected = x < abs(mean - scale)
    else:
        raise InputError(f"unknown rebalancing rule {rule!r}")
    n = np.ceil(np.exp2(np.minimum(d, 60 * scale) / scale) / D)
    return np.where(selected, np.maximum(n, 1), 0).astype(np.int64)


def rebalance(
    T: np.ndarray,
    config: RebalanceConfig | None = None,
    seed: int = 0,
    stats: tuple[tuple[float, float], tuple[float, float]] | None = None,
) -> Rebalancing:
    """Copy counts and identity selection for labels ``T`` (P, 4, 4), velodyne frame.

    ``stats`` gives ``((μ_r, σ_r), (μ_t, σ_t))``; by default they are computed over ``T``
    (population standard deviation). The identity draw uses ``seed``.
    """
    config = config or RebalanceConfig()
    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    rot, trans = motion_norms(T) if len(T) else (np.zeros(0), np.zeros(0))
    if stats is None:
        stats = (
            (float(rot.mean()), float(rot.std())) if len(T) else (0.0, 0.0),
            (float(trans.mean()), float(trans.std())) if len(T) else (0.0, 0.0),
        )
    (mr, sr), (mt, st) = stats
    nr = copies(rot, mr, sr, config.a, config.D, config.rule)
    nt = copies(trans, mt, st, config.a, config.D, config.rule)
    uses = len(T) + float(nr.astype(np.float64).sum()) + float(nt.astype(np.float64).sum())
    if len(T) and uses > MAX_MEAN_REPEATS * len(T):
        raise InputError(f"rebalancing with a={config.a:g}, D={config.D:g} would use each pair {uses / len(T):.3g} "
                         f"times an epoch on average (at most {MAX_MEAN_REPEATS}): raise --a or --D")
    rng = np.random.default_rng([int(seed), 0x1D])
    identity = rng.random(len(T)) < config.identity_probability
    return Rebalancing(nr, nt, (nr > 0) & (nt > 0), identity, (mr, sr), (mt, st))
