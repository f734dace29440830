"""Every comparison of the paper: 3 envs x 5 methods x seeds, then Table 1 and the learning curves.

    python run_all.py --quick                 # everything at a tiny budget, with the report (minutes)
    python run_all.py                         # the default budget (3 seeds; hours, see README)
    python run_all.py --envs pusher --methods pirig rig --seeds 0 1
    python run_all.py --ablations --budget medium --envs reacher pusher  # PI-RIG's parts switched off
    python run_all.py --shard 3/10            # the 4th of 10 slices of the runs (a cluster job array)
    python run_all.py --report-only --out DIR # aggregate whatever DIR holds
    python run_all.py --rejudge --out DIR     # the goal validity of DIR's runs again, under this code's judge

Results layout: OUT/<env>/<method or ablation>/seed<k>/{progress.csv, final.json, vae.pt, agent.pt, imagined_goals.png,
reconstructions.png, log.txt}; OUT/<env>/_shared/seed<k>/ caches the data and the validity judge every method of that
(env, seed) shares. A run with final.json is skipped on rerun; files are written atomically, so an interrupted run_all
restarts the unfinished runs cleanly. OUT/report.md holds Table 1 (mean and 95% CI over seeds), the goal validity rates,
the ablations and the figures. This module contains no algorithm code: it calls pirig.train.
"""
import argparse
import csv
import dataclasses
import glob
import json
import math
import multiprocessing as mp
import os
import signal
import sys
import time

import matplotlib
import numpy as np
import torch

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
    "quick": dict(n_collect=1000, vae_epochs=2, beta_vae_epochs=2, epochs=3, steps_per_epoch=250, eval_goals=5,
                  validity_goals=200, skew_retrain_every=2, skew_retrain_steps=20,
                  skew_pool=200, n_candidates=50, td3=dict(start_steps=250, updates_per_step=0.5, batch_size=128)),
    # every comparison at a few hours' scale (3 envs x 5 methods x 3 seeds on 2 workers); the beta-VAE
    # keeps its 48 epochs: at 24 on these 5k pusher frames no reconstruction shows the hand
    "medium": dict(n_collect=5000, vae_epochs=6, epochs=10),
    # pirig.Config's defaults, with 80 RL epochs (80k env steps: the Oracle has converged on all
    # three envs by then) and 8 p3-VAE epochs (the beta-VAE's 48 are its default)
    "default": dict(epochs=80, vae_epochs=8),
}


# PI-RIG's ablations (pirig.Config overrides, "method" if not PI-RIG), each switching one part off
ABLATIONS = {
    "pz_goals": dict(sampler="none"),              # goals from p(z) alone: no P * R anywhere (Eq. 11 off)
    "P_only": dict(sampler="P"),                   # candidates weighted by P alone
    "R_only": dict(sampler="R"),                   # ... by R alone
    "her_prior": dict(her_env_goals="prior"),      # HER's "env" goals from N(0, I), as RIG's
    "no_physics_loss": dict(w_constraint=0.0, w_ode=0.0, w_energy=0.0),
    "no_stop_gradient": dict(stop_gradient=False),  # U(x) trains the decoder too
    "labels_no_physics": dict(method="rig", rig_labels=True),  # RIG's beta-VAE + L_c on the same labels
}


def variant(name):
    """(pirig method, Config overrides) of a method or an ablation name (the run folder's name)."""
    if name in pirig.METHODS:
        return name, {}
    overrides = dict(ABLATIONS[name])
    return overrides.pop("method", "pirig"), overrides


def budget_config(name, seed, out, env_name, epochs=None):
    """pirig.Config of a budget for one seed, with the shared cache of its (env, seed)."""
    b = dict(BUDGETS[name])
    td3 = dataclasses.replace(pirig.TD3Config(), **b.pop("td3", {}))
    cfg = pirig.Config(**b, td3=td3, seed=seed, cache_dir=os.path.join(out, env_name, "_shared", f"seed{seed}"))
    return dataclasses.replace(cfg, epochs=epochs) if epochs else cfg


def run_dir(out, env_name, method, seed):
    return os.path.join(out, env_name, method, f"seed{seed}")


def plan(env_names, methods, seeds):
    """Every (env, method, seed) run, in a fixed order (shards depend on it)."""
    return [(e, m, s) for s in seeds for e in env_names for m in methods]


def parse_shard(text):
    """'i/n' with 0 <= i < n -> (i, n) (the type of --shard)."""
    i, n = map(int, text.split("/")) if text.count("/") == 1 and text.replace("/", "").isdigit() else (0, 0)
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"--shard takes i/n with 0 <= i < n (e.g. 0/4), got {text!r}")
    return i, n


def shard(runs, i, n):
    """The i-th of n disjoint slices that together cover every run exactly once."""
    return runs[i::n]


# --- Running (plumbing): one process per run, one torch thread each ---------------------------
def _worker(job):
    """Run one job in a worker process; its log goes to the console and to the run's log.txt."""
    kind, run, budget, out, epochs = job
    torch.set_num_threads(1)
    env_name, name, seed = run
    cfg = budget_config(budget, seed, out, env_name, epochs)
    if kind == "prepare":
        pirig.prepare_shared(env_name, cfg, log=lambda s: print(s, flush=True))
        return run, 0.0
    d = run_dir(out, *run)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "log.txt"), "w") as logf:
        method, overrides = variant(name)
        def log(s):  # an ablation's lines carry its name, not "pirig"
            for stream in (sys.stdout, logf):
                print(s.replace(f"[{method}/", f"[{name}/", 1), file=stream, flush=True)
        t0 = time.time()
        pirig.train(env_name, method, dataclasses.replace(cfg, **overrides), d, log=log)
    return run, time.time() - t0


def execute(runs, budget, out, workers, epochs=None):
    """Prepare the shared data of each (env, seed), then every unfinished run, on `workers` processes."""
    todo = [r for r in runs if not os.path.exists(os.path.join(run_dir(out, *r), "final.json"))]
    if len(todo) < len(runs):
        print(f"skipping {len(runs) - len(todo)} finished run(s)")
    shared = sorted({(e, "_shared", s) for e, m, s in todo if m != "oracle"})
    t0 = time.time()
    for stage, stage_runs in (("prepare", shared), ("train", todo)):
        stage_jobs = [(stage, r, budget, out, epochs) for r in stage_runs]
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
    return "N/A" if m is None else f"{m:.{digits}f}" + ("" if ci is None else f" ± {ci:.{digits}f}")


def load_results(out):
    """{(env, method): [(final dict, progress rows), ...]} for every finished run under out."""
    res = {}
    for env_name in envs.ENVS:
        for method in (*pirig.METHODS, *ABLATIONS):
            pattern = os.path.join(glob.escape(os.path.join(out, env_name, method)), "*", "final.json")
            for f in sorted(glob.glob(pattern)):
                with open(f) as fh:
                    final = json.load(fh)
                with open(os.path.join(os.path.dirname(f), "progress.csv")) as fh:
                    rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(fh)]
                res.setdefault((env_name, method), []).append((final, rows))
    return res


def plot_curves(res, env_name, path):
    """Final object and hand distance vs epoch (the paper's Figs. 2-4), mean and 95% CI band per method."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, key, label in zip(axes, ("object_distance", "hand_distance"),
                              ("final object distance (m)", "final hand distance (m)")):
        for method in pirig.METHODS:
            runs = res.get((env_name, method))
            if not runs:
                continue
            n = min(len(rows) for _, rows in runs)
            y = np.array([[r[key] for r in rows[:n]] for _, rows in runs])  # (seeds, epochs)
            x, m = np.arange(1, n + 1), y.mean(0)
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
    pirig.write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)


def table1(res, env_name):
    """Table 1 of one env: a row per method, the "not moved" row, the methods that left the object unmoved."""
    lines = [f"### {ENV_LABEL[env_name]}", "",
             "| method | seeds | VAE dist. | Image dist. | Object dist. (m) | hand dist. (m) | success | moved | "
             "goal validity | paper VAE | paper Image | paper Object |", "|---" * 12 + "|"]
    ref, words = {}, []
    for method in pirig.METHODS:
        finals = [f for f, _ in res.get((env_name, method), [])]
        if not finals:
            continue
        cols = [fmt(*mean_ci([f.get(k) for f in finals]), digits=d) for k, d in zip(
            ("vae_distance", "image_distance", "object_distance", "hand_distance", "success", "moved"), (3, 3, 3, 3, 2, 2))]
        val = "N/A (true states)" if method == "oracle" else fmt(*mean_ci([f["goal_validity_rate"] for f in finals]), 2)
        paper = ["N/A" if v is None else f"{v:.3f}" for v in PAPER_TABLE1[env_name][method]]
        lines.append(f"| {METHOD_LABEL[method]} | {len(finals)} | " + " | ".join(cols + [val] + paper) + " |")
        # the reference is the same for every method of a seed (same goals and resets)
        ref.update({f["seed"]: f["not_moved_distance"] for f in finals if "not_moved_distance" in f})
        (obj, ci), moved = mean_ci([f["object_distance"] for f in finals]), [f.get("moved") for f in finals]
        r, r_ci = mean_ci(list(ref.values())) if ref else (None, None)  # intervals overlap: not moved
        if ref and (len(finals) > 1 and abs(obj - r) <= (ci or 0.0) + (r_ci or 0.0) or set(moved) == {0.0}):
            words.append(METHOD_LABEL[method])
    if ref:
        lines.append(f"| *not moved* (object left at its start) | {len(ref)} | | | "
                     f"{fmt(*mean_ci(list(ref.values())))} | | | 0.00 | | | | |")
    runs = [run for (e, _), env_runs in res.items() if e == env_name for run in env_runs]
    epochs, steps = sorted({len(rows) for _, rows in runs}), sorted({int(f["env_steps"]) for f, _ in runs})
    lines += ["", f"Epochs per run: {epochs}; env steps per run: {steps}. 'moved': share of evaluation "
              "episodes whose object ended more than 1 cm from its start."]
    if words:
        lines.append(f"Did not move the object: {', '.join(words)} (object distance within the 'not moved' "
                     "interval, or no episode moved it by 1 cm).")
    return lines + [""]


def validity_lines(res, env_name):
    """Goal validity per method beside its ceiling, and each seed's judge."""
    lines = [f"| {ENV_LABEL[env_name]} method | goal validity | own reconstructions of real frames accepted |",
             "|---|---|---|"]
    judges = {}
    for (e, method), runs in sorted(res.items()):
        finals = [f for f, _ in runs if f.get("judge_tau") is not None]
        if e != env_name or not finals:
            continue
        lines.append(f"| {METHOD_LABEL.get(method, method)} | {fmt(*mean_ci([f['goal_validity_rate'] for f in finals]), 2)}"
                     f" | {fmt(*mean_ci([f['recon_accept'] for f in finals]), 2)} |")
        judges.update({f["seed"]: f for f in finals})
    lines.append("")
    for seed, f in sorted(judges.items()):
        lines.append(f"- judge of seed {seed}: accepts {f['judge_real_accept']:.2f} of new real frames and "
                     f"{f['judge_empty_accept']:.0f} of the empty scene (tau {f['judge_tau']:.3f}); regressor "
                     "error " + ", ".join(f"{n} {v:.4f}" for n, v in f["regressor_error"].items()))
    return lines + [""]


def vae_check_lines(res, env_name):
    """The VAE check of every latent method (pirig.vae_check), over seeds: are its prior goals goals?"""
    lines = [f"| {ENV_LABEL[env_name]} method | collapsed | spread per latent dim (min-max) | part: real / prior "
             "share shown, reconstruction error (px) |", "|---|---|---|---|"]
    for (e, method), runs in sorted(res.items()):
        checks = [f["vae_check"] for f, _ in runs if f.get("vae_check")]
        if e != env_name or not checks:
            continue
        spread = np.concatenate([c["spread"] for c in checks])
        parts = ", ".join(f"{p} {np.mean([c['parts'][p]['real'] for c in checks]):.2f} / "
                          f"{np.mean([c['parts'][p]['prior'] for c in checks]):.2f}, "
                          f"{np.mean([c['parts'][p]['recon_px'] for c in checks]):.1f}" for p in checks[0]["parts"])
        lines.append(f"| {METHOD_LABEL.get(method, method)} | {sum(c['collapsed'] for c in checks)} of {len(checks)} | "
                     f"{spread.min():.2f}-{spread.max():.2f} | {parts} |")
    return lines + [""]


def ablation_lines(res, env_name):
    """One row per PI-RIG ablation: its means and its difference from full PI-RIG paired by seed."""
    full = {f["seed"]: f for f, _ in res.get((env_name, "pirig"), [])}
    keys = ("object_distance", "hand_distance", "moved", "goal_validity_rate")
    lines = [f"### {ENV_LABEL[env_name]}", "", "| variant | seeds | " + " | ".join(
        f"{k.replace('_', ' ')} | minus PI-RIG" for k in keys) + " |", "|---" * (2 + 2 * len(keys)) + "|"]
    for name in ("pirig", *ABLATIONS):
        finals = [f for f, _ in res.get((env_name, name), [])]
        if not finals:
            continue
        cols = []
        for k in keys:
            diff = [f[k] - full[f["seed"]][k] for f in finals if f["seed"] in full]
            cols += [fmt(*mean_ci([f[k] for f in finals])), fmt(*mean_ci(diff)) if name != "pirig" else ""]
        lines.append(f"| {name} | {len(finals)} | " + " | ".join(cols) + " |")
    return lines + [""]


def report(out):
    """Write OUT/report.md with Table 1, the figures and the ablations from whatever runs OUT holds."""
    res = load_results(out)
    if not res:
        raise SystemExit(f"run_all.py: no finished runs under {out!r}")
    lines = ["# PI-RIG reproduction report", "",
             f"Generated by `run_all.py` from the runs under `{out}`. Mean ± 95% CI over seeds "
             "(t-interval; no interval for one seed). 'paper' = the paper's Table 1, which has no hand "
             "distance, success, moved or validity columns.", "",
             "## Table 1: distances at the last step of the evaluation episodes", ""]
    env_names = [e for e in envs.ENVS if any(k[0] == e for k in res)]
    for env_name in env_names:
        lines += table1(res, env_name) if any(k[0] == env_name and k[1] in pirig.METHODS for k in res) else []
        curve = f"curves_{env_name}.png"
        plot_curves(res, env_name, os.path.join(out, curve))
        lines += [f"![learning curves {env_name}]({curve})", ""]
    lines += ["## Goal validity of imagined goals (beyond the paper)", "",
              "Share of the decoded imagined goals that a valid simulator state explains: the judge reads a state off "
              "the image, refines it by render-and-compare over states of any kind, then valid ones, and accepts the "
              "image if the valid one explains it within tau as well (tau from real frames per env and seed), better "
              "than the empty scene and no worse than with any one moving part hidden. Reconstructions: its ceiling.", ""]
    lines += [line for env_name in env_names for line in validity_lines(res, env_name)]
    lines += ["## VAE check: are the prior goals goals?", "", "On 500 frames no VAE trained on: the aggregate "
              "posterior's spread per latent dim (1 if it matches N(0, I)), how often each moving part shows in real "
              "frames and in decoded prior samples, and how far (median px) its reconstruction sits from it.", ""]
    lines += [line for env_name in env_names for line in vae_check_lines(res, env_name)]
    lines += ["Imagined-goal grids (first finished seed; each goal beside the judge's render; green = accepted):", ""]
    for (env_name, method), runs in sorted(res.items()):
        if method != "oracle":
            seed = runs[0][0]["seed"]
            lines.append(f"- {ENV_LABEL[env_name]} / {METHOD_LABEL.get(method, method)}: [{env_name}/{method}/seed{seed}/"
                         f"imagined_goals.png]({env_name}/{method}/seed{seed}/imagined_goals.png)")
    ablated = [e for e in env_names if any((e, a) in res for a in ABLATIONS)]
    if ablated:
        lines += ["", "## Ablations of PI-RIG", "", "Differences from full PI-RIG are paired by seed (same seed: "
                  "same data, evaluation goals and resets), with a 95% t-interval.", ""]
        lines += [line for env_name in ablated for line in ablation_lines(res, env_name)]
    lines += ["", "## Wall time per run (s)", "", "| env | method | mean wall s |", "|---|---|---|"]
    lines += [f"| {e} | {m} | {np.mean([f['wall_s'] for f, _ in runs]):.0f} |" for (e, m), runs in sorted(res.items())]
    total, n_runs = sum(f["wall_s"] for runs in res.values() for f, _ in runs), sum(len(runs) for runs in res.values())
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
    p.add_argument("--methods", nargs="+", default=list(pirig.METHODS), choices=[*pirig.METHODS, *ABLATIONS],
                   help="subset of the methods (and of the ablations' names)")
    p.add_argument("--ablations", action="store_true", help="PI-RIG and its ablations instead of --methods")
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="seeds (default: 0 1 2; --quick: 0)")
    p.add_argument("--epochs", type=int, default=None, help="override the budget's RL epochs")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel runs, one torch thread each")
    p.add_argument("--out", default=None, help="results folder (default: results, --quick: results_quick)")
    p.add_argument("--shard", type=parse_shard, default=(0, 1), help="i/n: run only the i-th of n slices of the runs")
    p.add_argument("--report-only", action="store_true", help="only aggregate the finished runs under --out")
    p.add_argument("--rejudge", action="store_true", help="re-judge the runs under --out from their saved VAEs (no RL)")
    args = p.parse_args(argv)
    for flag, value in (("--workers", args.workers), ("--epochs", args.epochs)):
        if value is not None and value < 1:
            p.exit(2, f"run_all.py: {flag} must be >= 1\n")
    args.methods = ["pirig", *ABLATIONS] if args.ablations else args.methods
    args.budget = args.budget or ("quick" if args.quick else "default")
    args.seeds = args.seeds if args.seeds is not None else ([0] if args.budget == "quick" else [0, 1, 2])
    args.out = args.out or ("results" if args.budget == "default" else f"results_{args.budget}")
    return args


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # kill = Ctrl-C: the workers stop too
    for d in sorted(glob.glob(os.path.join(args.out, "*", "*", "seed*", "vae.pt"))) if args.rejudge else []:
        env_name, _, seed = d.split(os.sep)[-4:-1]  # OUT/<env>/<method>/seed<k>/vae.pt: a latent method's run
        pirig.rejudge(os.path.dirname(d), os.path.join(args.out, env_name, "_shared", seed), lambda m: print(m, flush=True))
    if not (args.report_only or args.rejudge):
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
