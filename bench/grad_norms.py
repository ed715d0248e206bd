"""Gradient norms per label component on the deep model's trunk under three label scalings (issue 30).

    python bench/grad_norms.py                                   # shipped small model, iteration 1
    python bench/grad_norms.py --shards /tmp/r30/shards-train --batches 16 --batch-size 8 --seed 0

A measurement, no training: the network of one iteration of a run folder (default the shipped
``simkitti-v1-small``, iteration 1, batch norm not folded) sees a fixed, seeded set of pairs of a
shards folder (``--batches`` × ``--batch-size`` distinct pairs drawn with ``numpy.random.default_rng(seed)``),
in training mode by default (batch norm on batch statistics, dropout with a seeded mask: a
training step's forward pass; ``--eval-mode`` for the network as evaluated). On the same outputs
it evaluates the ``comp`` loss of ``estimators/deep/loss.py`` (``exp(−w_r)·‖Δr‖ + w_r +
exp(−w_t)·‖Δt‖ + w_t``, mean over the batch, every example kept) with the errors in three units:

- ``component``: each of ``[α, β, γ, tx, ty, tz]`` (roll, pitch, yaw about x, y, z of the velodyne
  frame; ``kittiodom.transforms.to_vector``) divided by its own standard deviation (today's, the
  paper's; the network's outputs are in these units);
- ``shared``: one standard deviation for the three angles and one for the translations
  (``LabelStats.shared``, ``--param normalization=shared``);
- ``natural``: radians and metres, no normalisation (this script only: ``Δ_nat = Δ_component · std``).

The trunk is every layer before the pose heads: the modules ``ground``, ``sa1``, ``sa2`` (set
abstractions), ``flow`` (flow embedding) and ``post`` (the last set abstraction), all their
parameters (the shared MLPs' ``Linear`` weights and batch norms' weights and biases); the two heads
and the loss's ``w`` are not counted. A component's gradient is the part of the loss's trunk
gradient that flows back through that output: the backward pass of the loss's derivative with
respect to the batch's outputs, kept in that output's column only; the six parts sum to the
loss's gradient. Within a group, a component's gradient does not depend on ``w``; the group
scales by ``exp(−w_g)``. Reported with ``w`` at its optimum for these errors (``w_g = log
mean‖Δg‖``, where the learned weights settle: every group's weighted term is then 1 on average),
which makes ``shared`` and ``natural`` identical (they differ by one factor per group); for
``component`` also with the checkpoint's learned ``w``, for the others also with ``w = 0`` (where a
training starts them; Adam moves each by about the learning rate per step).

Printed per loss and component: the trunk gradient's norm (mean over batches of each batch's,
and the norm of the batches' mean gradient), the component's share of the squared error of its
group and of all six; per loss: the correlation over pairs of the per-example loss (and of its
rotation term) with |yaw error|, and the share of the summed |yaw error| that OHEM's kept half
(``ceil(--keep · B)`` highest losses of each batch) holds (a random half: 50 %). Per component:
its RMS error (degrees, centimetres) and the correlation of |error| with |yaw error|. Per module:
each component's gradient norm under each loss.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_RUN = ROOT / "kittiodom" / "data" / "pretrained" / "simkitti-v1-small"
COMPONENTS = ("roll", "pitch", "yaw", "tx", "ty", "tz")
TRUNK = ("ground", "sa1", "sa2", "flow", "post")
LOSSES = ("component", "shared", "natural")
GROUP = np.array([0, 0, 0, 1, 1, 1])  # rotation, translation


def _batch(ds, indices):
    import torch

    pairs = [ds.pair(int(i)) for i in indices]
    return [torch.from_numpy(np.stack([getattr(p, k) for p in pairs])) for k in
            ("source_nonground", "source_ground", "target_nonground", "target_ground")]


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1])


def measure(args) -> dict:
    import torch

    from kittiodom.estimators.deep import checkpoint as ckpt
    from kittiodom.shards import ShardDataset

    torch.set_num_threads(args.threads)
    path = ckpt.iteration_dir(args.run, args.iteration) / "best.pt"
    payload = ckpt.load(path)
    net, codec = ckpt.build_model(payload, "cpu", path, fold=False)
    net.train(not args.eval_mode)
    if codec.kind != "euler" or args.iteration != 1:
        raise SystemExit("this measurement is for an euler iteration 1 (labels are the shards' own)")
    ckpt_w = payload["loss"]["w"].double().numpy()
    std = codec.stats.std
    factors = {"component": np.ones(6), "shared": std / codec.stats.shared().std, "natural": std}
    modules = {name: [p for p in getattr(net, name).parameters()] for name in TRUNK if getattr(net, name) is not None}
    params = [p for ps in modules.values() for p in ps]
    sizes = [sum(p.numel() for p in ps) for ps in modules.values()]

    ds = ShardDataset(args.shards)
    n = args.batches * args.batch_size
    if n > len(ds):
        raise SystemExit(f"{n} pairs asked, the shards hold {len(ds)}")
    chosen = np.random.default_rng(args.seed).choice(len(ds), n, replace=False)
    torch.manual_seed(args.seed)  # dropout masks

    # per loss: unweighted per-component trunk gradients per batch (module norms), summed gradients,
    # and group inner products for the total under any w
    comp_norms = {k: np.zeros((args.batches, 6, len(sizes))) for k in LOSSES}
    grad_sum = {k: torch.zeros(6, sum(sizes), dtype=torch.float64) for k in LOSSES}
    group_gram = {k: np.zeros((args.batches, 2, 2)) for k in LOSSES}
    errors = np.zeros((n, 6))  # component-normalised errors
    t0 = time.perf_counter()
    for b in range(args.batches):
        idx = chosen[b * args.batch_size:(b + 1) * args.batch_size]
        clouds = _batch(ds, idx)
        rot_t, trans_t = (torch.from_numpy(a) for a in codec.encode(ds.labels[idx]))
        rot, trans = net(*clouds)
        out = torch.cat([rot, trans], 1)
        d = (out.detach().double() - torch.cat([rot_t, trans_t], 1)).numpy()
        errors[b * args.batch_size:(b + 1) * args.batch_size] = d
        for k in LOSSES:
            dk = d * factors[k]
            norms = np.stack([np.linalg.norm(dk[:, :3], axis=1), np.linalg.norm(dk[:, 3:], axis=1)], 1)
            coef = factors[k] * dk / np.maximum(norms[:, GROUP], 1e-30) / len(idx)  # d(mean ‖Δg‖)/d(output)
            flat = []
            for c in range(6):
                g = torch.autograd.grad(out[:, c], params, grad_outputs=torch.from_numpy(coef[:, c]).float(),
                                        retain_graph=True, allow_unused=True)
                v = torch.cat([(gi if gi is not None else torch.zeros_like(p)).reshape(-1).double()
                               for gi, p in zip(g, params, strict=True)])
                comp_norms[k][b, c] = [float(part.norm()) for part in torch.split(v, sizes)]
                grad_sum[k][c] += v
                flat.append(v)
            groups = [sum(flat[:3]), sum(flat[3:])]
            group_gram[k][b] = [[float(gi @ gj) for gj in groups] for gi in groups]
        print(f"batch {b + 1}/{args.batches}: {time.perf_counter() - t0:.0f} s", flush=True)

    natural = errors * std
    yaw_deg = np.degrees(np.abs(natural[:, 2]))
    result = {
        "run": str(args.run), "iteration": args.iteration, "shards": str(args.shards), "pairs": n,
        "batches": args.batches, "batch_size": args.batch_size, "seed": args.seed,
        "mode": "eval" if args.eval_mode else "train", "trunk_modules": dict(zip(modules, sizes, strict=True)),
        "std": std.tolist(), "shared_std": codec.stats.shared().std.tolist(), "checkpoint_w": ckpt_w.tolist(),
        "seconds": round(time.perf_counter() - t0, 1),
        "rms_error": {c: float(np.sqrt(np.mean(natural[:, i] ** 2)) * (180 / math.pi if i < 3 else 100))
                      for i, c in enumerate(COMPONENTS)},
        "corr_abs_error_with_abs_yaw": {c: _corr(np.abs(natural[:, i]), yaw_deg) for i, c in enumerate(COMPONENTS)},
        "losses": {},
    }
    for k in LOSSES:
        dk = errors * factors[k]
        terms = np.stack([np.linalg.norm(dk[:, :3], axis=1), np.linalg.norm(dk[:, 3:], axis=1)], 1)
        w_opt = np.log(terms.mean(0))
        weightings = {"optimal": w_opt}
        if k == "component":
            weightings["checkpoint"] = ckpt_w
        else:
            weightings["zero"] = np.zeros(2)  # where a training from scratch starts its weights
        entry = {"w_optimal": w_opt.tolist(), "weightings": {}}
        sq = dk ** 2
        entry["share_sq_error"] = (sq.sum(0) / sq.sum()).tolist()
        entry["share_sq_error_in_group"] = [float(sq[:, c].sum() / sq[:, GROUP == GROUP[c]].sum()) for c in range(6)]
        entry["corr_rotation_term_with_abs_yaw"] = _corr(terms[:, 0], yaw_deg)
        for name, w in weightings.items():
            scale = np.exp(-w)[GROUP]
            norms = comp_norms[k] * scale[None, :, None]  # (batches, 6, modules)
            per_batch = np.sqrt((norms ** 2).sum(2))
            gram = group_gram[k] * np.outer(np.exp(-w), np.exp(-w))[None]
            total = np.sqrt(gram.sum((1, 2)))
            mean_grad = grad_sum[k] * torch.from_numpy(scale)[:, None] / args.batches
            loss = (np.exp(-w) * terms + w).sum(1)
            keep = max(1, math.ceil(args.keep * args.batch_size - 1e-9))
            kept = 0.0
            for b in range(args.batches):
                sl = slice(b * args.batch_size, (b + 1) * args.batch_size)
                top = np.argsort(-loss[sl], kind="stable")[:keep]
                kept += yaw_deg[sl][top].sum()
            oracle = sum(np.sort(yaw_deg[b * args.batch_size:(b + 1) * args.batch_size])[::-1][:keep].sum()
                         for b in range(args.batches))
            entry["weightings"][name] = {
                "w": np.asarray(w).tolist(),
                "grad_norm_mean": per_batch.mean(0).tolist(),
                "grad_norm_of_mean": [float(v.norm()) for v in mean_grad],
                "grad_norm_total_mean": float(total.mean()),
                "grad_norm_module_mean": {m: norms[:, :, j].mean(0).tolist() for j, m in enumerate(modules)},
                "corr_loss_with_abs_yaw": _corr(loss, yaw_deg),
                "ohem_kept_yaw_share": float(kept / yaw_deg.sum()),
                "ohem_oracle_yaw_share": float(oracle / yaw_deg.sum()),
            }
        result["losses"][k] = entry
    return result


def _table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


def report(r: dict) -> str:
    out = [f"{r['pairs']} pairs ({r['batches']} batches of {r['batch_size']}, seed {r['seed']}) of {r['shards']}, "
           f"{r['run']} iteration {r['iteration']}, {r['mode']} mode, {r['seconds']} s; trunk: "
           + ", ".join(f"{m} ({s} parameters)" for m, s in r["trunk_modules"].items())]
    out.append("std (rad, m): " + ", ".join(f"{c} {s:.4g}" for c, s in zip(COMPONENTS, r["std"], strict=True))
               + "; shared: angles " + f"{r['shared_std'][0]:.4g}, translations {r['shared_std'][3]:.4g}")
    out.append("")
    rows = []
    for k, e in r["losses"].items():
        for name, wt in e["weightings"].items():
            g = wt["grad_norm_mean"]
            for i, c in enumerate(COMPONENTS):
                rows.append([f"{k} ({name} w)", c, f"{g[i]:.3g}", f"{100 * g[i] / sum(g):.1f}",
                             f"{wt['grad_norm_of_mean'][i]:.3g}", f"{100 * e['share_sq_error_in_group'][i]:.1f}",
                             f"{100 * e['share_sq_error'][i]:.1f}"])
    out.append(_table(["loss", "component", "‖∇trunk‖ (mean)", "% of Σ‖∇‖", "‖mean ∇trunk‖",
                       "% sq. error of group", "% sq. error of all"], rows))
    out.append("")
    rows = []
    for k, e in r["losses"].items():
        for name, wt in e["weightings"].items():
            rows.append([f"{k} ({name} w)", " ".join(f"{x:.3f}" for x in wt["w"]), f"{wt['grad_norm_total_mean']:.3g}",
                         f"{wt['corr_loss_with_abs_yaw']:.3f}", f"{e['corr_rotation_term_with_abs_yaw']:.3f}",
                         f"{100 * wt['ohem_kept_yaw_share']:.1f}", f"{100 * wt['ohem_oracle_yaw_share']:.1f}"])
    out.append(_table(["loss", "w (rot, trans)", "‖∇trunk‖ total", "corr(loss, |yaw err|)",
                       "corr(rotation term, |yaw err|)", "OHEM kept half: % of |yaw err|",
                       "best possible half"], rows))
    out.append("")
    out.append(_table(["component", "RMS error (° / cm)", "corr(|error|, |yaw err|)"],
                      [[c, f"{r['rms_error'][c]:.3f}", f"{r['corr_abs_error_with_abs_yaw'][c]:.3f}"]
                       for c in COMPONENTS]))
    out.append("")
    rows = []
    for k, e in r["losses"].items():
        wt = e["weightings"]["optimal"]
        for m, g in wt["grad_norm_module_mean"].items():
            rows.append([k, m] + [f"{x:.3g}" for x in g] + [f"{100 * g[2] / sum(g[:3]):.1f}"])
    out.append(_table(["loss (optimal w)", "module", *COMPONENTS, "yaw % of rotation"], rows))
    return "\n".join(out)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, default=DEFAULT_RUN, help="run folder (default: the shipped small model)")
    p.add_argument("--iteration", type=int, default=1)
    p.add_argument("--shards", type=Path, default=Path("/tmp/r30/shards-train"))
    p.add_argument("--batches", type=int, default=16)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keep", type=float, default=0.5, help="OHEM fraction for the kept-half figure")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--eval-mode", action="store_true", help="batch norm on running statistics, no dropout")
    p.add_argument("--json", type=Path, help="also write the figures here")
    args = p.parse_args(argv)
    result = measure(args)
    print(report(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
