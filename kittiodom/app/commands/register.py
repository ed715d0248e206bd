"""``kittiodom register``: register two scans with any pairwise estimator and print ``T``.

``T`` (4x4, in the scans' frame) maps SOURCE points onto TARGET: ``x_target = T · x_source``.
For KITTI frames i → i+1 that is the label ``T_{i,i+1}`` (the inverse of the ego-motion).
Sequence pipelines (``pairwise = False``, e.g. ``genz-icp``, ``deep-temporal``) and trajectory sources
(``file``) are refused with the reason.
"""

from __future__ import annotations

import argparse

HELP = "register two scans (KITTI .bin, .ply, .pcd) with an estimator and print the 4x4 T mapping SOURCE onto TARGET"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", metavar="SOURCE", help="scan to move: KITTI .bin, .ply or .pcd")
    parser.add_argument("target", metavar="TARGET", help="scan to align it to: KITTI .bin, .ply or .pcd")
    parser.add_argument("--estimator", default="icp", metavar="NAME",
                        help="estimator name (see `kittiodom estimators`; default: icp)")
    parser.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                        help="estimator parameter, repeatable (see `kittiodom estimators --verbose`)")
    parser.add_argument("--params", metavar="FILE",
                        help="estimator parameters from a JSON object or TOML table (--param overrides them)")
    parser.add_argument("--init", metavar="FILE",
                        help="initial guess of T: a 4x4 or 3x4 matrix, 12 numbers on one line (KITTI), or "
                             "the output of register --json")
    parser.add_argument("--json", action="store_true",
                        help="print a JSON object (T, translation, rotation_deg, seconds; fitness, inlier_rmse, info "
                             "where the estimator has them)")


def read_points(path: str):
    """(N, 4) float32 ``x y z reflectance`` from a KITTI ``.bin``, ``.ply`` or ``.pcd`` file (reflectance 0 for ply/pcd)."""
    from pathlib import Path

    import numpy as np

    from kittiodom import kitti
    from kittiodom.errors import InputError

    p = Path(path)
    if p.is_dir():
        raise InputError("is a folder, not a scan file (give one .bin, .ply or .pcd file)", p)
    if not p.is_file():
        raise InputError("scan not found", p)
    suffix = p.suffix.lower()
    if suffix == ".bin":
        points = kitti.read_scan(p)
    elif suffix in (".ply", ".pcd"):
        import open3d as o3d

        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            cloud = o3d.io.read_point_cloud(str(p), format=suffix[1:])
        xyz = np.asarray(cloud.points)
        points = np.zeros((len(xyz), 4), np.float32)
        points[:, :3] = xyz
    else:
        raise InputError(f"unsupported scan format {suffix or '(none)'!r}: use .bin (KITTI), .ply or .pcd", p)
    if len(points) == 0:
        raise InputError(f"scan holds no point (empty, or not a valid {suffix[1:]} file)", p)
    kitti.check_scan(points, p)
    return points


def read_matrix(path: str):
    """A rigid 4x4 from a text file: 4x4, 3x4, one line of 12 numbers (KITTI pose format), or the
    JSON that ``kittiodom register --json`` prints."""
    import json
    from pathlib import Path

    import numpy as np

    from kittiodom.errors import InputError
    from kittiodom.transforms import is_rigid

    p = Path(path)
    if not p.is_file():
        raise InputError("not a file (a folder)" if p.is_dir() else "initial guess file not found", p)
    text = p.read_text()
    if text.lstrip().startswith("{"):  # the output of `kittiodom register --json`
        try:
            text = " ".join(str(v) for row in json.loads(text)["T"] for v in row)
        except (ValueError, KeyError, TypeError):
            raise InputError("initial guess: a JSON file must be `kittiodom register --json` output (with \"T\")",
                             p) from None
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise InputError("initial guess: expected numbers only", p) from None
    if values.size == 16:
        T = values.reshape(4, 4)
    elif values.size == 12:
        T = np.vstack([values.reshape(3, 4), [0.0, 0.0, 0.0, 1.0]])
    else:
        raise InputError(f"initial guess: expected 12 or 16 numbers, found {values.size}", p)
    if not bool(is_rigid(T)):
        raise InputError("initial guess is not a rigid transform", p)
    return T


def pairwise_estimator(spec: str, params: dict):
    """The estimator of ``spec``; :class:`InputError` (one line, with the reason) unless it registers pairs."""
    from kittiodom.errors import InputError
    from kittiodom.estimators.base import TrajectorySource
    from kittiodom.estimators.registry import create

    estimator = create(spec, params)
    if isinstance(estimator, TrajectorySource):
        raise InputError(f"{estimator.name!r} is a trajectory source (it reads stored trajectories, no scans): "
                         "it cannot register scans; choose an estimator (see `kittiodom estimators`)")
    if not estimator.pairwise:
        raise InputError(f"estimator {estimator.name!r} cannot register two independent scans: it is a sequence "
                         "pipeline (pairwise = False) whose estimates depend on the scans before them; run it on a "
                         "sequence with `kittiodom evaluate`")
    return estimator


def run(args: argparse.Namespace) -> int:
    import json
    import time

    import numpy as np

    from kittiodom.config import read_params
    from kittiodom.errors import KittiodomError, clean_message, interrupted
    from kittiodom.estimators.runner import check_transform
    from kittiodom.parsing import parse_key_values
    from kittiodom.provenance import jsonable
    from kittiodom.transforms import rotation_angle

    params = {**(read_params(args.params) if args.params else {}), **parse_key_values(args.param)}
    estimator = pairwise_estimator(args.estimator, params)
    init = read_matrix(args.init) if args.init else None
    source = read_points(args.source)
    target = read_points(args.target)
    t0 = time.perf_counter()
    try:
        result = estimator.register(estimator.preprocess(source), estimator.preprocess(target), init=init)
        T = check_transform(result.transformation)
    except (KittiodomError, ImportError):
        raise  # an ImportError: the command line names the missing package and its install command
    except Exception as exc:
        if interrupted(exc):
            raise KeyboardInterrupt from None
        raise KittiodomError(f"estimator {estimator.name!r} failed on {args.source} -> {args.target}: "
                             f"{clean_message(str(exc))}") from exc
    seconds = time.perf_counter() - t0
    if args.json:
        out = {
            "estimator": estimator.name,
            "params": estimator.describe_config(),
            "source": str(args.source),
            "target": str(args.target),
            "T": T.tolist(),
            "translation": T[:3, 3].tolist(),
            "translation_norm_m": float(np.linalg.norm(T[:3, 3])),
            "rotation_deg": float(np.degrees(rotation_angle(T))),
            "seconds": seconds,
        }
        if result.fitness is not None:
            out["fitness"] = result.fitness
        if result.inlier_rmse is not None:
            out["inlier_rmse"] = result.inlier_rmse
        if result.seconds is not None:
            out["registration_seconds"] = result.seconds
        if result.info:
            out["info"] = jsonable(result.info)
        print(json.dumps(out, indent=2))
    else:
        for row in T:
            print(" ".join(f"{v: .9f}" for v in row))
    return 0
