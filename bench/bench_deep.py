"""Speed and memory of the deep odometry model: forward and training step per pair, old and new layers.

    python bench/bench_deep.py                     # paper and small presets, CPU, batch 4, 2 threads
    python bench/bench_deep.py --device cuda --batch 1 8 16 --amp   # see bench/bench_deep_cuda.sh

For every preset, mode (``forward``, ``step`` = one training step) and batch it times two
implementations of the same network (``kittiodom.estimators.deep.layers``):

- ``torch`` (old): the layers' direct definitions, ``tests/deep_reference.py`` (ball query and
  kNN by float32 distance matrices, concatenated group features) with batch norm as trained;
- ``auto`` (new): the CPU index selection (KD-tree ball query / kNN, bucket FPS), first MLP
  layer per point, both frames in one pass; for ``forward`` the network as a loaded checkpoint
  is used for inference (batch norm folded, ``fold_batchnorm``).

Inputs are the real KITTI scans of ``tests/data`` (sequence 00, frames 94/95), sampled like
``kittiodom prepare`` (8k4k for paper, 2k+1k for small). Each measurement runs in its own process
so that peak memory (CPU: the process's peak RSS minus its RSS before the model ran; CUDA:
``torch.cuda.max_memory_allocated``) belongs to it alone. Times are medians over ``--repeats``
after one warm-up; ``anchor`` is a 2048³ float32 matrix product timed in the same process right
before each of them (median of as many), and ``/anchor`` divides the time per pair by it, so runs
on different or busy machines compare. ``old/new`` is the old ``/anchor`` over the new one.

Training steps on CPU (``step``, ``step-planned``, ``refine-step``) run with the allocator setting
the trainers use (:func:`~kittiodom.estimators.deep.runtime.keep_freed_memory`); ``--malloc
default`` times them without it.

Mode ``plan`` times the network's index selection alone (:meth:`OdometryNet.plan`: FPS, ball
queries, kNN; weight-independent), ``step-planned`` a training step given that plan, as
``kittiodom train`` runs it on CPU: the trainer computes the next batch's plan in a background
thread while this batch's step runs.

    python bench/bench_deep.py --modes forward step plan step-planned --backends auto --threads 1

``--every-slot`` runs set abstraction on every slot of its balls, a sparse ball's copies of its
first member included, as before it ran on the distinct members only (the same network, for a
comparison of the two).

With ``--alternate`` every mode but ``forward`` is timed alternately with the preset's forward
pass in its own process (anchor, the mode, the forward pass, in every round), and ``x fwd`` is the
median of the rounds' ratios with their range. Across processes the same measurement varies by
±15 % on a shared machine (the anchor too), so a ratio of two processes' medians is noisier than
the ratio of neighbouring runs. In the step processes the forward pass runs with the trainers'
allocator setting, which does not change its speed (at most the spread between processes).

    python bench/bench_deep.py --modes forward step-planned --backends auto --alternate --repeats 9

Modes ``refine`` and ``refine-step`` time the fine-level refinement
(:mod:`kittiodom.estimators.deep.refine`, an extension) on the preset's clouds: ``refine`` is its
inference cost per frame (the new frame's normals and one refinement of 3 Gauss–Newton steps, in
float64 as ``deep`` runs it), ``refine-step`` one training step per pair (float32, as
``train-refine``); ``x fwd`` divides them by the preset's ``forward`` (iteration 1's inference).

    python bench/bench_deep.py --preset small --modes forward refine refine-step --backends auto
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCANS = ROOT / "tests" / "data" / "kitti" / "sequences" / "00" / "velodyne"
SAMPLING_OF = {"paper": "8k4k", "4k2k": "4k2k", "6k": "6k", "small": "2k+1k", "tiny": "400+200"}
BACKENDS = {"torch": "old", "auto": "new"}


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _clouds(preset: str, batch: int):
    import numpy as np
    import torch

    from kittiodom.kitti import read_scan
    from kittiodom.sampling import SamplingConfig, sample_frame

    cfg = SamplingConfig.parse(SAMPLING_OF[preset])
    frames = [sample_frame(read_scan(SCANS / f"{f:06d}.bin"), cfg, seed=0) for f in (94, 95)]
    out = []
    for part in ("nonground", "ground"):
        for fr in frames:
            a = getattr(fr, part)
            out.append(torch.from_numpy(np.repeat(a[None], batch, 0)))
    sng, tng, sg, tg = out
    return [sng, sg, tng, tg]


def _sync(device):
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize()


def _once(fn, device) -> float:
    _sync(device)
    t = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - t


def _timed(fn, device, repeats: int, a, b) -> tuple[float, float]:
    """Median seconds of ``fn`` and of the anchor ``a @ b`` over ``repeats`` rounds after a warm-up,
    each round timing the anchor right before ``fn`` (both see the same machine load)."""
    anchor, times = [], []
    for i in range(repeats + 1):
        anchor.append(_once(lambda: a @ b, device))
        times.append(_once(fn, device))
        if i == 0:
            anchor, times = [], []
    return statistics.median(times), statistics.median(anchor)


def _alternated(fn, forward, device, repeats: int, a, b) -> tuple[float, float, list[float]]:
    """As :func:`_timed` for ``fn``, with ``forward`` timed right after it in every round: also
    each round's ``fn`` time over its ``forward`` time (the same process, the same minute)."""
    anchor, times, ratios = [], [], []
    for i in range(repeats + 1):
        anchor.append(_once(lambda: a @ b, device))
        times.append(_once(fn, device))
        ratios.append(times[-1] / _once(forward, device))
        if i == 0:
            anchor, times, ratios = [], [], []
    return statistics.median(times), statistics.median(anchor), ratios


def measure(
    preset: str, mode: str, batch: int, device_name: str, repeats: int, amp: bool, threads: int, backend: str = "auto",
    malloc: str = "kept", alternate: bool = False,
) -> dict:
    """One measurement in this process (see the module docstring); ``alternate``: see ``--alternate``."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    from kittiodom.estimators.deep.config import preset as get_preset
    from kittiodom.estimators.deep.loss import UncertaintyLoss
    from kittiodom.estimators.deep.model import OdometryNet
    from kittiodom.estimators.deep.runtime import fold_batchnorm, keep_freed_memory

    device = torch.device(device_name)
    kept = malloc == "kept" and device.type == "cpu" and mode in ("step", "step-planned", "refine-step")
    if kept:
        kept = keep_freed_memory()  # as kittiodom train and train-refine do on CPU
    clouds = [c.to(device) for c in _clouds(preset, batch)]
    a, b = torch.randn(2048, 2048, device=device), torch.randn(2048, 2048, device=device)
    torch.manual_seed(0)
    net = OdometryNet(get_preset(preset)).to(device)
    if backend == "torch":
        sys.path.insert(0, str(ROOT / "tests"))
        from deep_reference import use_reference

        use_reference(net)
    crit = UncertaintyLoss("comp").to(device)
    opt = torch.optim.Adam(list(net.parameters()) + list(crit.parameters()), lr=1e-3)
    use_amp = amp and device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    target = torch.zeros(batch, 3, device=device)
    base_rss = _rss_mb()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        base_gpu = torch.cuda.memory_allocated()
    inference = fold_batchnorm(net) if backend == "auto" else net.eval()

    def forward():
        with torch.no_grad(), torch.autocast(device.type, dtype=torch.float16, enabled=use_amp):
            inference(*clouds)

    plan = net.plan(*clouds) if mode == "step-planned" else None

    def step():
        net.train()
        with torch.autocast(device.type, dtype=torch.float16, enabled=use_amp):
            rot, trans = net(*clouds, plan=plan)
        loss, _ = crit(rot, trans, target, target)
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()

    iteration1 = forward
    if mode.startswith("refine"):
        forward, step = _refinement(clouds, device)
    if mode == "plan":
        forward = lambda: net.plan(*clouds)  # noqa: E731
    timed = forward if mode in ("forward", "refine", "plan") else step
    rounds = None
    if alternate and mode != "forward":
        seconds, anchor, rounds = _alternated(timed, iteration1, device, repeats, a, b)
    else:
        seconds, anchor = _timed(timed, device, repeats, a, b)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - base_rss
    result = {
        "preset": preset, "mode": mode, "backend": backend, "batch": batch, "device": device_name, "amp": use_amp,
        "threads": torch.get_num_threads(), "repeats": repeats, "seconds_per_batch": seconds,
        "seconds_per_pair": seconds / batch, "anchor_seconds": anchor, "per_pair_over_anchor": seconds / batch / anchor,
        "peak_cpu_mb": round(max(peak, 0.0), 1), "freed_memory_kept": kept,
    }
    if rounds is not None:
        result["over_forward_rounds"] = rounds
    if device.type == "cuda":
        result["peak_gpu_mb"] = round((torch.cuda.max_memory_allocated() - base_gpu) / 2**20, 1)
        result["gpu"] = torch.cuda.get_device_name(device)
    return result


def _refinement(clouds, device):
    """The refinement's inference per frame and training step per batch on ``clouds``."""
    import torch

    from kittiodom.estimators.deep.refine import Refiner
    from kittiodom.estimators.deep.refine_train import RefineTrainConfig, perturbation, pose_errors

    sng, sg, tng, tg = clouds
    src, tgt = torch.cat([sng, sg], 1), torch.cat([tng, tg], 1)
    model = Refiner().to(device)
    B = src.shape[0]
    src64, tgt64 = src.double(), tgt.double()
    model64 = Refiner().to(device).double()
    cached = model64.prepare(src64)  # the previous frame's, prepared when it was the target
    start = torch.eye(4, dtype=torch.float64, device=device).expand(B, 4, 4)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    config = RefineTrainConfig()
    generator = torch.Generator().manual_seed(0)

    def forward():
        with torch.no_grad():
            model64(src64, model64.prepare(tgt64), start, source_normals=cached.normals)

    def step():
        truth = start.clone()
        out = model(src, tgt, (perturbation(B, config, generator).to(device) @ truth).float())
        angle, trans = pose_errors(out.T.double(), truth)
        loss = (angle / 1e-3 + trans / 0.02).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return forward, step


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", nargs="+", default=["paper", "small"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch", type=int, nargs="+", default=[4])
    p.add_argument("--modes", nargs="+", default=["forward", "step"],
                   choices=("forward", "step", "plan", "step-planned", "refine", "refine-step"))
    p.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=list(BACKENDS),
                   help="torch: the previous layers (old); auto: the current ones (new)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--amp", action="store_true", help="float16 autocast on CUDA")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (0: torch's default)")
    p.add_argument("--malloc", default="kept", choices=("kept", "default"),
                   help="CPU training steps: with the trainers' allocator setting (kept) or glibc's default")
    p.add_argument("--alternate", action="store_true",
                   help="time every mode but forward alternately with the preset's forward pass in its process, "
                        "and give x fwd as the median of the rounds' ratios (with their range)")
    p.add_argument("--every-slot", action="store_true",
                   help="set abstraction on every slot of its balls, copies included (before distinct members)")
    p.add_argument("--json", default=None, help="also write the results here")
    p.add_argument("--one", nargs=3, metavar=("MODE", "BATCH", "BACKEND"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one:
        if args.every_slot:
            from kittiodom.estimators.deep.layers import SetAbstraction

            SetAbstraction.distinct_members = False
        print(json.dumps(measure(args.preset[0], args.one[0], int(args.one[1]), args.device, args.repeats, args.amp,
                                 args.threads, args.one[2], args.malloc, args.alternate)))
        return 0
    results = []
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    for preset in args.preset:
        for batch in args.batch:
            for mode in args.modes:
                for backend in args.backends:
                    if (mode.startswith("refine") or mode in ("plan", "step-planned")) and backend != "auto":
                        continue  # the refinement and the plan have one implementation
                    cmd = [sys.executable, __file__, "--preset", preset, "--device", args.device, "--repeats",
                           str(args.repeats), "--threads", str(args.threads), "--malloc", args.malloc,
                           "--one", mode, str(batch), backend]
                    cmd += ["--amp"] * args.amp + ["--alternate"] * args.alternate + ["--every-slot"] * args.every_slot
                    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
                    if out.returncode != 0:
                        print(out.stderr, file=sys.stderr)
                        return out.returncode
                    results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    ratio = {(r["preset"], r["mode"], r["batch"], r["backend"]): r["per_pair_over_anchor"] for r in results}
    print(f"{'preset':<7} {'device':<6} {'mode':<11} {'layers':<10} {'batch':>5} {'s/pair':>8} {'/anchor':>8} "
          f"{'old/new':>8} {'x fwd':>6} {'peak CPU MB':>12} {'peak GPU MB':>12}")
    for r in results:
        old = ratio.get((r["preset"], r["mode"], r["batch"], "torch"))
        speedup = f"{old / r['per_pair_over_anchor']:.1f}x" if r["backend"] == "auto" and old else ""
        fwd = ratio.get((r["preset"], "forward", r["batch"], "auto"))
        vs_fwd = f"{r['per_pair_over_anchor'] / fwd:.2f}" if fwd and r["mode"] != "forward" else ""
        if "over_forward_rounds" in r:
            rounds = r["over_forward_rounds"]
            vs_fwd = f"{statistics.median(rounds):.2f} ({min(rounds):.2f}-{max(rounds):.2f})"
        print(f"{r['preset']:<7} {r['device']:<6} {r['mode']:<11} {BACKENDS[r['backend']] + ' ' + r['backend']:<10} "
              f"{r['batch']:>5} {r['seconds_per_pair']:>8.3f} {r['per_pair_over_anchor']:>8.2f} {speedup:>8} "
              f"{vs_fwd:>6} {r['peak_cpu_mb']:>12.1f} {r.get('peak_gpu_mb', float('nan')):>12.1f}")
    anchors = [r["anchor_seconds"] for r in results]
    print(f"anchor: 2048^3 float32 matmul {statistics.median(anchors) * 1e3:.1f} ms (median over processes, range "
          f"{min(anchors) * 1e3:.1f}-{max(anchors) * 1e3:.1f}); threads {results[0]['threads']}; each time is the "
          f"median of only {args.repeats} runs after a warm-up (few, as the machine may be shared: figures are noisy)")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
