"""kill -9 at random moments, then rerun: the outputs must be those of an uninterrupted run.

For each of ``simulate``, ``prepare``, ``evaluate`` and ``train`` (tiny simulated inputs), this
script runs the command once without interruption (the reference), then ``--trials`` times:
starts it, sends SIGKILL to its whole process group (workers included) after a random delay
within the reference's duration, reruns the same command (``train`` with ``--resume``) and checks
the points below. The commands with worker processes (``--workers 2``: simulate, prepare,
evaluate) are killed a second way in each trial: SIGKILL to the main process alone, once its
workers run, as when the kernel's out-of-memory killer picks it; then also

- no worker process is alive :data:`ORPHAN_WAIT_S` seconds later (they end with their parent);

and for both ways:

- the rerun exits 0;
- the output holds the same files as the reference, byte-identical except the timestamps and
  durations listed in ``VOLATILE`` (also listed in README, "What each command guarantees");
  checkpoints are compared tensor by tensor, as ``torch.load`` reads them; evaluate's ``icp``
  figures within a relative 1e-9 (Open3D's multi-threaded ICP differs in the 12th digit between
  any two runs, interrupted or not);
- no temporary file is left anywhere (``*.tmp-*``, ``.*.lock``, ``.*.partial-*``, ``.*.old-*``).

    python scripts/kill_resume.py --trials 3 --seed 0      # ≈ 2-4 minutes on 2 cores

Prints one line per trial and a summary; exits 1 if any trial failed.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

VOLATILE = {
    "created",  # the provenance header of every record (manifest.json, run.json, simulation.json, ...): when written
    "command",  # the provenance header's command line: train's rerun has --resume, which it records as a fresh
    # run's when the killed run had finished no epoch
    "runtime_ms_per_frame", "fps",  # evaluate's metrics.json / metrics.csv / comparison.*: measured speed
    "step_s", "load_s",  # evaluate's NN_timings.csv: measured durations
    "timings",  # evaluate's .estimates/KEY/NN.json (kept for --reuse): the same durations
    "seconds", "best_seconds",  # train's metrics.csv, run.json and checkpoint histories: epoch durations
}
"""Fields that hold timestamps or measured durations: they differ between any two runs."""

TOLERANT = {"evaluate"}
"""Commands whose figures are compared within :data:`RTOL` (they run Open3D's ICP)."""

LEFTOVER_PATTERNS = ("*.tmp-*", ".*.lock", ".*.partial-*", ".*.old-*")

WITH_WORKERS = ("simulate", "prepare", "evaluate")
"""Commands run with ``--workers 2``: also killed in their main process alone."""
ORPHAN_WAIT_S = 10.0
"""Seconds the workers of a main process killed alone may take to end."""


def _env() -> dict:
    return {**os.environ, "KITTIODOM_NO_PROGRESS": "1", "MPLBACKEND": "Agg"}


def commands(data: Path) -> dict[str, tuple[list[str], list[str] | None]]:
    """name → (command run in a fresh folder writing ``out``, the rerun's command or None = the same)."""
    k = [sys.executable, "-m", "kittiodom"]
    sim, shards = data / "sim", data / "shards"
    train = [*k, "train", "--shards", str(shards), "--out", "out", "--preset", "tiny", "--epochs", "2",
             "--iterations", "2", "--batch-size", "2"]
    return {
        "simulate": ([*k, "simulate", "--out", "out", "--frames", "0:8", "--azimuth-steps", "400", "--workers", "2",
                      "--no-progress"], None),
        "prepare": ([*k, "prepare", "--dataset", str(sim), "--sequences", "00", "--sampling", "512+256",
                     "--workers", "2", "--max-shard-mb", "0.01", "--out", "out"], None),
        "evaluate": ([*k, "evaluate", "--estimator", "icp", "--estimator", "constant-velocity", "--dataset", str(sim),
                      "--sequences", "00", "--workers", "2", "--quiet", "--out", "out"], None),
        "train": (train, [*train, "--resume"]),
    }


def _strip(value):
    if isinstance(value, dict):
        return {k: _strip(v) for k, v in value.items() if k not in VOLATILE}
    if isinstance(value, (list, tuple)):
        return [_strip(v) for v in value]
    return value


def _same_tensors(a, b) -> bool:
    import torch

    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.shape == b.shape and \
            a.dtype == b.dtype and bool(torch.equal(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_tensors(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same_tensors(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _close(a, b) -> bool:
    """Equal structure, strings and integers; floats within :data:`RTOL`."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, (int, float)) and isinstance(b, (int, float)) and math.isclose(a, b, rel_tol=RTOL,
                                                                                              abs_tol=ATOL)
    return a == b


def _numbers(text: str) -> list:
    out = []
    for token in text.replace(",", " ").split():
        try:
            out.append(float(token))
        except ValueError:
            out.append(token)
    return out


RTOL = 1e-9
"""How close the figures of ``icp`` runs must be: Open3D's multi-threaded reductions make them
differ in the 12th digit between any two runs (docs: README, "What each command guarantees")."""
ATOL = 1e-9
"""The same in absolute terms (metres, degrees): a rotation error is an arccosine, which turns a
12th-digit difference of a pose into one of about 1e-10° on an angle of a few hundredths of a degree."""


def same_file(a: Path, b: Path, tolerant: bool = False) -> str | None:
    """``"identical"`` if two output files agree, :data:`VOLATILE` fields aside; with ``tolerant``,
    ``"close"`` if their numbers agree within :data:`RTOL`; ``None`` otherwise."""
    if a.read_bytes() == b.read_bytes():
        return "identical"
    if a.suffix == ".json":
        ja, jb = _strip(json.loads(a.read_text())), _strip(json.loads(b.read_text()))
        return "identical" if ja == jb else ("close" if tolerant and _close(ja, jb) else None)
    if a.suffix == ".csv":
        def rows(p: Path):
            return [{k: v for k, v in r.items() if k not in VOLATILE} for r in csv.DictReader(io.StringIO(p.read_text()))]
        ra, rb = rows(a), rows(b)
        if ra == rb:
            return "identical"
        flat = [[_numbers(" ".join(r.values())) for r in rows_] for rows_ in (ra, rb)]
        return "close" if tolerant and _close(*flat) else None
    if a.suffix == ".pt":
        import torch

        pa, pb = (torch.load(p, weights_only=True) for p in (a, b))
        return "identical" if _same_tensors(_strip(pa), _strip(pb)) else None
    if tolerant and a.suffix == ".txt":
        return "close" if _close(_numbers(a.read_text()), _numbers(b.read_text())) else None
    return None


def files(folder: Path) -> dict[str, Path]:
    return {str(p.relative_to(folder)): p for p in sorted(folder.rglob("*")) if p.is_file()}


def leftovers(folder: Path) -> list[str]:
    return sorted({str(p.relative_to(folder)) for pattern in LEFTOVER_PATTERNS for p in folder.rglob(pattern)})


def _descendants(pid: int) -> list[tuple[int, str]]:
    """``(pid, start time)`` of every process below ``pid`` (from /proc; the start time tells a
    reused pid apart)."""
    parents: dict[int, list[tuple[int, str]]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents.setdefault(int(fields[1]), []).append((int(stat.parent.name), fields[19]))
    found, todo = [], [pid]
    while todo:
        children = parents.get(todo.pop(), [])
        found += children
        todo += [c for c, _ in children]
    return found


def _alive(process: tuple[int, str]) -> bool:
    """Whether the process ``(pid, start time)`` runs (a zombie does not)."""
    try:
        fields = Path(f"/proc/{process[0]}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return fields[0] != "Z" and fields[19] == process[1]


def run(cmd: list[str], cwd: Path, kill_after: float | None = None,
        parent_only: bool = False) -> tuple[int, float, str, list | None, float | None]:
    """Run ``cmd`` in ``cwd`` (its own process group); with ``kill_after`` SIGKILL the group then,
    or with ``parent_only`` the main process alone, once it has started its workers. Returns the
    exit code, the seconds, stderr, (``parent_only``) the processes below it still alive
    :data:`ORPHAN_WAIT_S` s after the kill (then killed) or None when it ended before the kill, and
    the second of the kill."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=cwd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    survivors, killed_at = None, None
    if kill_after is not None and parent_only:
        while proc.poll() is None and (len(_descendants(proc.pid)) < 3 or time.perf_counter() - t0 < kill_after):
            time.sleep(0.02)  # the resource tracker and two workers (or the fork server and a worker)
        below = _descendants(proc.pid)
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            killed_at = time.perf_counter() - t0
            proc.wait()
            deadline = time.monotonic() + ORPHAN_WAIT_S
            while time.monotonic() < deadline and any(_alive(p) for p in below):
                time.sleep(0.1)
            survivors = [p for p in below if _alive(p)]
            for p in survivors:
                os.kill(p[0], signal.SIGKILL)
    elif kill_after is not None:
        try:
            proc.wait(timeout=kill_after)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            killed_at = kill_after
    _, err = proc.communicate()
    return proc.returncode, time.perf_counter() - t0, err.decode(errors="replace").strip(), survivors, killed_at


def make_inputs(data: Path) -> None:
    """A tiny simulated sequence and its shards, the inputs of prepare / evaluate / train."""
    k = [sys.executable, "-m", "kittiodom"]
    for cmd in ([*k, "simulate", "--out", str(data / "sim"), "--frames", "0:8", "--azimuth-steps", "400",
                 "--workers", "1", "--no-progress"],
                [*k, "prepare", "--dataset", str(data / "sim"), "--sequences", "00", "--sampling", "512+256",
                 "--out", str(data / "shards")]):
        subprocess.run(cmd, check=True, env=_env(), stdout=subprocess.DEVNULL)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3, help="kills per command (default 3)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the kill moments (default 0)")
    ap.add_argument("--only", nargs="+", choices=("simulate", "prepare", "evaluate", "train"), help="these commands only")
    ap.add_argument("--keep", action="store_true", help="keep the work folder (printed)")
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    work = Path(tempfile.mkdtemp(prefix="kittiodom-kill-"))
    failures = 0
    try:
        make_inputs(work / "data")
        for name, (cmd, rerun) in commands(work / "data").items():
            if args.only and name not in args.only:
                continue
            ref = work / name / "ref"
            ref.mkdir(parents=True)
            code, seconds, err, _, _ = run(cmd, ref)
            if code != 0:
                print(f"{name}: reference run failed ({code}): {err}")
                return 1
            expected = files(ref / "out")
            ways = ("group", "parent") if name in WITH_WORKERS else ("group",)
            for trial, way in ((t, w) for t in range(args.trials) for w in ways):
                folder = work / name / f"trial{trial}-{way}"
                folder.mkdir()
                delay = rng.uniform(0.05, 0.95) * seconds
                killed_code, _, _, survivors, killed_at = run(cmd, folder, kill_after=delay, parent_only=way == "parent")
                killed = killed_code == -signal.SIGKILL
                code, _, err, _, _ = run(rerun or cmd, folder)
                got = files(folder / "out") if (folder / "out").is_dir() else {}
                problems = []
                if survivors:
                    problems.append(f"{len(survivors)} worker process(es) alive {ORPHAN_WAIT_S:g} s after the main "
                                    "process was killed")
                if code != 0:
                    problems.append(f"rerun exit {code}: {err[-300:]}")
                if set(got) != set(expected):
                    problems.append(f"files differ: missing {sorted(set(expected) - set(got))[:5]}, "
                                    f"extra {sorted(set(got) - set(expected))[:5]}")
                verdicts = {rel: same_file(got[rel], expected[rel], tolerant=name in TOLERANT)
                            for rel in sorted(set(got) & set(expected))}
                differing = [rel for rel, v in verdicts.items() if v is None]
                close = [rel for rel, v in verdicts.items() if v == "close"]
                if differing:
                    problems.append(f"content differs: {differing[:5]}")
                left = leftovers(folder)
                if left:
                    problems.append(f"leftovers: {left[:5]}")
                failures += bool(problems)
                state = "killed" if killed else f"finished before the kill (exit {killed_code})"
                target = "the main process alone" if way == "parent" else "the process group"
                ended = ((f", {len(survivors)} worker(s) left" if survivors else ", no worker left")
                         if survivors is not None else "")
                moment = delay if killed_at is None else killed_at
                print(f"{name:<8} trial {trial}: kill -9 of {target} at {moment:5.2f} s of {seconds:5.2f} s "
                      f"({state}{ended}); {len(got)} files: " + ("; ".join(problems) if problems else
                                                                 (f"identical ({len(close)} icp file(s) within "
                                                                  f"{RTOL:g}: {', '.join(close[:3])})" if close
                                                                  else "identical") + ", no leftovers"),
                      flush=True)
        print(f"{'FAILED' if failures else 'OK'}: {failures} failed trial(s)")
        return 1 if failures else 0
    finally:
        if args.keep:
            print(f"work folder: {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
