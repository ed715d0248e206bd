"""Estimators on real data: KITTI sequence 00 pairs 94→95, 198→199 and the small_gicp pair."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from kittiodom.dataset import KittiOdometry
from kittiodom.errors import InputError
from kittiodom.estimators.base import Estimator, Frame, Registration, TrajectorySource
from kittiodom.estimators.registry import available, create
from kittiodom.transforms import inverse, rotation_angle, translation_norm

DATA = Path(__file__).parent / "data"
KITTI = DATA / "kitti"
SMALL_GICP = DATA / "pairs" / "small_gicp"


def errors(T: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(translation error in metres, rotation error in degrees) of ``T`` against ``T_gt``."""
    E = inverse(T_gt) @ T
    return float(translation_norm(E)), float(np.degrees(rotation_angle(E)))


@pytest.fixture(scope="module")
def seq00():
    return KittiOdometry(KITTI)["00"]


def real_pair(seq, frame: int):
    return seq.scan(frame), seq.scan(frame + 1), seq.labels("velodyne")[frame]


def read_ply(path: Path) -> np.ndarray:
    from kittiodom.app.commands.register import read_points

    return read_points(str(path))


CASES = [
    ("icp", {}),
    ("icp", {"input": "sampled"}),
    ("icp", {"method": "point-to-point", "voxel_size": "0.5"}),
    ("kiss-icp", {}),
]


@pytest.mark.parametrize("frame", [94, 198])
@pytest.mark.parametrize(("name", "params"), CASES, ids=lambda v: str(v) if isinstance(v, str) else repr(v))
def test_real_kitti_pair(seq00, name, params, frame):
    source, target, T_gt = real_pair(seq00, frame)
    est = create(name, params)
    result = est.register(est.preprocess(source), est.preprocess(target))
    assert isinstance(result, Registration) and result.seconds > 0
    if name == "icp":
        assert 0.5 < result.fitness <= 1.0 and result.inlier_rmse > 0 and result.info["correspondences"] > 0
    else:
        assert result.fitness is None and result.info["registered_points"] > 1000
    T = result.transformation
    t_err, r_err = errors(T, T_gt)
    assert t_err <= 0.05 and r_err <= 0.2, f"{name} {params} {frame}: {t_err * 100:.2f} cm, {r_err:.3f} deg"
    # direction: T maps frame i onto frame i+1, the inverse of the ego-motion (the car drives +x)
    assert errors(T, inverse(T_gt))[0] > 0.5
    assert T[0, 3] < -0.4


@pytest.mark.parametrize("frame", [94, 198])
def test_kiss_icp_step_matches_pairwise_convention(seq00, frame):
    """The stateful path (step) returns T_{prev,this} = Q_this⁻¹ Q_prev, the same convention as register."""
    source, target, T_gt = real_pair(seq00, frame)
    est = create("kiss-icp")
    est.reset()
    assert est.step(Frame(frame, source, 0.0)) is None
    result = est.step(Frame(frame + 1, target, 0.1))
    assert result.fitness is None and result.seconds > 0 and result.info["registered_points"] > 1000
    T = result.transformation
    t_err, r_err = errors(T, T_gt)
    assert t_err <= 0.05 and r_err <= 0.2, f"{t_err * 100:.2f} cm, {r_err:.3f} deg"
    assert errors(T, inverse(T_gt))[0] > 0.5


def test_icp_small_gicp_pair():
    T_gt = np.loadtxt(SMALL_GICP / "T_target_source.txt")
    est = create("icp")
    source, target = (est.preprocess(read_ply(SMALL_GICP / name)) for name in ("source.ply", "target.ply"))
    result = est.register(source, target)
    t_err, r_err = errors(result.transformation, T_gt)
    assert t_err <= 0.05 and r_err <= 0.5, f"{t_err * 100:.2f} cm, {r_err:.3f} deg"
    assert result.fitness > 0.8


def test_icp_initial_guess_is_used(seq00):
    """From a guess 5 m sideways with a tight correspondence distance ICP cannot recover; given the
    ground truth as a guess, it stays on it."""
    source, target, T_gt = real_pair(seq00, 94)
    shift = np.eye(4)
    shift[1, 3] = 5.0
    est = create("icp", {"max_correspondence_distance": "0.3"})
    src, tgt = est.preprocess(source), est.preprocess(target)
    wrong = est.register(src, tgt, init=shift).transformation
    right = est.register(src, tgt, init=T_gt).transformation
    assert errors(wrong, T_gt)[0] > 0.5
    assert errors(right, T_gt)[0] <= 0.05


def test_icp_constant_velocity_init_in_sequence(seq00):
    est = create("icp")
    source, target, T_gt = real_pair(seq00, 94)
    assert est.step(Frame(94, source)) is None and est.initial_guess() is None
    result = est.step(Frame(95, target))
    assert est.last_registration is result
    np.testing.assert_array_equal(est.initial_guess(), result.transformation)
    assert np.asarray(est.previous_input.points).shape[1] == 3  # the preprocessed frame 95, kept by the base
    est.reset()
    assert est.last_registration is None and est.previous_input is None and est.initial_guess() is None
    assert create("icp", {"init": "identity"}).initial_guess() is None


def test_baselines(seq00):
    ident = create("identity")
    assert ident.step(Frame(0, np.zeros((1, 4), np.float32))) is None
    assert np.array_equal(ident.step(Frame(1, np.zeros((1, 4), np.float32))).transformation, np.eye(4))

    cv = create("constant-velocity")
    M = inverse(cv.register(None, None).transformation)
    assert M[0, 3] == pytest.approx(0.958) and abs(M[1, 3]) < 1e-12
    # the default speed is the ground-truth mean forward motion over sequences 00-08
    kitti = KittiOdometry(KITTI)
    fwd = np.concatenate([inverse(kitti[f"{i:02d}"].labels("velodyne"))[:, 0, 3] for i in range(9)]).mean()
    assert M[0, 3] == pytest.approx(fwd, abs=0.001)
    turning = create("constant-velocity", {"speed": "1.0", "yaw_rate": "2.0"})
    M = inverse(turning.register(None, None).transformation)
    assert np.degrees(rotation_angle(M)) == pytest.approx(2.0)
    assert M[1, 0] > 0  # positive yaw turns left (+y)
    cv.reset()
    assert cv.step(Frame(0, np.zeros((1, 4), np.float32))) is None


def test_builtin_estimators_are_listed():
    names = available()
    for name in ("identity", "constant-velocity", "icp", "kiss-icp", "file"):
        assert name in names


def test_unknown_parameter_lists_valid_ones():
    with pytest.raises(InputError) as info:
        create("icp", {"voxel": "0.3"})
    message = str(info.value)
    assert "'voxel'" in message and "voxel_size" in message and "max_correspondence_distance" in message


def test_bad_parameter_values():
    with pytest.raises(InputError, match="invalid method='point-to-line': choose one of point-to-plane, point-to-point"):
        create("icp", {"method": "point-to-line"})
    with pytest.raises(InputError, match="invalid max_range='far': max_range must be a finite number > 0"):
        create("kiss-icp", {"max_range": "far"})
    with pytest.raises(InputError, match="unknown estimator 'icpp'.*icp"):
        create("icpp")
    with pytest.raises(InputError, match="max_correspondence_distance must be a finite number > 0"):
        create("icp", {"max_correspondence_distance": "0"})
    with pytest.raises(InputError, match="unknown sampling"):
        create("icp", {"input": "sampled", "sampling": "lots"})
    with pytest.raises(InputError, match="min_range < max_range"):
        create("kiss-icp", {"min_range": "50", "max_range": "20"})
    with pytest.raises(InputError, match="max_iterations must be an integer >= 1"):
        create("icp", {"max_iterations": "1.5"})
    with pytest.raises(InputError, match="deskew must be true or false"):
        create("kiss-icp", {"deskew": "maybe"})


@pytest.mark.parametrize("value", ["inf", "-inf", "nan"])
@pytest.mark.parametrize(("name", "key", "valid"), [
    ("icp", "voxel_size", "a finite number >= 0.01, <= 10"),
    ("icp", "max_correspondence_distance", "a finite number > 0, <= 100"),
    ("icp", "tolerance", "a finite number > 0, < 1"),
    ("kiss-icp", "max_range", "a finite number > 0, <= 1000"),
    ("kiss-icp", "voxel_size", "a finite number >= 0.25, <= 10 or none"),
    ("constant-velocity", "speed", "a finite number"),
])
def test_non_finite_parameters_are_refused_in_one_line(name, key, value, valid):
    with pytest.raises(InputError) as info:
        create(name, {key: value})
    message = str(info.value)
    assert "\n" not in message
    assert message == f"estimator {name!r}: invalid {key}={value!r}: {key} must be {valid}"


def test_one_configuration_from_strings_files_and_code(tmp_path):
    from kittiodom.config import build_config, read_params
    from kittiodom.estimators.icp import ICPConfig, ICPEstimator

    from_code = ICPConfig(voxel_size=0.5, method="point-to-point", max_iterations=30)
    from_strings = create("icp", {"voxel_size": "0.5", "method": "point-to-point", "max_iterations": "30"}).config
    (tmp_path / "p.json").write_text('{"voxel_size": 0.5, "method": "point-to-point", "max_iterations": 30}')
    (tmp_path / "p.toml").write_text('voxel_size = 0.5\nmethod = "point-to-point"\nmax_iterations = 30\n')
    from_json = create("icp", read_params(tmp_path / "p.json")).config
    from_toml = build_config(ICPConfig, read_params(tmp_path / "p.toml"))
    assert from_code == from_strings == from_json == from_toml
    assert ICPEstimator({"voxel_size": 0.5, "method": "point-to-point", "max_iterations": 30}).config == from_code
    # code is validated the same way, with the same one-line error
    with pytest.raises(InputError,
                       match=r"^ICPConfig: invalid voxel_size=inf: voxel_size must be a finite number >= 0.01, <= 10$"):
        ICPConfig(voxel_size=float("inf"))
    with pytest.raises(InputError, match="a parameter file holds one object"):
        (tmp_path / "list.json").write_text("[1, 2]")
        read_params(tmp_path / "list.json")
    with pytest.raises(InputError, match="unreadable parameter file"):
        (tmp_path / "bad.toml").write_text("voxel_size = = 1\n")
        read_params(tmp_path / "bad.toml")
    # configurations are frozen: what describe_config reports is what ran
    with pytest.raises(dataclasses.FrozenInstanceError):
        from_code.voxel_size = 1.0


def test_kiss_parameters_reach_the_pipeline():
    est = create("kiss-icp", {"max_range": "60", "deskew": "true", "voxel_size": "none"})
    kc = est.new_pipeline().config
    assert kc.data.max_range == 60.0 and kc.data.deskew is True
    assert kc.mapping.voxel_size == pytest.approx(0.6)  # kiss-icp's rule: max_range / 100


def test_icp_rejects_empty_overlap():
    est = create("icp", {"max_correspondence_distance": "0.5"})
    cloud = np.random.default_rng(0).uniform(-10, 10, size=(2000, 4)).astype(np.float32)
    far = cloud.copy()
    far[:, 0] += 1000.0
    with pytest.raises(ValueError, match="too few ICP correspondences within 0.5 m to register: 0 "):
        est.register(est.preprocess(cloud), est.preprocess(far))


def test_declared_capabilities():
    """Capabilities are class declarations, not discovered by calling methods."""
    from kittiodom.estimators import registry

    for name in ("identity", "constant-velocity", "icp", "kiss-icp"):
        assert registry.load(name).pairwise is True
    file = registry.load("file")
    assert issubclass(file, TrajectorySource) and not issubclass(file, Estimator)
    assert file.spec_param == "dir" and registry.load("icp").spec_param is None
    assert Estimator.spec_param is None and TrajectorySource.spec_param is None
    with pytest.raises(InputError, match="'icp' takes no argument after ':'"):
        create("icp:x")


class _NoRegister(Estimator):
    name = "test-no-register"


class _NoStep(Estimator):
    name = "test-no-step"
    pairwise = False


def test_inconsistent_declarations_are_refused_by_the_registry(monkeypatch):
    from kittiodom.estimators import registry

    assert "pairwise = True but does not implement register()" in _NoRegister.declaration_problem()
    assert "pairwise = False (a sequence pipeline) but does not implement step()" in _NoStep.declaration_problem()
    for cls in (_NoRegister, _NoStep):
        monkeypatch.setitem(registry.BUILTIN, cls.name, f"{__name__}:{cls.__name__}")
        with pytest.raises(InputError, match=f"estimator {cls.name!r} .* is inconsistent"):
            registry.load(cls.name)


def test_registration_result():
    T = np.eye(4)
    T[0, 3] = -1.0
    result = Registration(T.tolist(), fitness=np.float32(0.5), info={"k": 1})
    assert result.transformation.dtype == np.float64 and result.fitness == 0.5 and type(result.fitness) is float
    assert result.inlier_rmse is None and result.seconds is None
    with pytest.raises(ValueError, match="read-only"):
        result.transformation[0, 3] = 0.0
    T[0, 3] = 5.0  # a copy was taken
    assert result.transformation[0, 3] == -1.0
    with pytest.raises(ValueError, match="not 4x4"):
        Registration(np.eye(3))
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.fitness = 1.0


def test_kiss_icp_register_uses_init_as_prediction(seq00):
    """kiss-icp's first-pair threshold is wide; a guess of the motion must still be honoured, and a
    wrong guess (a 90° turn) must change the result, proving it reaches the pipeline."""
    source, target, T_gt = real_pair(seq00, 198)
    est = create("kiss-icp")
    src, tgt = est.preprocess(source), est.preprocess(target)
    good = est.register(src, tgt, init=T_gt).transformation
    assert errors(good, T_gt)[0] <= 0.05
    turn = np.eye(4)
    turn[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    assert errors(est.register(src, tgt, init=turn).transformation, T_gt)[0] > 0.5


def test_icp_sampled_input_is_the_papers_sampling(seq00):
    est = create("icp", {"input": "sampled", "sampling": "4k2k"})
    cloud = est.preprocess(seq00.scan(94))
    xyz = np.asarray(cloud.points)
    assert len(xyz) == 6000  # 4000 non-ground + 2000 ground
    assert np.abs(xyz[:, :2]).max() <= 50.0  # the ±50 m crop
    assert np.array_equal(xyz, np.asarray(est.preprocess(seq00.scan(94)).points))  # reproducible
