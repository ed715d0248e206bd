"""``deep-temporal``: the temporal model as an online estimator (``--estimator deep-temporal:DIR``).

A sequence pipeline (``pairwise = False``): each new scan is sampled as the base was trained
(crop, Patchwork++ ground split, FPS with the per-frame seed of ``kittiodom prepare``), encoded
once by the frozen base, and paired with the previous scan; the pair's features join a window of
the last ``window − 1`` pairs, and the temporal network predicts the newest pair ``T_{i−1,i}``
from it. Only frames up to ``i`` reach the estimate of ``T_{i−1,i}``. At a sequence's start the
window is padded on the left with its first pair, as in training.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from pathlib import Path

import numpy as np

from kittiodom.config import MAX_THREADS
from kittiodom.errors import InputError
from kittiodom.estimators.base import Estimator, Field, Frame, Registration, configuration
from kittiodom.estimators.deep.config import DEVICE_PATTERN
from kittiodom.validate import MAX_SEED


@configuration
class DeepTemporalConfig:
    """Parameters of the ``deep-temporal`` estimator."""

    checkpoint: str = ""
    """Output folder of ``kittiodom train-temporal`` (``TEMPORAL_DIR``)."""
    device: str = Field("cpu", pattern=DEVICE_PATTERN)
    """``cpu``, ``cuda`` or ``cuda:N``."""
    seed: int = Field(0, ge=0, le=MAX_SEED)
    """Seed of the farthest-point-sampling start points when sampling raw scans."""
    threads: int = Field(0, ge=0, le=MAX_THREADS)
    """CPU threads for torch (0: torch's default)."""


class DeepTemporalEstimator(Estimator):
    """The paper's temporal model (LSTM over the frozen registration model's features)."""

    name = "deep-temporal"
    description = ("temporal model of the paper (bidirectional LSTM over a window of the frozen deep model's features); "
                   "use deep-temporal:TEMPORAL_DIR")
    Config = DeepTemporalConfig
    spec_param = "checkpoint"
    pairwise = False

    def __init__(self, config: DeepTemporalConfig | None = None):
        super().__init__(config)
        c = self.config
        if not c.checkpoint:
            raise InputError(f"estimator {self.name!r} needs a folder: --estimator {self.name}:TEMPORAL_DIR "
                             "(kittiodom train-temporal --out)")
        folder = Path(c.checkpoint)
        if not folder.is_dir():
            raise InputError("temporal model folder not found", folder)
        from kittiodom.estimators.deep.estimator import torch_device

        self.device = torch_device(self.name, c.device, c.threads)
        from kittiodom.estimators.deep.temporal.saved import load_temporal
        from kittiodom.sampling import SamplingConfig

        self.net, self.base, payload = load_temporal(folder, self.device)
        self.files = [folder / "best.pt"]
        """The checkpoint the estimates come from (it holds the frozen base too)."""
        self.level = self.net.config.level
        self.steps = self.net.config.steps
        self.min_frames = self.net.config.window
        fields = {f.name for f in dataclasses.fields(SamplingConfig)}
        sampling = payload["base"]["sampling"]
        self.sampling = SamplingConfig.from_dict({k: v for k, v in sampling.items() if k in fields})
        self.reset()

    def input_files(self) -> list[Path]:
        """The temporal model's best checkpoint (:meth:`Estimator.input_files`)."""
        return list(self.files)

    def reset(self) -> None:
        super().reset()
        self._previous = None
        self._window: deque = deque(maxlen=self.steps)

    def _encode(self, points: np.ndarray):
        import torch

        from kittiodom.estimators.deep.temporal.features import encode_frames
        from kittiodom.sampling import sample_frame

        frame = sample_frame(points, self.sampling, seed=self.sampling_seed(self.config.seed))
        ng = torch.from_numpy(np.ascontiguousarray(frame.nonground, dtype=np.float32))[None].to(self.device)
        g = torch.from_numpy(np.ascontiguousarray(frame.ground, dtype=np.float32))[None].to(self.device)
        return encode_frames(self.base.net, ng, g)

    def _pair_inputs(self, src, tgt) -> dict:
        from kittiodom.estimators.deep.temporal.features import pair_level

        if self.level == "pref":
            return {"src_xyz": src.xyz, "src_features": src.features, "tgt_xyz": tgt.xyz,
                    "tgt_features": tgt.features}
        return pair_level(self.base.net, self.level, src, tgt)

    def step(self, frame: Frame) -> Registration | None:
        """Encode ``frame``; from the second frame on, the temporal estimate of ``T_{prev,this}``."""
        import torch

        t0 = time.perf_counter()
        self.current_frame = frame.index
        try:
            current = self._encode(frame.points)
        finally:
            self.current_frame = None
        previous, self._previous = self._previous, current
        if previous is None:
            return None
        self._window.append(self._pair_inputs(previous, current))
        items = list(self._window)
        items = [items[0]] * (self.steps - len(items)) + items
        inputs = {k: torch.cat([it[k] for it in items]) for k in items[0]}
        inputs["index"] = torch.arange(self.steps, device=self.device)[None]
        with torch.no_grad():
            rot, trans = self.net(inputs)
        T = self.base.codec.decode(rot.cpu().numpy(), trans.cpu().numpy())[0]
        return Registration(T, seconds=time.perf_counter() - t0,
                            info={"level": self.level, "window_pairs": len(self._window)})
