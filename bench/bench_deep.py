"""Speed and memory of the deep odometry model: forward and training step per pair, peak memory.

    python bench/bench_deep.py                          # paper preset, CPU, batch 1 and 4
    python bench/bench_deep.py --device cuda --batch 1 8 16 --amp   # see bench/bench_deep_cuda.sh

Inputs are the real KITTI scans of ``tests/data`` (sequence 00, frames 94/95), sampled 8k4k like
``kittiodom prepare`` (or 4k2k / 6k to match the preset). Each measurement runs in its own
process so that peak memory (CPU: the process's peak RSS minus its RSS before the model ran;
CUDA: ``torch.cuda.max_memory_allocated``) belongs to it alone. Times are medians over
``--repeats`` after one warm-up; ``anchor`` is a 2048³ float32 matrix product timed in the same
process, and ``/anchor`` ratios let runs on different (or busy) machines be compared.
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
SAMPLING_OF = {"paper": "8k4k", "8k4k": "8k4k", "4k2k": "4k2k", "6k": "6k", "small": "2k+1k", "tiny": "400+200"}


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


def _anchor(device, repeats: int) -> float:
    import torch

    a = torch.randn(2048, 2048, device=device)
    b = torch.randn(2048, 2048, device=device)
    times = []
    for _ in range(repeats + 1):
        _sync(device)
        t = time.perf_counter()
        a @ b
        _sync(device)
        times.append(time.perf_counter() - t)
    return statistics.median(times[1:])


def measure(preset: str, mode: str, batch: int, device_name: str, repeats: int, amp: bool, threads: int) -> dict:
    """One measurement in this process (see the module docstring)."""
    import torch

    from kittiodom.estimators.deep.config import preset as get_preset
    from kittiodom.estimators.deep.loss import UncertaintyLoss
    from kittiodom.estimators.deep.model import OdometryNet

    if threads:
        torch.set_num_threads(threads)
    device = torch.device(device_name)
    clouds = [c.to(device) for c in _clouds(preset, batch)]
    anchor = _anchor(device, repeats)
    torch.manual_seed(0)
    net = OdometryNet(get_preset(preset)).to(device)
    crit = UncertaintyLoss("comp").to(device)
    opt = torch.optim.Adam(list(net.parameters()) + list(crit.parameters()), lr=1e-3)
    use_amp = amp and device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    target = torch.zeros(batch, 3, device=device)
    base_rss = _rss_mb()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        base_gpu = torch.cuda.memory_allocated()

    def forward():
        net.eval()
        with torch.no_grad(), torch.autocast(device.type, dtype=torch.float16, enabled=use_amp):
            net(*clouds)

    def step():
        net.train()
        with torch.autocast(device.type, dtype=torch.float16, enabled=use_amp):
            rot, trans = net(*clouds)
        loss, _ = crit(rot, trans, target, target)
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()

    fn = forward if mode == "forward" else step
    times = []
    for _ in range(repeats + 1):
        _sync(device)
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    seconds = statistics.median(times[1:])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - base_rss
    result = {
        "preset": preset, "mode": mode, "batch": batch, "device": device_name, "amp": use_amp,
        "threads": torch.get_num_threads(), "seconds_per_batch": seconds, "seconds_per_pair": seconds / batch,
        "anchor_seconds": anchor, "per_pair_over_anchor": seconds / batch / anchor,
        "peak_cpu_mb": round(max(peak, 0.0), 1),
    }
    if device.type == "cuda":
        result["peak_gpu_mb"] = round((torch.cuda.max_memory_allocated() - base_gpu) / 2**20, 1)
        result["gpu"] = torch.cuda.get_device_name(device)
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="paper")
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch", type=int, nargs="+", default=[1, 4])
    p.add_argument("--modes", nargs="+", default=["forward", "step"], choices=("forward", "step"))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--amp", action="store_true", help="float16 autocast on CUDA")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the results here")
    p.add_argument("--one", nargs=2, metavar=("MODE", "BATCH"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one:
        print(json.dumps(measure(args.preset, args.one[0], int(args.one[1]), args.device, args.repeats, args.amp,
                                 args.threads)))
        return 0
    results = []
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    for batch in args.batch:
        for mode in args.modes:
            cmd = [sys.executable, __file__, "--preset", args.preset, "--device", args.device, "--repeats",
                   str(args.repeats), "--threads", str(args.threads), "--one", mode, str(batch)]
            if args.amp:
                cmd.append("--amp")
            out = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if out.returncode != 0:
                print(out.stderr, file=sys.stderr)
                return out.returncode
            results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"{'preset':<7} {'device':<6} {'mode':<8} {'batch':>5} {'s/pair':>9} {'/anchor':>8} {'peak CPU MB':>12} "
          f"{'peak GPU MB':>12}")
    for r in results:
        print(f"{r['preset']:<7} {r['device']:<6} {r['mode']:<8} {r['batch']:>5} {r['seconds_per_pair']:>9.4f} "
              f"{r['per_pair_over_anchor']:>8.1f} {r['peak_cpu_mb']:>12.1f} {r.get('peak_gpu_mb', float('nan')):>12.1f}")
    print(f"anchor: 2048^3 float32 matmul {results[0]['anchor_seconds'] * 1e3:.1f} ms; threads {results[0]['threads']}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
