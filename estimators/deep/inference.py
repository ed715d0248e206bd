"""What the deep estimators and the trainer share: the device, moving clouds, a chain's estimate.

A *chain* is the best networks of iterations 1..K of a run with their label codecs
(:func:`kittiodom.estimators.deep.checkpoint.load_chain`); :func:`predict` composes their
estimates. Nothing here trains: the estimators import this module, never the trainer.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from kittiodom.errors import InputError, KittiodomError
from kittiodom.estimators.deep.loss import LabelCodec
from kittiodom.estimators.deep.model import OdometryNet

Chain = list[tuple[OdometryNet, LabelCodec]]
"""The networks of iterations 1..K, in order, each with its label codec."""


def resolve_device(name: str, option: str = "--device ") -> torch.device:
    """``cpu`` or ``cuda[:N]``; :class:`KittiodomError` when CUDA is asked for but unavailable.

    ``option`` is how the user gave the device, for the message: ``--device `` (train) or
    ``--param device=`` (an estimator's parameter).
    """
    if name == "cpu":
        return torch.device("cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise KittiodomError(
                f"{option}{name}: CUDA is not available (torch {torch.__version__}, "
                f"built with CUDA {torch.version.cuda or 'none'}); use {option}cpu"
            )
        return torch.device(name)
    raise InputError(f"unknown device {name!r} (cpu or cuda)")


def move_points(P: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply transforms (B, 4, 4) to clouds (B, N, 3): ``x' = R x + t``."""
    P = P.to(points.dtype)
    return points @ P[:, :3, :3].transpose(1, 2) + P[:, :3, 3].unsqueeze(1)


def batch_clouds(batch: dict, device: torch.device, prior: np.ndarray | None = None) -> list[torch.Tensor]:
    """A :class:`~kittiodom.estimators.deep.torch_pairs.TorchPairs` batch's four clouds on ``device``, the
    sources moved by ``prior`` (B, 4, 4) when given."""
    clouds = [batch[k].to(device, non_blocking=True) for k in
              ("source_nonground", "source_ground", "target_nonground", "target_ground")]
    if prior is not None:
        P = torch.from_numpy(prior).to(device)
        clouds[0], clouds[1] = move_points(P, clouds[0]), move_points(P, clouds[1])
    return clouds


@torch.no_grad()
def predict(chain: Chain, clouds: Sequence[torch.Tensor], prior: np.ndarray | None = None) -> np.ndarray:
    """Compose the chain's estimates for one batch: ``T̂_K ⋯ T̂_1 · prior`` (B, 4, 4) float64.

    ``clouds`` are (source non-ground, source ground, target non-ground, target ground) on the
    chain's device; each network sees the source moved by the product so far.
    """
    B = clouds[0].shape[0]
    P = np.broadcast_to(np.eye(4), (B, 4, 4)).copy() if prior is None else np.asarray(prior, dtype=np.float64)
    for net, codec in chain:
        device = clouds[0].device
        Pt = torch.from_numpy(P).to(device)
        rot, trans = net(move_points(Pt, clouds[0]), move_points(Pt, clouds[1]), clouds[2], clouds[3])
        P = codec.decode(rot.float().cpu().numpy(), trans.float().cpu().numpy()) @ P
    return P
