"""A ``train-temporal`` folder as inference reads it: its file names, and its best network.

The folder's layout is in :mod:`kittiodom.estimators.deep.temporal.train`, which writes it;
``deep-temporal:DIR`` loads it with :func:`load_temporal` without importing the trainer.
"""

from __future__ import annotations

from pathlib import Path

import torch

from kittiodom.errors import InputError
from kittiodom.estimators.deep import checkpoint as ckpt
from kittiodom.estimators.deep.runfolder import TEMPORAL_SUMMARY
from kittiodom.estimators.deep.temporal import features as tf
from kittiodom.estimators.deep.temporal.config import TemporalConfig
from kittiodom.estimators.deep.temporal.model import TemporalNet

FORMAT = "kittiodom-deep-temporal/1"
"""The checkpoint format of a temporal model."""
SUMMARY = TEMPORAL_SUMMARY
"""The summary of a ``train-temporal`` folder."""


def load_temporal(folder: str | Path, device: torch.device | str = "cpu") -> tuple[TemporalNet, tf.Base, dict]:
    """The best temporal network of a finished ``train-temporal`` folder (eval mode), its base, and the payload."""
    folder = Path(folder)
    if not (folder / SUMMARY).is_file():
        raise InputError("not a kittiodom train-temporal folder (no temporal.json)", folder)
    payload = ckpt.load(folder / "best.pt", device, fmt=FORMAT)
    base = tf.base_from_payload(payload["base"], device, payload.get("base_source", ""), folder / "best.pt")
    config = TemporalConfig.from_dict(payload["config"])
    net = TemporalNet(config, base.config, base.codec.rotation_outputs)
    net.load_state_dict(payload["model"])
    return net.to(device).eval(), base, payload
