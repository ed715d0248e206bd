"""``kittiodom evaluate --reuse``: one estimator added to a finished comparison, with and without it.

    python bench/bench_evaluate_reuse.py                  # 4 rows of deep:pretrained + kiss-icp, 40 frames
    python bench/bench_evaluate_reuse.py --frames 80 --rounds 2

A first call evaluates the four rows of ``bench_evaluate_shared.py`` (the shipped model's network
alone, refined, levelled, ``deep+icp``) into a folder, copied once per variant; the timed calls add
``--estimator kiss-icp`` to the same request, once without ``--reuse`` (every row runs again) and
once with it (only kiss-icp runs). Same scans as ``bench_evaluate_shared.py`` (the real KITTI scans
of ``tests/data`` repeated to ``--frames``). Each round times the 2048³ float32 matmul anchor first
and prints both wall clocks in seconds and per anchor, and their ratio (start-up and model loading
included); the rows' trajectories of both calls are checked to be equal (the ICP rows within 1e-9).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from bench_evaluate_shared import ROWS, _anchor, _args, _root

ADDED = ["--estimator", "kiss-icp", "--label", "kiss-icp"]


def _evaluate(root: Path, out: Path, args: list[str]) -> float:
    from kittiodom.app.cli import main as cli

    t = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):  # its tables, warnings
        rc = cli(["evaluate", *args, "--dataset", str(root), "--sequences", "00", "--out", str(out), "--no-plots",
                  "--quiet"])
    if rc != 0:
        raise SystemExit(f"evaluate failed ({rc})")
    return time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=1)
    args = parser.parse_args(argv)
    os.environ["KITTIODOM_NO_PROGRESS"] = "1"
    import numpy as np

    from kittiodom import kitti

    rows = [a for label in ROWS for a in _args(label)]
    fresh_rel, reuse_rel = [], []
    with tempfile.TemporaryDirectory() as tmp:
        root = _root(Path(tmp) / "kitti", args.frames)
        finished = Path(tmp) / "finished"
        _evaluate(root, finished, rows)
        for r in range(args.rounds):
            fresh, reused = Path(tmp) / f"fresh{r}", Path(tmp) / f"reused{r}"
            shutil.copytree(finished, fresh)
            shutil.copytree(finished, reused)
            anchor = _anchor()
            fresh_s = _evaluate(root, fresh, rows + ADDED)
            reuse_s = _evaluate(root, reused, [*rows, *ADDED, "--reuse"])
            for label in [*ROWS, "kiss-icp"]:
                a, b = (kitti.read_poses(out / label / "00.txt").poses for out in (fresh, reused))
                if not np.allclose(a, b, rtol=0, atol=1e-9 if "icp" in label else 0):
                    raise SystemExit(f"round {r}: row {label} differs between the calls with and without --reuse")
            fresh_rel.append(fresh_s / anchor)
            reuse_rel.append(reuse_s / anchor)
            print(f"round {r}: anchor {anchor * 1e3:.0f} ms; without --reuse {fresh_s:.1f} s "
                  f"({fresh_s / anchor:.0f}x anchor), with --reuse {reuse_s:.1f} s ({reuse_s / anchor:.0f}x anchor): "
                  f"{fresh_s / reuse_s:.2f}x")
    ratio = statistics.median(fresh_rel) / statistics.median(reuse_rel)
    print(f"kiss-icp added to {len(ROWS)} finished rows, {args.frames} frames: --reuse {ratio:.2f}x faster "
          f"(medians over {args.rounds} round(s), per anchor)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
