"""Every comparison of the paper: 3 envs x 5 methods x seeds, then Table 1 and the learning curves.

    python run_all.py --quick                 # everything at a tiny budget, with the report (minutes)
    python run_all.py                         # the default budget (3 seeds; hours, see README)
    python run_all.py --envs pusher --methods pirig rig --seeds 0 1
    python run_all.py --shard 3/10            # the 4th of 10 slices of the runs (a cluster job array)
    python run_all.py --report-only --out DIR # aggregate whatever DIR holds

Results layout: OUT/<env>/<method>/seed<k>/{progress.csv, final.json, vae.pt,
agent.pt, imagined_goals.png, log.txt}; OUT/<env>/_shared/seed<k>/ caches the exploration
data and the goal-validity judge of one (env, seed), which every method of that seed shares.
A run with final.json is finished and skipped on rerun; every file is written atomically, so an
interrupted run_all restarts the unfinished runs cleanly. OUT/report.md holds Table 1 (mean and
95% CI over seeds, beside the paper's numbers), the goal validity rates and links to the figures.
This module contains no algorithm code: it calls pirig.train.
"""
import argparse
import csv
import dataclasses
import io
import json
import math
import multiprocessing as mp
import os
import sys
import time

import matplotlib
import numpy as np

import envs
import pirig

matplotlib.use("Agg")  # files only, no window
import matplotlib.pyplot as plt  # noqa: E402

# Table 1 of the paper (VAE, image, object distance); None where the paper prints N/A
PAPER_TABLE1 = {
    "pusher": {"pirig": (1.842, 12.961, 0.129), "rig": (2.153, 18.870, 0.144), "ccrig": (0.000, 6.683, 0.188),
               "skewfit": (0.000, 8.396, 0.100), "oracle": (None, None, 0.021)},
    "reacher": {"pirig": (2.164, 11.766, 0.120), "rig": (2.290, 42.899, 0.218), "ccrig": (8.222, 38.155, 0.267),
                "skewfit": (0.000, 13.180, 0.204), "oracle": (None, None, 0.008)},
    "pickplace": {"pirig": (4.147, 15.021, 0.163), "rig": (3.200, 13.302, 0.188), "ccrig": (5.464, 22.815, 0.379),
                  "skewfit": (0.002, 27.571, 0.258), "oracle": (None, None, 0.160)},
}
METHOD_LABEL = {"pirig": "PI-RIG", "rig": "RIG", "ccrig": "CC-RIG", "skewfit": "Skew-Fit", "oracle": "Oracle"}
ENV_LABEL = {"pusher": "Pusher", "reacher": "Reacher", "pickplace": "Pick-and-Place"}

# Budgets: overrides of pirig.Config (and of its TD3Config under "td3")
BUDGETS = {
    # every stage once, in minutes: the VAEs are ~half the CPU time, Skew-Fit's retrain (scoring
    # + re-encoding) most of the rest of its run, so 2 VAE epochs and one retrain (after epoch 2)
    "quick": dict(n_collect=1000, vae_epochs=2, epochs=3, steps_per_epoch=250, eval_goals=5,
                  validity_goals=200, regressor_epochs=4, skew_retrain_every=2, skew_retrain_steps=20,
                  skew_pool=200, n_candidates=50, td3=dict(start_steps=250, updates_per_step=0.5, batch_size=128)),
    # an hour-scale comparison (3 envs x 5 methods x 3 seeds in ~1.3 h on 2 workers)
    "medium": dict(n_collect=5000, vae_epochs=6, epochs=10, regressor_epochs=15),
    # pirig.Config's defaults, with 80 RL epochs (80k env steps: the Oracle has converged on all
    # three envs by then) and 8 VAE epochs, so that 3 seeds fit in about 8 h on 2 workers
    "default": dict(epochs=80, vae_epochs=8),
}


def budget_config(name, seed, out, env_name, epochs=None):
    """pirig.Config of a budget for one seed, with the shared cache of its (env, seed)."""
    b = dict(BUDGETS[name])
    td3 = dataclasses.replace(pirig.TD3Config(), **b.pop("td3", {}))
    cfg = pirig.Config(**b, td3=td3, seed=seed, cache_dir=os.path.join(out, env_name, "_shared", f"seed{seed}"))
    return dataclasses.replace(cfg, epochs=epochs) if epochs else cfg


def run_dir(out, env_name, method, seed):
    return os.path.join(out, env_name, method, f"seed{seed}")


def is_done(out, run):
    return os.path.exists(os.path.join(run_dir(out, *run), "final.json"))


def plan(env_names, methods, seeds):
    """Every (env, method, seed) run, in a fixed order (shards depend on it)."""
    return [(e, m, s) for s in seeds for e in env_names for m in methods]


def parse_shard(text):
    """'i/n' with 0 <= i < n -> (i, n); anything else raises ValueError."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard takes i/n with 0 <= i < n (e.g. 0/4), got {text!r}") from None
    if not 0 <= i < n:
        raise ValueError(f"--shard takes i/n with 0 <= i < n (e.g. 0/4), got {text!r}")
    return i, n


def shard(runs, i, n):
    """The i-th of n disjoint slices that together cover every run exactly once."""
    return runs[i::n]


# --- Running (plumbing): one process per run, one torch thread each ---------------------------
def _worker(job):
    """Run one job in a worker process; its log goes to the console and to the run's log.txt."""
    kind, run, budget, out, epochs = job
    import torch
    torch.set_num_threads(1)
    env_name, method, seed = run
    cfg = budget_config(budget, seed, out, env_name, epochs)
    if kind == "prepare":
        pirig.prepare_shared(env_name, cfg, log=lambda s: print(s, flush=True))
        return run, 0.0
    d = run_dir(out, *run)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "log.txt"), "w") as logf:
        def log(s):
            print(s, flush=True)
            logf.write(s + "\n")
            logf.flush()
        t0 = time.time()
        pirig.train(env_name, method, cfg, d, log=log)
    return run, time.time() - t0


def execute(runs, budget, out, workers, epochs=None):
    """Prepare the shared data of each (env, seed), then every unfinished run, on `workers` processes."""
    todo = [r for r in runs if not is_done(out, r)]
    skipped = len(runs) - len(todo)
    if skipped:
        print(f"skipping {skipped} finished run(s)")
    if not todo:
        return
    shared = sorted({(e, "_shared", s) for e, m, s in todo if m != "oracle"})
    jobs = [("prepare", r, budget, out, epochs) for r in shared] + [("train", r, budget, out, epochs) for r in todo]
    t0 = time.time()
    # prepare first (data and judge of each env/seed), then the runs that share them
    for stage in ("prepare", "train"):
        stage_jobs = [j for j in jobs if j[0] == stage]
        pool = None
        if workers == 1 or len(stage_jobs) <= 1:  # in this process: simplest to debug
            results = map(_worker, stage_jobs)
        else:
            pool = mp.get_context("spawn").Pool(min(workers, len(stage_jobs)), maxtasksperchild=1)
            results = pool.imap_unordered(_worker, stage_jobs)
        try:
            for k, (run, sec) in enumerate(results, 1):
                if stage == "train":
                    print(f"== finished {'/'.join(map(str, run))} in {sec:.0f} s ({k}/{len(todo)}, "
                          f"{time.time() - t0:.0f} s elapsed)", flush=True)
        finally:  # Ctrl-C: stop the workers; finished runs are on disk, unfinished ones rerun next time
            if pool is not None:
                pool.terminate()
                pool.join()


# --- The report: Table 1, learning curves, goal validity --------------------------------------
T_975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def t_975(df):
    """0.975 quantile of Student's t with df degrees of freedom: a table up to 9, then the
    Cornish-Fisher series in 1/df around the normal quantile (error < 1e-4 from df = 10 on)."""
    if df in T_975:
        return T_975[df]
    z, n = 1.959964, float(df)
    return (z + (z ** 3 + z) / (4 * n) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * n ** 2)
            + (3 * z ** 7 + 19 * z ** 5 + 17 * z ** 3 - 15 * z) / (384 * n ** 3)
            + (79 * z ** 9 + 776 * z ** 7 + 1482 * z ** 5 - 1920 * z ** 3 - 945 * z) / (92160 * n ** 4))


def mean_ci(values):
    """Mean and half-width of the 95% t-interval over seeds (None for one seed)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], np.float64)
    if len(v) == 0:
        return None, None
    if len(v) == 1:
        return float(v[0]), None
    return float(v.mean()), float(t_975(len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v)))


def fmt(m, ci, digits=3):
    if m is None:
        return "N/A"
    return f"{m:.{digits}f}" if ci is None else f"{m:.{digits}f} ± {ci:.{digits}f}"


def load_results(out):
    """{(env, method): [(final dict, progress rows), ...]} for every finished run under out."""
    res = {}
    for env_name in envs.ENVS:
        for method in pirig.METHODS:
            d = os.path.join(out, env_name, method)
            if not os.path.isdir(d):
                continue
            for s in sorted(os.listdir(d)):
                f = os.path.join(d, s, "final.json")
                if not os.path.exists(f):
                    continue
                with open(f) as fh:
                    final = json.load(fh)
                with open(os.path.join(d, s, "progress.csv")) as fh:
                    rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(fh)]
                res.setdefault((env_name, method), []).append((final, rows))
    return res


def save_png(fig, path, dpi=110):
    """Save a matplotlib figure as PNG atomically and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    pirig.write_atomic(path, buf.getvalue())


def plot_curves(res, env_name, path):
    """Final object distance vs epoch (the paper's Figs. 2-4) and final hand distance, mean and
    95% CI band per method."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, key, label in zip(axes, ("object_distance", "hand_distance"),
                              ("final object distance (m)", "final hand distance (m)")):
        for method in pirig.METHODS:
            runs = res.get((env_name, method))
            if not runs:
                continue
            n = min(len(rows) for _, rows in runs)
            y = np.array([[r[key] for r in rows[:n]] for _, rows in runs])  # (seeds, epochs)
            x = np.arange(1, n + 1)
            m = y.mean(0)
            ax.plot(x, m, label=METHOD_LABEL[method], marker="o" if n < 10 else None, ms=3)
            if len(y) > 1:
                ci = t_975(len(y) - 1) * y.std(0, ddof=1) / math.sqrt(len(y))
                ax.fill_between(x, m - ci, m + ci, alpha=0.2)
        ax.set_xlabel("epoch")
        ax.set_ylabel(label)
    axes[0].set_title(f"Visual {ENV_LABEL[env_name]}: object")
    axes[1].set_title("hand")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    save_png(fig, path)


def plot_validity(res, path):
    """Goal validity rate of the imagined goals, per env and method (beyond the paper)."""
    methods = [m for m in pirig.LATENT_METHODS if any((e, m) in res for e in envs.ENVS)]
    env_names = [e for e in envs.ENVS if any((e, m) in res for m in methods)]
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    width = 0.8 / max(len(methods), 1)
    for k, method in enumerate(methods):
        means = [mean_ci([f["goal_validity_rate"] for f, _ in res.get((e, method), [])]) for e in env_names]
        ax.bar(np.arange(len(env_names)) + k * width, [m or 0 for m, _ in means], width,
               yerr=[c or 0 for _, c in means], label=METHOD_LABEL[method], capsize=2)
    ax.set_xticks(np.arange(len(env_names)) + width * (len(methods) - 1) / 2, [ENV_LABEL[e] for e in env_names])
    ax.set_ylabel("valid share of imagined goals")
    ax.set_ylim(0, 1)
    if methods:
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_png(fig, path)


def report(out):
    """Write OUT/report.md with Table 1 and the figures from whatever runs OUT holds."""
    res = load_results(out)
    if not res:
        raise SystemExit(f"run_all.py: no finished runs under {out!r}")
    lines = ["# PI-RIG reproduction report", "",
             f"Generated by `run_all.py` from the runs under `{out}`. Mean ± 95% CI over seeds "
             "(t-interval; no interval for one seed). 'paper' = the paper's Table 1, which has no hand "
             "distance, success or validity columns.", "",
             "## Table 1: distances at the last step of the evaluation episodes", ""]
    env_names = [e for e in envs.ENVS if any(k[0] == e for k in res)]
    for env_name in env_names:
        lines += [f"### {ENV_LABEL[env_name]}", "",
                  "| method | seeds | VAE dist. | Image dist. | Object dist. (m) | hand dist. (m) | success | "
                  "goal validity | paper VAE | paper Image | paper Object |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for method in pirig.METHODS:
            runs = res.get((env_name, method))
            if not runs:
                continue
            finals = [f for f, _ in runs]
            cols = [fmt(*mean_ci([f[k] for f in finals]), digits=d) for k, d in
                    (("vae_distance", 3), ("image_distance", 3), ("object_distance", 3), ("hand_distance", 3),
                     ("success", 2))]
            val = "N/A (true states)" if method == "oracle" else fmt(*mean_ci([f["goal_validity_rate"] for f in finals]), 2)
            paper = ["N/A" if v is None else f"{v:.3f}" for v in PAPER_TABLE1[env_name][method]]
            lines.append(f"| {METHOD_LABEL[method]} | {len(finals)} | " + " | ".join(cols + [val] + paper) + " |")
        epochs = sorted({len(rows) for _, rows in sum((res[k] for k in res if k[0] == env_name), [])})
        steps = sorted({int(f["env_steps"]) for f, _ in sum((res[k] for k in res if k[0] == env_name), [])})
        lines += ["", f"Epochs per run: {epochs}; env steps per run: {steps}.", ""]
        oracle_goals = {f.get("config", {}).get("oracle_goal", "state") for f, _ in res.get((env_name, "oracle"), [])}
        if "object" in oracle_goals and env_name != "reacher":
            lines += ["The Oracle is given the object part of the goal only (`oracle_goal = \"object\"`): "
                      "its hand distance is not something it was asked to reach.", ""]
        curve = f"curves_{env_name}.png"
        plot_curves(res, env_name, os.path.join(out, curve))
        lines += [f"![learning curves {env_name}]({curve})", ""]
    lines += ["## Goal validity of imagined goals (beyond the paper)", "",
              "Share of 'imagined goals' (decoded goal images) whose state, read by an independent "
              "state regressor trained on real frames, the environment's exact `is_valid` accepts.", ""]
    plot_validity(res, os.path.join(out, "goal_validity.png"))
    lines += ["![goal validity](goal_validity.png)", ""]
    for env_name in env_names:
        # each (env, seed) trains its own judge, which all methods of that seed share
        judges = {}
        for (e, _), runs in res.items():
            for f, _ in runs:
                if e == env_name and f.get("regressor_error"):
                    judges.setdefault(f["seed"], f)
        for seed, f in sorted(judges.items()):
            lines.append(f"- {ENV_LABEL[env_name]} judge, seed {seed}: held-out mean abs. error " +
                         ", ".join(f"{n} {v:.4f}" for n, v in f["regressor_error"].items()) +
                         f"; valid REAL frames it judges valid: {f['judge_real_valid_rate']:.2f} "
                         "(the ceiling of any method's rate under this judge)")
    lines += ["", "Imagined-goal grids (seed of the first finished run; green = valid, red = invalid):", ""]
    for (env_name, method), runs in sorted(res.items()):
        if method == "oracle":
            continue
        seed = runs[0][0]["seed"]
        lines.append(f"- {ENV_LABEL[env_name]} / {METHOD_LABEL[method]}: "
                     f"[{env_name}/{method}/seed{seed}/imagined_goals.png]({env_name}/{method}/seed{seed}/imagined_goals.png)")
    lines += ["", "## Wall time per run (s)", "", "| env | method | mean wall s |", "|---|---|---|"]
    for (env_name, method), runs in sorted(res.items()):
        lines.append(f"| {env_name} | {method} | {np.mean([f['wall_s'] for f, _ in runs]):.0f} |")
    total = sum(f["wall_s"] for runs in res.values() for f, _ in runs)
    n_runs = sum(len(runs) for runs in res.values())
    lines += ["", f"Sum over the {n_runs} runs: {total:.0f} s ({total / 3600:.2f} h of one core each; the "
              "collection and judge of each (env, seed), run before them, are not included)."]
    pirig.write_atomic(os.path.join(out, "report.md"), "\n".join(lines) + "\n")
    return os.path.join(out, "report.md")


# --- Command line -----------------------------------------------------------------------------
class OneLineParser(argparse.ArgumentParser):
    """Bad arguments end in one line that lists the valid values, not a usage block."""

    def error(self, message):
        self.exit(2, f"run_all.py: {message}\n")


def parse_args(argv):
    p = OneLineParser(description="Run every comparison of the PI-RIG paper and write the report.")
    p.add_argument("--quick", action="store_true", help="tiny budget: all envs x methods, 1 seed, minutes")
    p.add_argument("--budget", choices=sorted(BUDGETS), default=None, help="named budget (--quick = --budget quick)")
    p.add_argument("--envs", nargs="+", default=list(envs.ENVS), choices=envs.ENVS, help="subset of the envs")
    p.add_argument("--methods", nargs="+", default=list(pirig.METHODS), choices=pirig.METHODS,
                   help="subset of the methods")
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="seeds (default: 0 1 2; --quick: 0)")
    p.add_argument("--epochs", type=int, default=None, help="override the budget's RL epochs")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel runs, one torch thread each")
    p.add_argument("--out", default=None, help="results folder (default: results, --quick: results_quick)")
    p.add_argument("--shard", default=None, help="i/n: run only the i-th of n slices of the runs")
    p.add_argument("--report-only", action="store_true", help="only aggregate the finished runs under --out")
    args = p.parse_args(argv)
    if args.workers < 1:
        p.exit(2, "run_all.py: --workers must be >= 1\n")
    if args.epochs is not None and args.epochs < 1:
        p.exit(2, "run_all.py: --epochs must be >= 1\n")
    try:
        args.shard = parse_shard(args.shard) if args.shard else (0, 1)
    except ValueError as e:
        p.exit(2, f"run_all.py: {e}\n")
    args.budget = args.budget or ("quick" if args.quick else "default")
    args.seeds = args.seeds if args.seeds is not None else ([0, 1, 2] if args.budget == "default" else [0])
    args.out = args.out or ("results" if args.budget == "default" else f"results_{args.budget}")
    return args


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if not args.report_only:
        runs = shard(plan(args.envs, args.methods, args.seeds), *args.shard)
        print(f"{len(runs)} run(s), budget '{args.budget}', {args.workers} worker(s), results in {args.out}/")
        t0 = time.time()
        try:
            execute(runs, args.budget, args.out, args.workers, args.epochs)
        except KeyboardInterrupt:
            sys.exit("\ninterrupted: finished runs are kept; the same command resumes the rest")
        print(f"all runs done in {time.time() - t0:.0f} s")
    print(f"report: {report(args.out)}")


if __name__ == "__main__":
    main()
