"""Every comparison of the paper: 3 envs x 5 methods x seeds, then Table 1 and the learning curves.

    python run_all.py --quick                 # everything at a tiny budget, with the report (minutes)
    python run_all.py                         # the default budget (3 seeds; hours, see README)
    python run_all.py --envs pusher --methods pirig rig --seeds 0 1
    python run_all.py --ablations --budget medium --envs reacher pusher  # PI-RIG's parts switched off
    python run_all.py --shard 3/10            # the 4th of 10 slices of the runs (a cluster job array)
    python run_all.py --report-only --out DIR # aggregate whatever DIR holds
    python run_all.py --rejudge --out DIR     # the goal validity of DIR's runs again, under this code's judge
    python run_all.py --bench                 # each hot stage's throughput beside its matmul ceiling, this machine

Results layout: OUT/<env>/<method or ablation>/seed<k>/{progress.csv, final.json, vae.pt, agent.pt, imagined_goals.png,
reconstructions.png, log.txt}; OUT/<env>/_shared/seed<k>/ caches what the methods of that (env, seed) share: the data,
the validity judge, RIG's beta-VAE (Skew-Fit's start), each made once under a lock file, and prepare.json (the stage
clock of making them). A run with final.json is skipped on rerun; files are written atomically, so an interrupted
run_all restarts the unfinished runs cleanly. OUT/report.md holds Table 1 (mean and 95% CI over seeds), the goal
validity rates, the ablations, the figures and where the time went. This module contains no algorithm code: it calls
pirig.train.
"""
import argparse
import csv
import dataclasses
import glob
import json
import math
import multiprocessing as mp
import os
import pickle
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
    # a smoke test: every stage once, in minutes, with a smaller validity judge (500 frames, 3 sweeps, 50 goals
    # judged) and VAE check (200 frames), a 30-step KL warm-up and one Skew-Fit retrain (after epoch 2)
    "quick": dict(n_collect=1000, vae_epochs=2, beta_vae_epochs=2, kl_warmup=(10, 20), epochs=3, steps_per_epoch=250,
                  eval_goals=5, validity_goals=50, check_frames=200, judge_frames=500, judge_calib_frames=1000,
                  judge_sweeps=3, regressor_epochs=4, skew_retrain_every=2, skew_retrain_steps=20, skew_pool=200,
                  n_candidates=50,
                  td3=dict(start_steps=250, updates_per_step=0.5, batch_size=128)),
    # every comparison at a few hours' scale (3 envs x 5 methods x 3 seeds on 2 workers); the beta-VAE
    # keeps its 48 epochs: at 24 on these 5k pusher frames no reconstruction shows the hand
    "medium": dict(n_collect=5000, vae_epochs=6, epochs=10),
    # pirig.Config's defaults, with 80 RL epochs (80k env steps: the pusher's Oracle ends its puck within 7 mm) and
    # 8 p3-VAE epochs (the beta-VAE's 48 are its default)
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
# The order in which runs start: longest first at the default budget (the report's stage table), so that no long run
# starts last; Skew-Fit and RIG start from the beta-VAE that their (env, seed)'s prepare job fits, so they go after
# the runs that need only its data (none waits for it while a core idles)
RUN_ORDER = ("ccrig", "pirig", *ABLATIONS, "skewfit", "rig", "oracle")


def _worker(job):
    """Run one job in a worker process; its log goes to the console and to the run's log.txt. A "prepare" job makes
    what every run of one (env, seed) shares (data, the judge and, if a method needs it, RIG's beta-VAE)."""
    kind, run, budget, out, epochs, beta = job
    torch.set_num_threads(1)
    env_name, name, seed = run
    cfg, t0 = budget_config(budget, seed, out, env_name, epochs), time.time()
    if kind == "prepare":
        clock = pirig.prepare_shared(env_name, cfg, beta_vae=beta, log=lambda s: print(s, flush=True))
        record_prepare(os.path.join(cfg.cache_dir, "prepare.json"), clock)
        return kind, run, time.time() - t0
    d = run_dir(out, *run)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "log.txt"), "w") as logf:
        method, overrides = variant(name)
        def log(s):  # an ablation's lines carry its name, not "pirig"
            for stream in (sys.stdout, logf):
                print(s.replace(f"[{method}/", f"[{name}/", 1), file=stream, flush=True)
        pirig.train(env_name, method, dataclasses.replace(cfg, **overrides), d, log=log)
    return kind, run, time.time() - t0


def record_prepare(path, clock):
    """Merge a prepare job's stage clock into path: per stage, the clock of the job that made it (the one with the most
    CPU seconds), not that of a shard that waited for it or loaded it."""
    with pirig.locked(path):
        old = read_json(path) if os.path.exists(path) else dict(stages={}, peak_rss_mb=0.0)
        most = lambda v: (v.get("cpu_s", -1.0), v.get("wall_s", -1.0))  # noqa: E731 ("other" has no CPU seconds)
        stages = {k: max(old["stages"].get(k, {}), clock["stages"].get(k, {}), key=most)
                  for k in {**old["stages"], **clock["stages"]}}
        pirig.write_atomic(path, json.dumps(dict(stages=stages, peak_rss_mb=max(old["peak_rss_mb"],
                                                                                  clock["peak_rss_mb"])), indent=1))


def read_json(path):
    with open(path) as f:
        return json.load(f)


def cpu_seconds(clock):
    """The CPU seconds summed over the stages of a stage clock's summary (pirig.StageClock)."""
    return sum(v.get("cpu_s", 0.0) for v in clock.get("stages", {}).values())


def cores():
    """The CPU cores this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def jobs_of(runs, budget, out, epochs=None):
    """The prepare job of each (env, seed) first, then every unfinished run, longest first. A run that reaches a shared
    object still being made waits for it (pirig.cached's lock), so no barrier stands between the two."""
    todo = [r for r in runs if not os.path.exists(os.path.join(run_dir(out, *r), "final.json"))]
    beta = {(e, s) for e, m, s in todo if variant(m)[0] in ("rig", "skewfit")}
    shared = sorted({(e, "_shared", s) for e, m, s in todo if m != "oracle"}, key=lambda r: (r[2], r[0]))
    ordered = sorted(todo, key=lambda r: (RUN_ORDER.index(r[1]), r[2], r[0]))
    return todo, [("prepare", r, budget, out, epochs, (r[0], r[2]) in beta) for r in shared] + \
        [("train", r, budget, out, epochs, False) for r in ordered]


def execute(runs, budget, out, workers, epochs=None):
    """Every unfinished run, and what the runs of each (env, seed) share, on `workers` processes (one core each)."""
    todo, jobs = jobs_of(runs, budget, out, epochs)
    if len(todo) < len(runs):
        print(f"skipping {len(runs) - len(todo)} finished run(s)")
    t0, pool, done = time.time(), None, 0
    if workers == 1 or len(jobs) <= 1:  # in this process: simplest to debug
        results = map(_worker, jobs)
    else:  # each run in a fresh process forked from a server that imported the modules once (not once per run)
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["run_all", "torch._dynamo"])  # (torch.optim imports torch._dynamo: 1.6 s a run)
        pool = ctx.Pool(min(workers, len(jobs)), maxtasksperchild=1)
        results = pool.imap_unordered(_worker, jobs)
    try:
        for kind, run, sec in results:
            done += kind == "train"
            print(f"== finished {kind} {'/'.join(map(str, run))} in {sec:.0f} s ({done}/{len(todo)} runs, "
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


def load_results(out, log=print):
    """{(env, method): [(final dict, progress rows), ...]} for every finished run under out; a run whose final.json or
    progress.csv does not parse is named and skipped (the files are read as text: nothing in them runs)."""
    res = {}
    for env_name in envs.ENVS:
        for method in (*pirig.METHODS, *ABLATIONS):
            pattern = os.path.join(glob.escape(os.path.join(out, env_name, method)), "*", "final.json")
            for f in sorted(glob.glob(pattern)):
                try:
                    with open(f) as fh:
                        final = json.load(fh)
                    with open(os.path.join(os.path.dirname(f), "progress.csv")) as fh:
                        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(fh)]
                    if not isinstance(final, dict) or not rows:
                        raise ValueError("no metrics")
                except (OSError, ValueError, TypeError, AttributeError) as e:  # (JSONDecodeError is a ValueError)
                    log(f"run_all.py: skipping {os.path.dirname(f)}: its final.json / progress.csv is unreadable "
                        f"({type(e).__name__}: {e}); re-run it")
                    continue
                res.setdefault((env_name, method), []).append((final, rows))
    return res


def code_of(final):
    """A run's code version as a short label: hash (+ commit), or "unrecorded" (runs of code before the record)."""
    c = final.get("code") or {}
    return f"{c['hash']}" + (f" (commit {c['commit'][:9]}{', modified' * c.get('dirty', False)})"
                             if c.get("commit") else "") if c.get("hash") else "unrecorded"


def code_versions(res):
    """{code label: [run names]} and the label of the version that made the most runs (recorded before unrecorded)."""
    by_code = {}
    for (e, m), runs in sorted(res.items()):
        for f, _ in runs:
            by_code.setdefault(code_of(f), []).append(f"{e}/{m}/seed{f['seed']}")
    return by_code, max(by_code, key=lambda c: (len(by_code[c]), c != "unrecorded"))


def code_lines(res):
    """Which code made the runs: one line if one version made them all, else a table of versions and the runs to
    re-run (those not of the version that made the most runs); Table 1 marks the rows with any such run."""
    by_code, main = code_versions(res)
    if len(by_code) == 1:
        return ["No run here records the code that made it (code before final.json's \"code\"): which version made "
                "each is unknown.", ""] if main == "unrecorded" else [
                f"Every run ({len(by_code[main])}) is of one code version: {main}.", ""]
    lines = [f"**Runs of {len(by_code)} code versions are in this folder**; a Table 1 row marked † has runs not of the "
             f"version of most runs, {main}. Re-run them with it:", "", "| code | runs |", "|---|---|"]
    return lines + [f"| {c} | {', '.join(r)} |" for c, r in by_code.items() if c != main] + [""]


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
    extra = env_name == "pickplace"  # what happened to the cube: how near the hand came, whether it rose
    lines = [f"### {ENV_LABEL[env_name]}", "",
             "| method | seeds | VAE dist. | Image dist. | Object dist. (m) | hand dist. (m) | success | moved | "
             + "closest approach (m) | lifted | " * extra + "goal validity | paper VAE | paper Image | paper Object |",
             "|---" * (12 + 2 * extra) + "|"]
    ref, words, still, main = {}, [], [], code_versions(res)[1]  # main: the code version of most runs
    for method in pirig.METHODS:
        finals = [f for f, _ in res.get((env_name, method), [])]
        if not finals:
            continue
        keys = ("vae_distance", "image_distance", "object_distance", "hand_distance", "success", "moved",
                *("closest_approach", "lifted") * extra)
        cols = [fmt(*mean_ci([f.get(k) for f in finals]), digits=d) for k, d in zip(keys, (3, 3, 3, 3, 2, 2, 3, 2))]
        val = "N/A (true states)" if method == "oracle" else fmt(*mean_ci([f.get("goal_validity_rate") for f in finals]), 2)
        paper = ["N/A" if v is None else f"{v:.3f}" for v in PAPER_TABLE1[env_name][method]]
        mixed = " †" * any(code_of(f) != main for f in finals)
        lines.append(f"| {METHOD_LABEL[method]}{mixed} | {len(finals)} | " + " | ".join(cols + [val] + paper) + " |")
        # the reference is the same for every method of a seed (same goals and resets)
        ref.update({f["seed"]: f["not_moved_distance"] for f in finals if "not_moved_distance" in f})
        (obj, ci), moved = mean_ci([f["object_distance"] for f in finals]), [f.get("moved") for f in finals]
        r, r_ci = mean_ci(list(ref.values())) if ref else (None, None)  # intervals overlap: not moved
        if set(moved) == {0.0}:
            still.append(METHOD_LABEL[method])
        elif ref and len(finals) > 1 and abs(obj - r) <= (ci or 0.0) + (r_ci or 0.0):
            words.append(METHOD_LABEL[method])
    if ref:
        lines.append(f"| *not moved* (object left at its start) | {len(ref)} | | | "
                     f"{fmt(*mean_ci(list(ref.values())))} | | | 0.00 | " + "| | " * extra + "| | | |")
    runs = [run for (e, _), env_runs in res.items() if e == env_name for run in env_runs]
    epochs, steps = sorted({len(rows) for _, rows in runs}), sorted({int(f["env_steps"]) for f, _ in runs})
    lines += ["", f"Epochs per run: {epochs}; env steps per run: {steps}. 'moved': share of evaluation "
              "episodes whose object ended more than 1 cm from its start." + extra * (
                  " 'closest approach': the hand's least distance from the cube's grasp pose in an episode (mean); "
                  "'lifted': share of the episodes with a goal in the air whose cube rose 1 cm.")]
    if still:
        lines.append(f"Never moved the object: {', '.join(still)} (no evaluation episode moved it by 1 cm).")
    if words:
        lines.append(f"Not nearer than 'not moved': {', '.join(words)} (the object distance's interval overlaps "
                     "the 'not moved' one, though some episodes moved it).")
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
        c = f.get("config", {})
        size = (f"; {c['judge_frames']} frames of its own, {c.get('judge_sweeps', 5)} sweeps" if "judge_frames" in c
                else "") + (" (`--quick`'s smaller judge: a smoke test)" if budget_of(c) == "quick" else "")
        lines.append(f"- judge of seed {seed}: accepts {f['judge_real_accept']:.2f} of new real frames and "
                     f"{f['judge_empty_accept']:.0f} of the empty scene (tau {f['judge_tau']:.3f}); regressor "
                     "error " + ", ".join(f"{n} {v:.4f}" for n, v in f["regressor_error"].items()) + size)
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


STAGES = ("data", "vae_fit", "goal_sampling", "env_steps", "td3_updates", "skewfit_retrain", "evaluation", "judge",
          "vae_check", "other")


def budget_of(config):
    """The name of the budget (BUDGETS) whose settings a run's recorded config has, else "custom"."""
    skip = {"seed", "cache_dir", "epochs", *(k for a in ABLATIONS.values() for k in a)}
    for name in BUDGETS:
        ref = json.loads(json.dumps(dataclasses.asdict(budget_config(name, 0, "", ""))))
        if all(config.get(k) == v for k, v in ref.items() if k not in skip):
            return name
    return "custom"


def time_lines(res, out):
    """The stage clock of every run (final.json "stages", seconds of wall time, mean over seeds), each budget's wall
    time per method, and the job's total wall and CPU time with the shared preparation of each (env, seed)."""
    lines = ["", "## Where the time goes", "", "Wall seconds per run and stage (mean over seeds; `final.json` "
             "\"stages\"), the run's CPU seconds and peak memory:", "",
             "| budget | env | method | wall | CPU | peak MB | " + " | ".join(STAGES) + " |",
             "|---" * (6 + len(STAGES)) + "|"]
    per_budget, total = {}, [0.0, 0.0]
    for (e, m), runs in sorted(res.items()):
        for budget in sorted({budget_of(f.get("config", {})) for f, _ in runs}):
            fs = [f for f, _ in runs if budget_of(f.get("config", {})) == budget]
            per_budget.setdefault(budget, {}).setdefault(m, []).extend(f["wall_s"] for f in fs)
            total[0] += sum(f["wall_s"] for f in fs)
            total[1] += sum(cpu_seconds(f) for f in fs)
            fs = [f for f in fs if "stages" in f]  # (runs of older code have no stage clock)
            if not fs:
                continue
            mean = lambda key: np.mean([key(f) for f in fs])  # noqa: E731
            stages = [f"{mean(lambda f: f['stages'].get(st, {}).get('wall_s', 0.0)):.1f}" for st in STAGES]
            lines += [f"| {budget} | {e} | {m} | {mean(lambda f: f['wall_s']):.0f} | {mean(cpu_seconds):.0f} | "
                      f"{mean(lambda f: f['peak_rss_mb']):.0f} | " + " | ".join(stages) + " |"]
    prepared = [read_json(p) for p in sorted(glob.glob(os.path.join(glob.escape(out), "*", "_shared", "*",
                                                                    "prepare.json")))]
    prep_wall = sum(sum(v["wall_s"] for v in p["stages"].values()) for p in prepared)
    methods = [m for m in (*pirig.METHODS, *ABLATIONS) if any(m in b for b in per_budget.values())]
    lines += ["", "Wall seconds per run, min-max over envs and seeds:", "",
              "| budget | " + " | ".join(METHOD_LABEL.get(m, m) for m in methods) + " |",
              "|---" * (1 + len(methods)) + "|"]
    for budget, by_method in sorted(per_budget.items()):
        lines.append(f"| {budget} | " + " | ".join(f"{min(by_method[m]):.0f}-{max(by_method[m]):.0f}"
                                                   if m in by_method else "" for m in methods) + " |")
    lines += ["", f"The job: {sum(len(r) for r in res.values())} runs, {total[0]:.0f} s of wall time and "
              f"{total[1]:.0f} s of CPU summed over the runs, and {len(prepared)} shared preparations (data, judge, "
              f"beta-VAE) {prep_wall:.0f} s wall, {sum(map(cpu_seconds, prepared)):.0f} s CPU: "
              f"{(total[0] + prep_wall) / 3600:.2f} h of one core."]
    return lines


def report(out):
    """Write OUT/report.md with Table 1, the figures and the ablations from whatever runs OUT holds."""
    res = load_results(out)
    if not res:
        raise SystemExit(f"run_all.py: no finished runs under {out!r}")
    lines = ["# PI-RIG reproduction report", "",
             f"Generated by `run_all.py` from the runs under `{out}`. Mean ± 95% CI over seeds "
             "(t-interval; no interval for one seed). 'paper' = the paper's Table 1, which has no hand "
             "distance, success, moved or validity columns.", "", *code_lines(res),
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
    frames = sorted({f.get("config", {}).get("check_frames", 500) for runs in res.values() for f, _ in runs})
    lines += ["## VAE check: are the prior goals goals?", "", f"On {' / '.join(map(str, frames))} frames no VAE "
              "trained on: the aggregate "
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
    lines += time_lines(res, out)
    pirig.write_atomic(os.path.join(out, "report.md"), "\n".join(lines) + "\n")
    return os.path.join(out, "report.md")


# --- Benchmark: each hot stage's throughput beside the matmul ceiling of its own shapes ----------
def gemm_shapes(fn):
    """Run fn once; the (M, K, N, passes) of every Linear / Conv2d / ConvTranspose2d call in it, passes = 1 for the
    forward product plus one per backward product (weight and input gradients) that autograd will compute."""
    shapes = []

    def hook(module, inputs, output):
        if not isinstance(module, (torch.nn.Linear, torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
            return
        x, w = inputs[0], module.weight
        passes = 1 + torch.is_grad_enabled() * (int(w.requires_grad) + int(x.requires_grad))
        if isinstance(module, torch.nn.Linear):
            shapes.append((x.numel() // x.shape[-1], x.shape[-1], w.shape[0], passes))
        elif isinstance(module, torch.nn.Conv2d):  # im2col: (B*Ho*Wo) x (Cin*kh*kw) x Cout
            shapes.append((output[:, 0].numel(), w[0].numel(), w.shape[0], passes))
        elif isinstance(module, torch.nn.ConvTranspose2d):  # (B*Hi*Wi) x Cin x (Cout*kh*kw)
            shapes.append((x[:, 0].numel(), w.shape[0], w[0].numel(), passes))

    handle = torch.nn.modules.module.register_module_forward_hook(hook)
    try:
        fn()
    finally:
        handle.remove()
    return shapes


def best_seconds(fn, repeat=5, min_time=0.2):
    """The fastest of `repeat` timings of fn (each averaged over enough calls to last min_time)."""
    fn()
    n = max(1, int(min_time / max(timed(fn), 1e-6)))
    return min(timed(fn, n) for _ in range(repeat))


def timed(fn, n=1):
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def ceiling_seconds(shapes):
    """The time of the same matrix products alone (torch.mm, one thread): the stage's floor on this core."""
    seconds = {}
    for m, k, n, _ in shapes:
        if (m, k, n) not in seconds:
            a, b = torch.randn(m, k), torch.randn(k, n)
            seconds[m, k, n] = best_seconds(lambda: torch.mm(a, b), repeat=3, min_time=0.02)
    return sum(passes * seconds[m, k, n] for m, k, n, passes in shapes)


def bench():
    """python run_all.py --bench: each hot stage's throughput on this machine, beside its matmul ceiling."""
    import agent
    import vae
    torch.set_num_threads(1)
    env, rng = envs.make("pusher"), np.random.default_rng(0)
    data = vae.prepare_data(envs.collect(env, 256, rng, pirig.physics.PHYSICS["pusher"].act, log=None))
    td3 = agent.TD3(6, 6, 2)
    batch = dict(obs=rng.standard_normal((256, 6), np.float32), goal=rng.standard_normal((256, 6), np.float32),
                 next_obs=rng.standard_normal((256, 6), np.float32),
                 action=rng.uniform(-1, 1, (256, 2)).astype(np.float32),
                 reward=rng.standard_normal(256).astype(np.float32), done=np.zeros(256, np.float32))
    models = {m: pirig.vae.build_vae(m, "pusher", env.camera_matrix(), data["state"])
              for m in ("rig", "ccrig", "pirig")}
    opts = {m: torch.optim.Adam(v.parameters(), 1e-3) for m, v in models.items()}

    def vae_step(m):
        loss, _ = models[m].loss(vae.make_batch(data, np.arange(64)))
        opts[m].zero_grad()
        loss.backward()
        opts[m].step()

    x1024 = np.concatenate([data["image"]] * 4)
    x64, x1 = x1024[:64], x1024[:1]
    stages = [("VAE fit, beta-VAE (RIG)", "images", 64, lambda: vae_step("rig")),
              ("VAE fit, CC-VAE (CC-RIG)", "images", 64, lambda: vae_step("ccrig")),
              ("VAE fit, p3-VAE (PI-RIG)", "images", 64, lambda: vae_step("pirig")),
              ("TD3 update, batch 256", "updates", 1, lambda: td3.update(batch)),
              ("encode, batch 64", "frames", 64, lambda: torch.no_grad()(models["rig"].encode)(x64)),
              ("encode, batch 1", "frames", 1, lambda: torch.no_grad()(models["rig"].encode)(x1)),
              ("encode, batch 1024", "frames", 1024, lambda: torch.no_grad()(models["rig"].encode)(x1024)),
              ("Skew-Fit p(x), batch 32", "frames", 32, lambda: vae.skew_log_p(models["rig"], x64[:32], K=10)),
              ("Skew-Fit p(x), batch 256", "frames", 256, lambda: vae.skew_log_p(models["rig"], x1024[:256], K=10)),
              ("actor, batch 1", "calls", 1, lambda: td3.act(batch["obs"][0], batch["goal"][0]))]
    print(f"run_all.py --bench: one torch thread, {cores()} cores here | stage: throughput | the same matrix "
          "products alone | share of that ceiling")
    for name, unit, n, fn in stages:
        sec, floor = best_seconds(fn), ceiling_seconds(gemm_shapes(fn))
        print(f"{name:26s} {n / sec:9.0f} {unit}/s | ceiling {n / floor:9.0f} {unit}/s | {floor / sec:4.0%}")
    for name in envs.ENVS:
        e = envs.make(name)
        e.reset(seed=0)
        a = rng.uniform(-1, 1, e.action_dim)
        print(f"env step + 84x84 render, {name:9s} {1 / best_seconds(lambda: e.step(a)):7.0f} steps/s "
              f"| step alone {1 / best_seconds(lambda: e.step(a, render=False)):7.0f} steps/s")
        e.close()
    band = best_seconds(lambda: pirig.band_pass(x64)) / 64
    print(f"judge: band_pass {1 / band:.0f} frames/s")
    env.close()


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
    p.add_argument("--workers", type=int, default=cores(), help="parallel runs, one torch thread and one core each "
                   "(default: the cores this machine gives the job)")
    p.add_argument("--out", default=None, help="results folder (default: results, --quick: results_quick)")
    p.add_argument("--shard", type=parse_shard, default=(0, 1), help="i/n: run only the i-th of n slices of the runs")
    p.add_argument("--report-only", action="store_true", help="only aggregate the finished runs under --out")
    p.add_argument("--bench", action="store_true", help="print each hot stage's throughput beside its matmul ceiling")
    p.add_argument("--rejudge", action="store_true", help="re-judge the runs under --out from their saved VAEs (no RL)")
    args = p.parse_args(argv)
    for flag, value in (("--workers", args.workers), ("--epochs", args.epochs)):
        if value is not None and value < 1:
            p.exit(2, f"run_all.py: {flag} must be >= 1\n")
    if args.workers is not None and args.workers > cores():
        print(f"run_all.py: --workers {args.workers} is more than the {cores()} cores here: runs will slow each other")
    args.methods = ["pirig", *ABLATIONS] if args.ablations else args.methods
    args.budget = args.budget or ("quick" if args.quick else "default")
    args.seeds = args.seeds if args.seeds is not None else ([0] if args.budget == "quick" else [0, 1, 2])
    args.out = args.out or ("results" if args.budget == "default" else f"results_{args.budget}")
    return args


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if args.bench:
        return bench()
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # kill = Ctrl-C: the workers stop too
    for d in sorted(glob.glob(os.path.join(args.out, "*", "*", "seed*", "vae.pt"))) if args.rejudge else []:
        env_name, _, seed = d.split(os.sep)[-4:-1]  # OUT/<env>/<method>/seed<k>/vae.pt: a latent method's run
        try:
            pirig.rejudge(os.path.dirname(d), os.path.join(args.out, env_name, "_shared", seed),
                          lambda m: print(m, flush=True))
        except pickle.UnpicklingError:
            print(f"run_all.py: skipping {os.path.dirname(d)}: its vae.pt is not a plain state dict (torch.load with "
                  "weights_only=True refused it: UnpicklingError); re-run it", flush=True)
        except (OSError, ValueError, KeyError, TypeError, RuntimeError) as e:  # a truncated file, a missing key
            print(f"run_all.py: skipping {os.path.dirname(d)}: its final.json or vae.pt is not a finished run's "
                  f"({type(e).__name__}: {str(e)[:100]}); re-run it", flush=True)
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
