"""``deep`` and ``deep+icp``: the trained hierarchical model as an estimator.

``deep`` (``--estimator deep:RUN_DIR``) loads the best network of each finished iteration of a
run folder (``iterations=k`` stops after k) and composes their estimates ``T̂_k ⋯ T̂_1``. Its
input is the paper's sampled clouds: :meth:`DeepEstimator.preprocess` samples a raw scan on the
fly with the sampling configuration the model was trained on (``kittiodom.sampling.sample_frame``,
recorded from the shards' manifest); :meth:`register` also accepts already sampled clouds, as
``(nonground, ground)`` tuples or objects with ``nonground``/``ground`` attributes.

``deep+icp`` (the paper's "Ours+ICP") refines the network's estimate with the ``icp`` estimator
(``kittiodom.estimators.icp``), started from it, on the same sampled clouds (``icp_input=sampled``) or on
the voxel-downsampled full scan (``icp_input=voxel``, more robust when the sampled clouds are
small). Where ICP finds too few correspondences the network's estimate is returned
(``icp_failures`` counts them, the registration's ``info["icp_failed"]`` says why); the
network's own estimate is always in ``info["network_transformation"]``. With ``samples=K`` the
network's estimate is the mean over K samplings of each scan and ICP runs on sample 0's clouds.

Rows of one ``kittiodom evaluate`` whose networks are the same (:meth:`DeepEstimator.network_key`:
checkpoints, sampling seed and ensemble, device, threads) predict each pair once and share the
estimate (:attr:`DeepEstimator.shared_network`); each row still levels, refines and runs ICP
itself, and its step times include the network's seconds.

Torch is imported only when an estimator is built.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from kittiodom.config import MAX_ITERATIONS, MAX_THREADS
from kittiodom.errors import InputError
from kittiodom.estimators.base import Estimator, Field, Registration, configuration
from kittiodom.estimators.deep.config import DEVICE_PATTERN, PresetName
from kittiodom.estimators.icp import ICPConfig, ICPEstimator
from kittiodom.validate import MAX_SEED


@configuration
class DeepConfig:
    """Parameters of the ``deep`` estimator."""

    checkpoint: str = ""
    """Run folder of ``kittiodom train`` (``RUN_DIR``), or ``pretrained`` / ``pretrained:NAME``: a
    model shipped with kittiodom (``kittiodom estimators --verbose`` lists them)."""
    iterations: int | None = Field(None, ge=1)
    """Use iterations 1..k of the hierarchy (default: all finished ones)."""
    preset: PresetName | None = None
    """If set, the run's model preset must be this one (a guard against using the wrong run)."""
    device: str = Field("cpu", pattern=DEVICE_PATTERN)
    """``cpu``, ``cuda`` or ``cuda:N``."""
    seed: int = Field(0, ge=0, le=MAX_SEED)
    """Seed of the farthest-point-sampling start points when sampling raw scans."""
    samples: int = Field(1, ge=1, le=64)
    """Test-time sampling ensemble: register this many FPS samplings of each raw pair (sample 0
    is the single sampling of ``samples=1``; sample k starts FPS from seed ``[seed, frame, k]``
    inside a sequence, ``[seed, k]`` for a lone pair),
    in one batch, and average their estimates (chordal mean rotation, mean translation). The
    network's cost grows about linearly with it."""
    threads: int = Field(0, ge=0, le=MAX_THREADS)
    """CPU threads for torch (0: torch's default)."""
    level: Literal["none", "ground"] = "none"
    """``ground``: take roll and pitch from the road planes of the two raw scans
    (:mod:`kittiodom.estimators.deep.ground_plane`, fitted to the Patchwork++ ground points of the cropped scans)
    and only yaw and translation from the network, as LeGO-LOAM does; ``none``: the network's
    whole estimate. ``deep+icp`` starts ICP from the levelled estimate (ICP then refines all six
    degrees of freedom)."""
    level_max_tilt: float = Field(1.0, gt=0)
    """With ``level=ground``: a tilt between the two planes above this (degrees) is not trusted
    and the network's rotation is kept. A frame turns the sensor's roll and pitch by about 0.1°,
    so a larger tilt is a crest, a junction or a bad fit."""
    level_max_range: float = Field(40.0, gt=0)
    """With ``level=ground``: farthest ground point of the plane fit, metres."""
    level_half_width: float = Field(5.0, gt=0)
    """With ``level=ground``: half-width of the strip along the sensor's x axis that the plane is
    fitted in, metres."""
    refine: str = "auto"
    """The learned fine-level refinement (an extension of the paper, :mod:`kittiodom.estimators.deep.refine`):
    ``auto`` uses the run's ``RUN_DIR/refine`` when it has one (the shipped model does), ``none``
    the network's estimate alone (the paper's model), or a ``kittiodom train-refine`` folder. It
    starts from the network's (levelled) estimate and runs on sample 0's clouds."""
    refine_steps: int | None = Field(None, ge=1, le=20)
    """Gauss–Newton steps of the refinement (default: as trained)."""
    refine_weights: Literal["learned", "uniform"] = "learned"
    """``uniform`` replaces the refinement's weight network by weight 1 for every pair within its
    gate: plain truncated point-to-plane Gauss–Newton (the ablation of the learned weights)."""


@configuration
class DeepICPConfig(DeepConfig):
    """``deep`` parameters plus those of the ICP refinement (see the ``icp`` estimator)."""

    icp_input: Literal["sampled", "voxel"] = "sampled"
    """``sampled``: ICP on the sampled clouds the network saw (the paper's); ``voxel``: the full scan."""
    icp_method: Literal["point-to-plane", "point-to-point"] = "point-to-plane"
    """ICP error metric (``icp`` ``method``)."""
    icp_voxel_size: float = Field(0.3, ge=0.01, le=10)
    """Voxel edge for ``icp_input=voxel``, metres."""
    icp_max_correspondence_distance: float = Field(1.0, gt=0, le=100)
    """ICP's correspondence distance, metres."""
    icp_max_iterations: int = Field(100, ge=1, le=MAX_ITERATIONS)
    """Most ICP iterations per pair."""


@dataclass
class DeepInput:
    """A preprocessed scan: sampled clouds (float32 (n, 3) / (m, 3), velodyne frame; (K, n, 3) /
    (K, m, 3) for K samplings of one scan), for ``deep+icp`` the ICP estimator's own
    preprocessed cloud, and with ``level=ground`` the scan's levelling rotation."""

    nonground: np.ndarray
    ground: np.ndarray
    icp: Any = None
    level: np.ndarray | None = None
    """With ``level=ground``: the rotation (3x3) that levels the scan's road plane, or None when
    the scan has too few ground points to fit it."""
    level_fitted: bool = False
    """Whether :meth:`DeepEstimator.preprocess` looked for the road plane (``level=ground``)."""
    refine: Any = None
    """With a refinement: the frame's clouds and normals for it (:class:`kittiodom.estimators.deep.refine.Target`)."""
    frame: int | None = None
    """The frame's index in its sequence, when it came through :meth:`DeepEstimator.step` (the key of
    :attr:`DeepEstimator.shared_network`)."""


def _as_input(value: Any) -> DeepInput:
    if isinstance(value, DeepInput):
        return value
    if isinstance(value, tuple) and len(value) == 2:
        return DeepInput(np.asarray(value[0], np.float32), np.asarray(value[1], np.float32))
    if hasattr(value, "nonground") and hasattr(value, "ground"):
        return DeepInput(np.asarray(value.nonground, np.float32), np.asarray(value.ground, np.float32))
    raise TypeError("deep estimators register sampled clouds: DeepInput, (nonground, ground) or a SampledFrame")


def _first_sample(cloud: np.ndarray) -> np.ndarray:
    return cloud[0] if cloud.ndim == 3 else cloud


def ensemble_seeds(seed: int | list[int], samples: int) -> list[int | list[int]]:
    """FPS seeds of the ``samples`` samplings of one scan: ``seed`` itself, then ``seed + [k]``."""
    base = [int(seed)] if isinstance(seed, (int, np.integer)) else [int(s) for s in seed]
    return [seed] + [[*base, k] for k in range(1, samples)]


def torch_device(estimator: str, device: str, threads: int):
    """Import torch for ``estimator`` (one-line :class:`InputError` without it), set its CPU
    ``threads`` (0: torch's default) and return the ``torch.device`` named ``device``."""
    try:
        import torch
    except ImportError:
        raise InputError(f"estimator {estimator!r} needs PyTorch: pip install 'kittiodom[deep]'") from None
    from kittiodom.estimators.deep.inference import resolve_device

    if threads:
        torch.set_num_threads(threads)
    return resolve_device(device, "--param device=")


class DeepEstimator(Estimator):
    """The paper's hierarchical registration network (``kittiodom train`` run folder)."""

    name = "deep"
    description = "hierarchical PointNet++/FlowNet3D odometry network of the paper; use deep:RUN_DIR or deep:pretrained"
    Config = DeepConfig
    spec_param = "checkpoint"

    def __init__(self, config: DeepConfig | None = None):
        super().__init__(config)
        c = self.config
        self.refiner = None
        self.refine_dir = None
        self.refine_failures = 0
        """Pairs where the refinement's system was degenerate and the network's estimate was returned."""
        self.shared_network: dict[tuple[int, int], tuple[np.ndarray, float]] | None = None
        """Network estimates shared with other estimators of the same :meth:`network_key` on the sequence
        being run, ``{(source frame, target frame): (T, seconds)}``: a pair found there is not predicted
        again (its seconds are the registration's ``reused_seconds``), a pair predicted is added.
        ``kittiodom evaluate`` sets it per sequence; ``None``: every pair is predicted."""
        self._network_key: str | None = None
        self._reused = 0.0
        if not c.checkpoint:
            raise InputError(f"estimator {self.name!r} needs a run folder: --estimator {self.name}:RUN_DIR "
                             f"or the shipped model --estimator {self.name}:pretrained")
        self.device = torch_device(self.name, c.device, c.threads)  # before the modules that import torch
        from kittiodom.estimators.deep import pretrained

        run_dir = pretrained.run_dir(c.checkpoint)
        if not run_dir.is_dir():
            raise InputError("run folder not found", run_dir)
        from kittiodom.estimators.deep import checkpoint as ckpt
        from kittiodom.sampling import SamplingConfig

        self.chain, payloads = ckpt.load_chain(run_dir, c.iterations, self.device)
        self.files = [ckpt.iteration_dir(run_dir, i) / "best.pt" for i in range(1, len(self.chain) + 1)]
        """The checkpoints the estimates come from (:meth:`input_files`)."""
        first = payloads[0]
        model_name = first["model_config"]["name"]
        if c.preset and c.preset != model_name:
            raise InputError(f"the run was trained with preset {model_name!r}, not {c.preset!r}", run_dir)
        for p in payloads[1:]:
            if p["sampling"] != first["sampling"]:
                raise InputError(f"iteration {p['iteration']} was trained on another sampling", run_dir)
        fields = {f.name for f in dataclasses.fields(SamplingConfig)}
        self.sampling = SamplingConfig.from_dict({k: v for k, v in first["sampling"].items() if k in fields})
        self.model_config = self.chain[0][0].config
        self._load_refiner(run_dir)
        self.ground_plane = None
        if c.level == "ground":
            from kittiodom.estimators.deep.ground_plane import GroundPlaneConfig

            try:
                self.ground_plane = GroundPlaneConfig(max_range=c.level_max_range, half_width=c.level_half_width,
                                                      seed_half_width=min(GroundPlaneConfig.seed_half_width, c.level_half_width))
            except InputError as exc:
                raise InputError(f"level_max_range / level_half_width: {exc}") from None

    def _load_refiner(self, run_dir) -> None:
        from pathlib import Path

        c = self.config
        if c.refine == "none":
            return
        if c.refine == "auto":
            folder = Path(run_dir) / "refine"
            if not folder.is_dir():
                return
        else:
            folder = Path(c.refine).expanduser()
            if not folder.is_dir():
                raise InputError("--param refine=: refinement folder not found (a kittiodom train-refine --out)", folder)
        import dataclasses as dc

        from kittiodom.estimators.deep.refine import load

        refiner, payload = load(folder, self.device)
        trained = payload.get("sampling", {})
        if (trained.get("nonground"), trained.get("ground")) != (self.sampling.nonground, self.sampling.ground):
            raise InputError(f"the refinement was trained on {trained.get('name')} clouds, the network on "
                             f"{self.sampling.name}: train it on the network's shards", folder)
        if c.refine_steps is not None:
            refiner.config = dc.replace(refiner.config, steps=c.refine_steps)
        self.refiner, self.refine_dir = refiner.double(), folder
        from kittiodom.estimators.deep.refine import BEST

        self.files.append(folder / BEST)

    def network_key(self) -> str:
        """What decides the network's estimate of a pair of a sequence's frames, given their scans
        and indices: the content of the checkpoints loaded, the sampling they were trained on (in
        them), the sampling seed and ensemble, the device and the threads. Estimators of equal key
        predict equal network estimates (before levelling, refinement and ICP, which differ)."""
        if self._network_key is None:
            from kittiodom.provenance import sha256_file, sha256_json

            c = self.config
            chain_files = self.files[: len(self.chain)]
            self._network_key = sha256_json({
                "checkpoints": [sha256_file(p) for p in chain_files], "seed": c.seed, "samples": c.samples,
                "device": str(self.device), "threads": c.threads,
            })
        return self._network_key

    def input_files(self) -> list:
        """The best checkpoint of each iteration loaded and the refinement's (``RUN_DIR/refine``)."""
        return list(self.files)

    def describe_config(self) -> dict[str, Any]:
        """The configuration, with ``iterations`` the number of iterations actually loaded and
        ``refine`` the refinement folder used (``none`` without one)."""
        described = {**super().describe_config(), "iterations": len(self.chain),
                     "refine": str(self.refine_dir) if self.refiner is not None else "none"}
        if self.refiner is not None:
            described["refine_steps"] = self.refiner.config.steps
        return described

    # --- input ----------------------------------------------------------------------------------

    def preprocess(self, points: np.ndarray) -> DeepInput:
        """Sample a raw (N, 4) velodyne scan like the training shards: crop, ground split, FPS
        (``samples`` times, stacked, for the ensemble)."""
        from kittiodom.sampling import sample_frames

        seeds = ensemble_seeds(self.sampling_seed(self.config.seed), self.config.samples)
        level = self.config.level == "ground"
        frames = sample_frames(points, self.sampling, seeds, keep_ground=level)
        if len(frames) == 1:
            frame = DeepInput(frames[0].nonground, frames[0].ground)
        else:
            frame = DeepInput(np.stack([f.nonground for f in frames]), np.stack([f.ground for f in frames]))
        if level:
            frame.level, frame.level_fitted = self._level(frames[0].ground_points), True
        if self.refiner is not None:
            frame.refine = self._refine_target(frame)
        return frame

    def _preprocess_frame(self, frame) -> DeepInput:
        prepared = super()._preprocess_frame(frame)
        prepared.frame = int(frame.index)
        return prepared

    def _refine_target(self, frame: DeepInput):
        """The refinement's view of a frame (sample 0's clouds, their normals), computed once."""
        import torch

        cloud = np.concatenate([_first_sample(frame.nonground), _first_sample(frame.ground)]).astype(np.float64)
        return self.refiner.prepare(torch.from_numpy(cloud)[None].to(self.device))

    def _level(self, ground: np.ndarray) -> np.ndarray | None:
        from kittiodom.estimators.deep.ground_plane import level_rotation, road_plane

        plane = road_plane(ground, self.ground_plane)
        return None if plane is None else level_rotation(plane[0])

    def _clouds(self, source: DeepInput, target: DeepInput):
        import torch

        for cloud in (source, target):
            for part in (cloud.nonground, cloud.ground):
                if part.ndim not in (2, 3) or part.shape[-1] != 3:
                    raise InputError(f"sampled clouds must be (n, 3) or (K, n, 3) arrays, got shape {part.shape}")
        samplings = [part.shape[0] if part.ndim == 3 else 1
                     for c in (source, target) for part in (c.nonground, c.ground)]
        if len(set(samplings)) > 1:
            raise InputError(f"source and target must hold the same number of samplings in both parts, got "
                             f"{samplings[:2]} and {samplings[2:]} (non-ground, ground)")
        for cloud in (source, target):
            counts = (cloud.nonground.shape[-2], cloud.ground.shape[-2])
            if counts != (self.sampling.nonground, self.sampling.ground):
                raise InputError(
                    f"the model was trained on {self.sampling.name} sampling ({self.sampling.nonground} non-ground + "
                    f"{self.sampling.ground} ground points), got clouds of {counts[0]} + {counts[1]}: give raw scans "
                    f"(they are sampled as in training) or clouds prepared with --sampling {self.sampling.name}")
        self.model_config.check_sampling(
            {"name": "input", "nonground": source.nonground.shape[-2], "ground": source.ground.shape[-2],
             "split": self.model_config.split}
        )
        return [torch.from_numpy(np.ascontiguousarray(a if a.ndim == 3 else a[None], dtype=np.float32)).to(self.device)
                for a in (source.nonground, source.ground, target.nonground, target.ground)]

    # --- work -----------------------------------------------------------------------------------

    def estimate(self, source: Any, target: Any) -> np.ndarray:
        """The network's ``T̂_k ⋯ T̂_1`` (4x4 float64) for sampled clouds; for K samplings of each,
        the mean of their K estimates (:func:`kittiodom.transforms.mean_transform`); with
        ``level=ground``, with the road planes' tilt."""
        return self._estimate(_as_input(source), _as_input(target))[0]

    def _estimate(self, source: DeepInput, target: DeepInput) -> tuple[np.ndarray, dict[str, Any]]:
        """The estimate and what the registration's ``info`` should say about it."""
        from kittiodom.estimators.deep.inference import predict
        from kittiodom.transforms import mean_transform

        if self.config.level == "ground" and not all(c.level_fitted for c in (source, target)):
            raise InputError("level=ground needs raw scans: the road plane is fitted to all of a scan's ground "
                             "points, which sampled clouds no longer hold")
        pair = (source.frame, target.frame)
        shared = self.shared_network if None not in pair else None
        self._reused = 0.0
        if shared is not None and pair in shared:
            T, self._reused = shared[pair]
            T = T.copy()
        else:
            t0 = time.perf_counter()
            estimates = predict(self.chain, self._clouds(source, target))
            T = estimates[0] if len(estimates) == 1 else mean_transform(estimates)
            if shared is not None:
                shared[pair] = (T.copy(), time.perf_counter() - t0)
        info: dict[str, Any] = {"iterations": len(self.chain)}
        if self.config.level == "ground":
            levels = [c.level for c in (source, target)]
            levelled = False
            if levels[0] is None or levels[1] is None:
                info["level_skipped"] = "no road plane in the " + ("source" if levels[0] is None else "target")
            else:
                from kittiodom.estimators.deep.ground_plane import with_ground_tilt

                network = T
                T, levelled = with_ground_tilt(T, levels[0], levels[1], self.config.level_max_tilt)
                if levelled:
                    info["network_transformation"] = network
                else:
                    info["level_skipped"] = f"the road planes tilt by more than {self.config.level_max_tilt:g}°"
            info["levelled"] = levelled
        if self.refiner is not None:
            T = self._refine(source, target, T, info)
        return T, info

    def _refine(self, source: DeepInput, target: DeepInput, T: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        import torch

        src, tgt = (c.refine if c.refine is not None else self._refine_target(c) for c in (source, target))
        with torch.no_grad():
            out = self.refiner(src.points, tgt, torch.from_numpy(np.asarray(T, np.float64))[None].to(self.device),
                               source_normals=src.normals, weights=self.config.refine_weights)
        info["coarse_transformation"] = T
        info["refined"] = bool(out.ok[0])
        if not info["refined"]:
            self.refine_failures += 1
            info["refine_failed"] = "degenerate point-to-plane system (too few correspondences or a plane)"
            return T
        return out.T[0].cpu().numpy().astype(np.float64)

    def register(self, source: Any, target: Any, init: np.ndarray | None = None) -> Registration:
        """``T`` mapping ``source`` onto ``target`` (velodyne frame). ``init`` is not used: every
        iteration was trained starting from the identity."""
        t0 = time.perf_counter()
        T, info = self._estimate(_as_input(source), _as_input(target))
        return Registration(T, seconds=time.perf_counter() - t0, info=info, reused_seconds=self._reused)


class DeepICPEstimator(DeepEstimator):
    """``deep`` followed by Open3D ICP started from its estimate (the paper's "Ours+ICP")."""

    name = "deep+icp"
    description = "deep estimate refined by the icp estimator started from it (the paper's Ours+ICP); use deep+icp:RUN_DIR"
    Config = DeepICPConfig

    def __init__(self, config: DeepICPConfig | None = None):
        super().__init__(config)
        c = self.config
        self.icp = ICPEstimator(ICPConfig(
            input="points" if c.icp_input == "sampled" else "voxel",
            voxel_size=c.icp_voxel_size,
            method=c.icp_method,
            max_correspondence_distance=c.icp_max_correspondence_distance,
            max_iterations=c.icp_max_iterations,
            init="identity",
        ))
        self.icp_failures = 0
        """Pairs where ICP failed (too few correspondences) and the network's estimate was returned."""

    def preprocess(self, points: np.ndarray) -> DeepInput:
        frame = super().preprocess(points)
        if self.config.icp_input == "sampled":
            frame.icp = self.icp.preprocess(np.concatenate([_first_sample(frame.nonground), _first_sample(frame.ground)]))
        else:
            frame.icp = self.icp.preprocess(points)
        return frame

    def register(self, source: Any, target: Any, init: np.ndarray | None = None) -> Registration:
        """ICP started from the network's estimate (levelled with ``level=ground``); that estimate
        where ICP finds too few correspondences."""
        t0 = time.perf_counter()
        src, tgt = _as_input(source), _as_input(target)
        start, start_info = self._estimate(src, tgt)
        network = start_info.pop("network_transformation", start)
        clouds = []
        for item in (src, tgt):
            cloud = item.icp
            if cloud is None:
                if self.config.icp_input == "voxel":
                    raise ValueError("icp_input=voxel needs raw scans (use step / preprocess)")
                cloud = self.icp.preprocess(np.concatenate([_first_sample(item.nonground), _first_sample(item.ground)]))
            clouds.append(cloud)
        info: dict[str, Any] = {**start_info, "network_transformation": network}
        if start_info.get("levelled"):
            info["levelled_transformation"] = start
        try:
            refined = self.icp.register(clouds[0], clouds[1], init=start)
        except ValueError as exc:  # ICP found too few correspondences: keep the network's estimate
            self.icp_failures += 1
            return Registration(start, seconds=time.perf_counter() - t0, info={**info, "icp_failed": str(exc)},
                                reused_seconds=self._reused)
        return Registration(refined.transformation, refined.fitness, refined.inlier_rmse,
                            seconds=time.perf_counter() - t0, info={**info, **refined.info},
                            reused_seconds=self._reused)
