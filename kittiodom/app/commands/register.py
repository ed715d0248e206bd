"""``kittiodom register``: register two scans with any estimator and print ``T``.

``T`` (4x4, in the scans' frame) maps SOURCE points onto TARGET: ``x_target = T · x_source``.
For KITTI frames i → i+1 that is the label ``T_{i,i+1}`` (the inverse of the ego-motion).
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
    parser.add_argument("--init", metavar="FILE",
                        help="initial guess of T: a 4x4 or 3x4 matrix, or 12 numbers on one line (KITTI)")
    parser.add_argument("--json", action="store_true",
                        help="print a JSON object (T, translation, rotation_deg, fitness, seconds)")


def parse_params(items: list[str]) -> dict[str, str]:
    """``["k=v", ...]`` → ``{"k": "v"}``."""
    from kittiodom.errors import InputError

    params: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--param {item!r}: expected KEY=VALUE")
        params[key.strip()] = value.strip()
    return params


def read_points(path: str):
    """(N, 4) float32 ``x y z reflectance`` from a KITTI ``.bin``, ``.ply`` or ``.pcd`` file (reflectance 0 for ply/pcd)."""
    from pathlib import Path

    import numpy as np

    from kittiodom import kitti
    from kittiodom.errors import InputError

    p = Path(path)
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
    if not np.isfinite(points[:, :3]).all():
        raise InputError("scan holds non-finite coordinates", p)
    return points


def read_matrix(path: str):
    """A rigid 4x4 from a text file: 4x4, 3x4, or one line of 12 numbers (KITTI pose format)."""
    from pathlib import Path

    import numpy as np

    from kittiodom.errors import InputError
    from kittiodom.transforms import is_rigid

    p = Path(path)
    if not p.is_file():
        raise InputError("initial guess file not found", p)
    try:
        values = np.array(p.read_text().split(), dtype=np.float64)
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


def register_pair(estimator, source, target, init=None):
    """``T`` of ``estimator`` for raw (N, 4) scans: :meth:`register`, or two :meth:`step` calls for
    pipelines without pairwise registration (these ignore ``init``)."""
    from kittiodom.estimators.base import Frame

    try:
        return estimator.register(estimator.preprocess(source), estimator.preprocess(target), init=init)
    except NotImplementedError:
        estimator.reset()
        estimator.step(Frame(0, source, 0.0))
        return estimator.step(Frame(1, target, 0.1))


def run(args: argparse.Namespace) -> int:
    import json
    import time

    import numpy as np

    from kittiodom.errors import InputError, KittiodomError
    from kittiodom.estimators.registry import create
    from kittiodom.estimators.runner import check_transform
    from kittiodom.transforms import rotation_angle

    estimator = create(args.estimator, parse_params(args.param))
    if getattr(estimator, "input_kind", "raw") == "none":
        raise InputError(f"estimator {estimator.name!r} reads no scans and cannot register a pair")
    init = read_matrix(args.init) if args.init else None
    source = read_points(args.source)
    target = read_points(args.target)
    t0 = time.perf_counter()
    try:
        T = check_transform(register_pair(estimator, source, target, init))
    except KittiodomError:
        raise
    except Exception as exc:
        raise KittiodomError(f"estimator {estimator.name!r} failed on {args.source} -> {args.target}: {exc}") from exc
    seconds = time.perf_counter() - t0
    info = dict(getattr(estimator, "last_info", {}) or {})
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
            "fitness": info.get("fitness"),
            "inlier_rmse": info.get("inlier_rmse"),
            "seconds": seconds,
        }
        print(json.dumps(out, indent=2))
    else:
        for row in T:
            print(" ".join(f"{v: .9f}" for v in row))
    return 0
