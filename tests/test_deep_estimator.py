"""The ``deep`` and ``deep+icp`` estimators on a trained tiny run."""

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_deep_shards_fixture import make_shards  # noqa: E402

from kittiodom.errors import InputError  # noqa: E402
from kittiodom.estimators.base import Frame  # noqa: E402
from kittiodom.estimators.deep import checkpoint as ckpt  # noqa: E402
from kittiodom.estimators.deep.config import train_config  # noqa: E402
from kittiodom.estimators.deep.estimator import _as_input  # noqa: E402
from kittiodom.estimators.deep.inference import predict  # noqa: E402
from kittiodom.estimators.deep.train import train  # noqa: E402
from kittiodom.estimators.registry import create  # noqa: E402
from kittiodom.kitti import read_scan  # noqa: E402
from kittiodom.labels import relative_errors as rte_rre  # noqa: E402
from kittiodom.shards import ShardDataset  # noqa: E402
from kittiodom.transforms import mean_transform  # noqa: E402

SCANS = Path(__file__).resolve().parent / "data" / "kitti" / "sequences" / "00" / "velodyne"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def run(tmp_path_factory, one_torch_thread_module):
    root = tmp_path_factory.mktemp("deep_est")
    shards = make_shards(root / "shards", frames=5, nonground=1024, ground=256)
    cfg = train_config("tiny", epochs=25, iterations=2, lr=3e-3, lr_step=15, ohem_start=1.0)
    train(shards, root / "run", cfg, val_shards=shards, show_progress=False)
    return shards, root / "run"


def _pair(shards, i):
    p = ShardDataset(shards).pair(i)
    return (p.source_nonground, p.source_ground), (p.target_nonground, p.target_ground), p.T


def test_deep_composes_its_iterations(run):
    shards, run_dir = run
    src, tgt, T_gt = _pair(shards, 1)
    one = create(f"deep:{run_dir}", {"iterations": "1"})
    both = create("deep", {"checkpoint": str(run_dir)})
    assert len(one.chain) == 1 and len(both.chain) == 2
    T1 = one.register(src, tgt).transformation
    result = both.register(src, tgt)
    assert result.info == {"iterations": 2} and result.fitness is None and result.seconds > 0
    T12 = result.transformation
    # iteration 2 sees the source moved by iteration 1 and its estimate is composed on the left
    clouds = both._clouds(_as_input(src), _as_input(tgt))
    T2 = predict(both.chain[1:], clouds, prior=np.array(T1[None]))[0]
    np.testing.assert_allclose(T12, T2, atol=1e-12)
    np.testing.assert_allclose(T1, predict(both.chain[:1], clouds)[0], atol=1e-12)
    R = T12[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    # the trained model is better than no motion on its training pairs
    assert rte_rre(T_gt[None], T12[None])[0][0] < rte_rre(T_gt[None], np.eye(4)[None])[0][0]


def test_deep_icp_refines_the_deep_estimate(run):
    shards, run_dir = run
    est = create(f"deep+icp:{run_dir}", {"icp_max_correspondence_distance": "1.5"})
    deep_err, refined_err = [], []
    for i in range(4):
        (sng, sg), _, T_gt = _pair(shards, i)
        # the target shows the very points of the source, moved by T_gt, so ICP can be exact
        def move(x, T=T_gt):
            return (x @ T[:3, :3].T + T[:3, 3]).astype(np.float32)

        result = est.register((sng, sg), (move(sng), move(sg)))
        T, network = result.transformation, result.info["network_transformation"]
        assert result.fitness > 0.5 and result.inlier_rmse is not None and "icp_failed" not in result.info
        refined_err.append(rte_rre(T_gt[None], T[None])[0][0])
        deep_err.append(rte_rre(T_gt[None], network[None])[0][0])
        icp_alone = est.icp.register(np.concatenate([sng, sg]), np.concatenate([move(sng), move(sg)]), init=network)
        np.testing.assert_allclose(T, icp_alone.transformation, atol=1e-9)  # ICP started from the network's estimate
    assert np.mean(refined_err) < 0.5 * np.mean(deep_err), (deep_err, refined_err)


def test_deep_samples_raw_scans_like_its_shards(run):
    _, run_dir = run
    est = create(f"deep:{run_dir}")
    assert est.sampling.nonground == 1024 and est.sampling.ground == 256
    frames = [Frame(i, read_scan(SCANS / f"{f:06d}.bin"), 0.1 * i) for i, f in enumerate((94, 95))]
    assert est.step(frames[0]) is None
    T = est.step(frames[1]).transformation
    assert T.shape == (4, 4) and np.isfinite(T).all()
    prepared = est.preprocess(frames[0].points)
    assert prepared.nonground.shape == (1024, 3) and prepared.ground.shape == (256, 3)


def test_sampling_ensemble_averages_the_estimates_of_several_samplings(run):
    _, run_dir = run
    single = create(f"deep:{run_dir}")
    ensemble = create(f"deep:{run_dir}", {"samples": "3"})
    scans = [read_scan(SCANS / f"{f:06d}.bin") for f in (94, 95)]
    inputs = []
    for i, points in enumerate(scans):
        ensemble.current_frame = single.current_frame = i
        one, three = single.preprocess(points), ensemble.preprocess(points)
        assert three.nonground.shape == (3, 1024, 3) and three.ground.shape == (3, 256, 3)
        # sample 0 is the single sampling; the others start FPS elsewhere
        np.testing.assert_array_equal(three.nonground[0], one.nonground)
        assert not np.array_equal(three.nonground[1], three.nonground[2])
        inputs.append((one, three))
    (s1, s3), (t1, t3) = inputs
    np.testing.assert_allclose(ensemble.register(s1, t1).transformation, single.register(s1, t1).transformation)
    per_sample = [single.register((s3.nonground[k], s3.ground[k]), (t3.nonground[k], t3.ground[k])).transformation
                  for k in range(3)]
    assert not np.allclose(per_sample[0], per_sample[1])
    T = ensemble.register(s3, t3).transformation
    np.testing.assert_allclose(T, mean_transform(np.array(per_sample)), atol=1e-5)
    with pytest.raises(InputError, match="same number of samplings"):
        ensemble.register(s3, t1)
    with pytest.raises(InputError, match=r"\(n, 3\) or \(K, n, 3\) arrays, got shape \(1024,\)"):
        ensemble.register((s1.nonground[:, 0], s1.ground), t1)
    deep_icp = create(f"deep+icp:{run_dir}", {"samples": "3", "icp_max_correspondence_distance": "1.5"})
    result = deep_icp.register(s3, t3)
    np.testing.assert_allclose(result.info["network_transformation"], T, atol=1e-5)


def test_ground_levelling_takes_roll_and_pitch_from_the_road_planes(run):
    """``level=ground``: the network's yaw and translation, the road planes' tilt (real scans 198→199)."""
    from kittiodom.estimators.deep.ground_plane import level_rotation, road_plane, with_ground_tilt
    from kittiodom.sampling import sample_frames

    _, run_dir = run
    plain = create(f"deep:{run_dir}")
    level = create(f"deep:{run_dir}", {"level": "ground"})
    scans = [read_scan(SCANS / f"{f:06d}.bin") for f in (198, 199)]
    src, tgt = (level.preprocess(p) for p in scans)
    for prepared, points in zip((src, tgt), scans, strict=True):
        full = sample_frames(points, level.sampling, [level.sampling_seed(0)], keep_ground=True)[0]
        np.testing.assert_allclose(prepared.level, level_rotation(road_plane(full.ground_points)[0]))
    network = plain.register(src, tgt)
    result = level.register(src, tgt)
    assert result.info["levelled"] and "levelled" not in network.info
    np.testing.assert_array_equal(result.info["network_transformation"], network.transformation)
    expected, _ = with_ground_tilt(network.transformation, src.level, tgt.level, level.config.level_max_tilt)
    np.testing.assert_allclose(result.transformation, expected, atol=1e-12)
    assert not np.allclose(result.transformation[:3, :3], network.transformation[:3, :3])
    np.testing.assert_array_equal(result.transformation[:3, 3], network.transformation[:3, 3])
    with pytest.raises(InputError, match="level=ground needs raw scans"):
        level.register((src.nonground, src.ground), (tgt.nonground, tgt.ground))
    # a scan without a road plane, or planes that tilt too much against each other, leave the network's rotation
    no_plane = dataclasses.replace(tgt, level=None)
    kept = level.register(src, no_plane)
    assert kept.info["levelled"] is False and kept.info["level_skipped"] == "no road plane in the target"
    np.testing.assert_allclose(kept.transformation, network.transformation, atol=1e-12)
    strict = create(f"deep:{run_dir}", {"level": "ground", "level_max_tilt": "1e-6"})
    kept = strict.register(src, tgt)
    assert kept.info["levelled"] is False and "tilt by more than" in kept.info["level_skipped"]
    np.testing.assert_allclose(kept.transformation, network.transformation, atol=1e-12)
    # the sampling ensemble is levelled after averaging
    ensemble, ensemble_level = (create(f"deep:{run_dir}", {"samples": "2", **extra}) for extra in ({}, {"level": "ground"}))
    e_src, e_tgt = (ensemble_level.preprocess(p) for p in scans)
    mean = ensemble.register(e_src, e_tgt).transformation
    levelled_mean, _ = with_ground_tilt(mean, e_src.level, e_tgt.level, ensemble_level.config.level_max_tilt)
    np.testing.assert_allclose(ensemble_level.register(e_src, e_tgt).transformation, levelled_mean, atol=1e-9)
    # deep+icp starts ICP from the levelled estimate
    deep_icp = create(f"deep+icp:{run_dir}", {"level": "ground"})
    refined = deep_icp.register(deep_icp.preprocess(scans[0]), deep_icp.preprocess(scans[1]))
    np.testing.assert_allclose(refined.info["levelled_transformation"], expected, atol=1e-12)
    np.testing.assert_allclose(refined.info["network_transformation"], network.transformation, atol=1e-12)
    assert refined.info["levelled"]
    with pytest.raises(InputError, match="level_max_range"):
        create(f"deep:{run_dir}", {"level": "ground", "level_max_range": "2"})
    create(f"deep:{run_dir}", {"level_max_range": "2"})  # only checked when levelling
    with pytest.raises(InputError, match="level"):
        create(f"deep:{run_dir}", {"level": "imu"})


def test_clouds_without_a_ground_split_reach_the_network(tmp_path):
    """An unsplit model (``6k``) gets (0, 3) ground clouds, one sampling or several."""
    from kittiodom.estimators.deep.config import preset
    from kittiodom.estimators.deep.estimator import DeepEstimator, DeepInput
    from kittiodom.estimators.deep.model import OdometryNet
    from kittiodom.sampling import SamplingConfig

    est = object.__new__(DeepEstimator)
    est.sampling, est.model_config, est.device = SamplingConfig.parse("6k"), preset("6k"), torch.device("cpu")
    net = OdometryNet(est.model_config).eval()
    rng = np.random.default_rng(0)
    for shape in ((6000, 3), (2, 6000, 3)):
        empty = np.zeros(shape[:-2] + (0, 3), np.float32)
        cloud = DeepInput(rng.normal(0, 10, shape).astype(np.float32), empty)
        clouds = est._clouds(cloud, cloud)
        batch = 1 if len(shape) == 2 else 2
        assert [tuple(c.shape) for c in clouds] == [(batch, 6000, 3), (batch, 0, 3)] * 2
        with torch.no_grad():
            rotation, translation = net(*clouds)
        assert rotation.shape == (batch, 3) and translation.shape == (batch, 3)


def test_deep_bad_input(run, tmp_path):
    _, run_dir = run
    with pytest.raises(InputError, match="preset 'tiny', not 'paper'"):
        create(f"deep:{run_dir}", {"preset": "paper"})
    with pytest.raises(InputError, match="iterations=3 asked, but the run has 2"):
        create(f"deep:{run_dir}", {"iterations": "3"})
    with pytest.raises(InputError, match="needs a run folder"):
        create("deep")
    with pytest.raises(InputError, match="run folder not found"):
        create(f"deep:{tmp_path / 'nothing'}")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no finished iteration"):
        create(f"deep:{tmp_path / 'empty'}")
    bad = tmp_path / "bad" / "iter_1"
    bad.mkdir(parents=True)
    (bad / "last.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="unreadable checkpoint"):
        ckpt.load(bad / "last.pt")
    est = create(f"deep:{run_dir}")
    with pytest.raises(InputError, match=r"1024 non-ground \+ 256 ground points\), got clouds of 50 \+ 256"):
        est.register((np.zeros((50, 3)), np.zeros((256, 3))), (np.zeros((50, 3)), np.zeros((256, 3))))


def test_deep_icp_keeps_the_network_estimate_where_icp_finds_nothing(run):
    shards, run_dir = run
    est = create(f"deep+icp:{run_dir}", {"icp_max_correspondence_distance": "0.01"})
    (sng, sg), _, _ = _pair(shards, 0)
    far = (sng + 1000.0, sg + 1000.0)
    result = est.register((sng, sg), far)
    assert "too few ICP correspondences within 0.01 m to register: 0" in result.info["icp_failed"]
    assert est.icp_failures == 1
    np.testing.assert_array_equal(result.transformation, result.info["network_transformation"])


def test_deep_parameters_are_validated_before_loading(tmp_path):
    """Ranges are checked by the configuration, before any run folder is read."""
    missing = tmp_path / "nothing"
    for params, message in [
        ({"iterations": "0"}, "invalid iterations='0': iterations must be an integer >= 1 or none"),
        ({"device": "gpu"}, "invalid device='gpu': device must be a string matching"),
        ({"preset": "huge"}, "invalid preset='huge': choose one of paper, 4k2k, 6k, small, tiny"),
        ({"icp_voxel_size": "inf"}, "invalid icp_voxel_size='inf': icp_voxel_size must be a finite number >= 0.01"),
    ]:
        with pytest.raises(InputError, match=re.escape(message)):
            create(f"deep+icp:{missing}", params)


def test_model_and_train_configurations_are_validated():
    from kittiodom.estimators.deep.config import ModelConfig, TrainConfig, preset, train_config

    tiny = preset("tiny")
    d = tiny.to_dict()
    d["ground"] = {**d["ground"], "mlp": list(d["ground"]["mlp"])}  # as JSON gives it back
    assert ModelConfig.from_dict(d) == tiny
    d["ground"]["radius"] = -1.0
    with pytest.raises(InputError, match=re.escape("invalid ground.radius=-1.0: ground.radius must be a finite number > 0")):
        ModelConfig.from_dict(d)
    with pytest.raises(InputError, match="must end with the same width"):
        ModelConfig.from_dict({**tiny.to_dict(), "flow_k": 4, "ground": {"npoint": 8, "radius": 1.0, "mlp": [7]}})
    with pytest.raises(InputError, match="flow_corr='dot': choose one of cosine, cosine_concat"):
        ModelConfig(flow_corr="dot")
    cfg = train_config("tiny", epochs="3", lr="1e-4", amp="false")
    assert (cfg.epochs, cfg.lr, cfg.amp, cfg.batch_size) == (3, 1e-4, False, 4)  # batch_size: the preset's default
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    for values, message in [
        ({"loss": "l2"}, "invalid loss='l2': choose one of comp, indiv"),
        ({"ohem_start": "0"}, "invalid ohem_start='0': ohem_start must be a finite number > 0, <= 1"),
        ({"lr": "nan"}, "invalid lr='nan': lr must be a finite number > 0"),
        ({"batch_size": "0"}, "invalid batch_size='0': batch_size must be an integer >= 1"),
    ]:
        with pytest.raises(InputError, match=re.escape(message)):
            train_config("tiny", **values)
    with pytest.raises(InputError, match=re.escape("TrainConfig: invalid epochs=0: epochs must be an integer >= 1")):
        TrainConfig(epochs=0)


def test_inference_does_not_import_the_trainers():
    """The deep estimators and the shipped models' loader leave the training modules alone."""
    import subprocess
    import sys

    code = ("import sys\n"
            "import kittiodom.estimators.deep.estimator, kittiodom.estimators.deep.pretrained\n"
            "import kittiodom.estimators.deep.temporal.estimator, kittiodom.estimators.deep.temporal.saved\n"
            "from kittiodom.estimators.registry import create\n"
            "create('deep:pretrained')\n"
            "print(' '.join(m for m in sys.modules if m.startswith('kittiodom.estimators.deep')))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert "kittiodom.estimators.deep.inference" in loaded
    training = ("train", "train_common", "resume", "distributed", "augment", "temporal.train", "refine_train")
    assert not [m for m in loaded if m.removeprefix("kittiodom.estimators.deep.") in training]
