"""PI-RIG and its four baselines end to end: the pipeline of the paper's Fig. 1.

Paper: Nguyen et al., "Physically-Grounded Goal Imagination: Physics-Informed VAE for
Self-Supervised RL" (PI-RIG), Secs. 4.5 and 5.

Stages (Fig. 1): (1) exploration data (envs.collect) -> (2) the method's VAE (vae.py) -> (3) TD3 + HER in the method's
goal space with the method's goal sampler (agent.py) -> (4) evaluation on fixed goal images every epoch. What differs
between the methods lives in one goal-space class each (`GOAL_SPACES`): what the agent observes, how a goal is proposed,
how HER's "env" relabel goals are drawn, and the reward.

  pirig    p3-VAE (Eqs. 5-10), goals by Eq. (11) (Sec. 4.5's four steps: `pirig_goal`), reward
           -||z_I - z_g,I|| (z_E is appearance, not part of a goal).
  rig      beta-VAE, goals z_g ~ N(0, I), reward -||z - z_g|| (Nair et al. 2018; Eq. 4).
  skewfit  beta-VAE retrained online on replay frames drawn ~ p^(x)^alpha, alpha = -0.25 (half of each batch from
           the exploration frames); its exploration goals are such frames (Pong et al. 2020).
  ccrig    context-conditioned VAE, z_g = [z ~ N(0, I), c(x_0)] (Nair et al. 2020).
  oracle   true states; goal and reward -||s - s_g|| on the true goal s_g = [hand, object].

Metrics at the last step of each evaluation episode: object and hand distance, VAE distance
||mu(x_T) - z_g||, multiworld's image distance ||x_T - x_g||_2 (pixels in [0, 1]), success; beyond
the paper, the share of episodes that moved the object, the "not moved" reference, the goal validity
rate of the imagined goals (`render_compare`) and the VAE check (`vae_check`). Config's sampler,
her_env_goals, w_*, stop_gradient and rig_labels switch PI-RIG's parts off one at a time (run_all.py).
"""
import argparse
import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
import resource
import subprocess
import time

import numpy as np
import torch
import torch.nn as nn

import envs
import physics
import vae
from agent import TD3, HERBuffer, TD3Config, add_config_args, arg, config_from_args

METHODS = ("pirig", "rig", "skewfit", "ccrig", "oracle")


@dataclasses.dataclass
class Config:
    """A run's budget and hyper-parameters in the order of Fig. 1's stages; each field is a `python pirig.py` flag."""
    n_collect: int = arg(10_000, "frames of exploration data for VAE training (RIG: 10k)")
    labelled_fraction: float = arg(0.1, "share of frames keeping their simulator state z_I* (Eq. 8)")
    vae_epochs: int = arg(12, "passes of PI-RIG's p3-VAE over the collected frames")
    beta_vae_epochs: int = arg(48, "passes of the beta- / CC-VAE (RIG, Skew-Fit, CC-RIG); the pusher's hand shows from ~24")
    kl_warmup: tuple = arg((100, 200), "beta- / CC-VAE KL warm-up: steps at weight 0, then steps ramping it to 1")
    vae_batch: int = arg(64, "VAE minibatch")
    dim_E: int = arg(2, "|z_E| of the p3-VAE; every latent method gets |z_I| + |z_E| dims (CC-RIG: z, and c of half)")
    epochs: int = arg(30, "RL epochs (paper: 300); one evaluation per epoch; 0: the VAE and its pictures only")
    steps_per_epoch: int = arg(1000, "env steps per epoch")
    explore_starts: float = arg(0.5, "share of training episodes from env.reset(explore=True)")
    n_candidates: int = arg(100, "N, candidates from p(z) per PI-RIG goal (Sec. 4.5 step 1)")
    sampler: str = arg("PR", "PI-RIG's candidate weights: 'PR' (Eq. 11), 'P', 'R', 'top1' or 'none' (p(z))")
    horizon: int = arg(0, "control steps of R's RK4 rollout (Eq. 11); 0: the episode length")
    her_env_goals: str = arg("sampler", "PI-RIG's HER 'env' goals: 'sampler' (an Eq. 11 pool) or 'prior' (N(0, I))")
    w_constraint: float = arg(10.0, "p3-VAE physics loss: weight of the constraint term (Alg. 1, l. 7)")
    w_ode: float = arg(10.0, "p3-VAE physics loss: weight of the ODE-consistency term")
    w_energy: float = arg(10.0, "p3-VAE physics loss: weight of the energy-bound term (Sec. 4.4)")
    stop_gradient: bool = arg(True, "U(x) of Eq. (9) leaves the decoder alone (p3-VAE's stop-gradient)")
    rig_labels: bool = arg(False, "RIG's beta-VAE also fits L_c on the labelled frames (labels without physics)")
    skew_alpha: float = arg(-0.25, "alpha of Skew-Fit's weights p^(x)^alpha (its paper: -1)")
    skew_K: int = arg(10, "importance samples of Skew-Fit's p^(x)")
    skew_pool: int = arg(1000, "replay frames scored by p^(x) at each Skew-Fit retrain")
    skew_retrain_every: int = arg(3, "epochs between Skew-Fit's online VAE retrains")
    skew_retrain_steps: int = arg(100, "gradient steps of one Skew-Fit retrain")
    skew_explore_share: float = arg(0.5, "share of each Skew-Fit retrain batch drawn from the exploration frames "
                                         "(rlkit: 0; with 0 its VAE loses the pusher's hand at the first retrain)")
    eval_goals: int = arg(10, "fixed evaluation goals (the same for every method)")
    eval_seed: int = arg(10_000, "seed of the evaluation goals and resets, separate from training")
    validity_goals: int = arg(1000, "imagined goals judged for the goal validity rate (0: no judge)")
    check_frames: int = arg(500, "exploration frames of the VAE check (vae_check)")
    judge_frames: int = arg(2000, "exploration frames of the validity judge's own (the same at every budget)")
    judge_calib_frames: int = arg(2000, "frames of the judge's calibration exploration (every 5th is used)")
    judge_sweeps: int = arg(5, "coordinate-descent sweeps of the judge's render-and-compare")
    regressor_epochs: int = arg(8, "passes of the validity judge's state regressor over its frames")
    seed: int = arg(0, "seed of the run; every other seed derives from it (seeds_of)")
    cache_dir: str = arg("", "folder caching the per-(env, seed) data and judge ('' = no cache)")
    td3: TD3Config = dataclasses.field(default_factory=TD3Config, metadata=dict(help="the agent (agent.py)"))


# --- Seeds: every seed of a run is named here -------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Seeds:
    run: int         # torch's global state (the VAE's, and TD3's initial weights), the training rng, prior draws
    data: int        # stage 1: the exploration data (shared by every method of an env and seed)
    judge: int       # the validity judge's frames and initialisation
    judge_calib: int  # the judge's calibration frames: an exploration of their own (unseen by its regressor)
    agent: int       # TD3's exploration noise
    eval_goals: tuple  # the fixed evaluation goals
    eval_reset: int  # reset seed of evaluation episode 0; episode i resets with eval_reset + i


def seeds_of(cfg):
    """The derived seeds of a run (a prime stride keeps the evaluation resets of seeds apart; the
    judge's offsets keep its frames apart from every seed's data)."""
    s = cfg.seed
    return Seeds(run=s, data=s + 1, judge=1_000_000 + s, judge_calib=2_000_000 + s, agent=s,
                 eval_goals=(cfg.eval_seed, s), eval_reset=cfg.eval_seed + 7919 * s)


def seed_everything(seed):
    """The one seeding function: numpy's and torch's global generators."""
    np.random.seed(seed)
    torch.manual_seed(seed)


# --- Plumbing: which code made a run -----------------------------------------------------------
MODULES = ("pirig.py", "vae.py", "physics.py", "agent.py", "envs.py", "run_all.py")


def code_version():
    """What made a run: "hash", SHA-256 (12 hex digits) of the six modules' bytes; "commit", the git commit of their
    folder if it is a checkout (else None); "dirty", whether a module differs from that commit."""
    here = os.path.dirname(os.path.abspath(__file__))
    digest = hashlib.sha256()
    for name in MODULES:
        with open(os.path.join(here, name), "rb") as f:
            digest.update(f.read())
    git = lambda *a: subprocess.run(["git", "-C", here, *a], capture_output=True, text=True)  # noqa: E731
    try:
        head = git("rev-parse", "HEAD")
        commit = head.stdout.strip() if head.returncode == 0 else None
        dirty = bool(commit) and bool(git("status", "--porcelain", "--", *MODULES).stdout.strip())
    except OSError:  # no git on this machine
        commit, dirty = None, False
    return dict(hash=digest.hexdigest()[:12], commit=commit, dirty=dirty)


# --- Plumbing: atomic files (an interrupted run never leaves a half-written result) -----------
def write_atomic(path, data):
    """Write bytes, str or what data(file) writes (a callable) to path through a temporary file and a rename."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        if callable(data):
            data(f)
        else:
            f.write(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)


def save_torch_atomic(obj, path):
    """torch.save of plain tensors, numbers and dicts (loadable with weights_only=True), atomically."""
    write_atomic(path, lambda f: torch.save(obj, f))


def write_csv_atomic(path, rows):
    """rows (a list of dicts with the same keys, numbers as values) as CSV, atomically."""
    write_atomic(path, "".join(",".join(map(str, r)) + "\n" for r in [list(rows[0]), *(r.values() for r in rows)]))


def cached(path, make, load, save):
    """Load path if it exists, else make() and save it (atomically); cache off when path is None. The runs of one
    (env, seed) share a cache: the first to need an object takes its lock file and makes it, the others wait, then load
    it (nothing is made twice, whatever the order in which the runs reach it)."""
    if not path:
        return make()
    with locked(path):
        if os.path.exists(path):
            return load(path)
        obj = make()
        save(obj, path)
        return obj


@contextlib.contextmanager
def locked(path):
    """Hold the lock file path.lock (every process on a file system whose flock it shares waits for it)."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(f"{path}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        yield


class StageClock:
    """Wall and process-CPU seconds per stage of a run: `with clock("td3_updates"): ...` adds the block's time to
    that stage. summary() -> final.json's "stages" (with "other": the wall time in no stage) and the peak memory."""

    def __init__(self):
        self.seconds, self.start = {}, time.perf_counter()
        peak_rss_mb(reset=True)

    @contextlib.contextmanager
    def __call__(self, stage):
        wall, cpu = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            w, c = self.seconds.get(stage, (0.0, 0.0))
            self.seconds[stage] = (w + time.perf_counter() - wall, c + time.process_time() - cpu)

    def summary(self):
        stages = {k: dict(wall_s=round(w, 2), cpu_s=round(c, 2)) for k, (w, c) in self.seconds.items()}
        other = time.perf_counter() - self.start - sum(w for w, _ in self.seconds.values())
        return dict(stages={**stages, "other": dict(wall_s=round(other, 2))}, peak_rss_mb=peak_rss_mb())


def peak_rss_mb(reset=False):
    """The peak resident memory of this process, MB: Linux's VmHWM, which reset=True (a run's start) sets back to the
    memory in use, so that runs in one process each report their own; elsewhere ru_maxrss (since the process began)."""
    try:
        if reset:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
        with open("/proc/self/status") as f:
            return round(next(int(line.split()[1]) for line in f if line.startswith("VmHWM")) / 1024, 1)  # kB
    except (OSError, StopIteration):
        return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


# --- Stages 1-2: data and the method's VAE ----------------------------------------------------
def collect_dataset(env, cfg):
    """Fig. 1 stage 1: exploration frames with their states; cached per (env, seed)."""
    def make():
        return envs.collect(env, cfg.n_collect, np.random.default_rng(seeds_of(cfg).data),
                            physics.PHYSICS[env.name].act)

    def save(d, p):
        write_atomic(p, lambda f: np.savez(f, **d))

    def load(p):
        with np.load(p) as z:
            return {k: z[k] for k in z.files}

    path = cfg.cache_dir and os.path.join(cfg.cache_dir, f"data_{env.name}_{cfg.n_collect}.npz")
    return cached(path, make, load, save)


def fit_vae(method, env, data, cfg, log=print):
    """Fig. 1 stage 2: the method's image model trained on the exploration frames -> (model, history);
    cached per (env, seed) under what decides it, so an ablation of the sampler reuses PI-RIG's."""
    model = vae.build_vae(method, env.name, env.camera_matrix(), data["state"], **vae_options(cfg))
    epochs = cfg.vae_epochs if method == "pirig" else cfg.beta_vae_epochs
    # Skew-Fit's VAE starts as RIG's (the same beta-VAE, seed and frames): one fit serves both
    decides = [env.name, "rig" if method == "skewfit" else method, cfg.n_collect, cfg.labelled_fraction, epochs,
               cfg.vae_batch, *vae_options(cfg).values(), *([] if method == "pirig" else cfg.kl_warmup)]
    path = cfg.cache_dir and os.path.join(cfg.cache_dir, "vae_" + "_".join(map(str, decides)).replace(" ", "") + ".pt")

    def make():
        vae_data = vae.prepare_data(data, cfg.labelled_fraction, seed=cfg.seed)
        return dict(model=model.state_dict(), history=vae.train_vae(model, vae_data, epochs, cfg.vae_batch,
                                                                    seed=cfg.seed, log=log, warm_up=cfg.kl_warmup))

    fit = cached(path, make, lambda p: torch.load(p, weights_only=True), save_torch_atomic)
    model.load_state_dict(fit["model"])
    return model.eval(), fit["history"]


@torch.no_grad()
def vae_check(space, env, cfg, log=print):
    """Are the method's prior goals goals? On cfg.check_frames frames of an exploration no VAE trains on (the judge's
    calibration seed): vae.vae_check (posterior spread per latent dim, collapse) and, per moving part (envs.part_masks),
    the share of real frames and of decoded prior samples z ~ p(z) showing it (>= 4 px), and the median distance (px)
    of its centroid in a frame from that in the frame's reconstruction (84 px where the reconstruction lacks it)."""
    act = physics.PHYSICS[env.name].act
    n = cfg.check_frames
    frames = envs.collect(env, n, np.random.default_rng(seeds_of(cfg).judge_calib), act, log=None)
    x, model = frames["image"], space.model
    x0 = (x[vae.prepare_data(frames)["x0_index"]],) if isinstance(space, CCRIGGoals) else ()  # CC-RIG's context
    out = vae.vae_check(model, x, *x0)
    prior = model.sample_prior(*(x0 or (n,)), generator=torch.Generator().manual_seed(cfg.seed))  # CC: [z, c(x_0)]
    recon = as_uint8(model.decode(model.encode(x, *x0)))
    masks = [envs.part_masks(env.name, im) for im in (x, recon, as_uint8(model.decode(prior)))]
    parts = {}
    for part in envs.PARTS[env.name]:
        (c_real, seen), (c_rec, shown), (_, imagined) = [centroids(m[part]) for m in masks]
        err = np.where(shown[seen], np.linalg.norm(c_real[seen] - c_rec[seen], axis=1), 84.0)
        parts[part] = dict(real=float(seen.mean()), prior=float(imagined.mean()),
                           recon_px=float(np.median(err)) if seen.any() else float("nan"))
    if log is not None:
        log(f"VAE check{' ENCODER COLLAPSED' * out['collapsed']} | spread per dim " + " ".join(f"{s:.2f}" for s in
            out["spread"]) + " | part: real / prior share, recon error (px) | " + " | ".join(
            f"{p} {c['real']:.2f} / {c['prior']:.2f}, {c['recon_px']:.1f}" for p, c in parts.items()))
    return {**{k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in out.items()}, "parts": parts}


def as_uint8(images):
    """Decoded images (B, 3, 84, 84) in [0, 1] -> frames (B, 84, 84, 3) uint8."""
    return (images.clamp(0, 1).permute(0, 2, 3, 1) * 255 + 0.5).byte().numpy()


def centroids(mask):
    """(N, H, W) bool -> centroid (u, v) in px (N, 2) and whether the part shows (>= 4 px) (N,)."""
    count = mask.sum((1, 2))
    u = (mask.sum(1) * np.arange(mask.shape[2])).sum(1) / np.maximum(count, 1)
    v = (mask.sum(2) * np.arange(mask.shape[1])).sum(1) / np.maximum(count, 1)
    return np.stack([u, v], 1), count >= 4


def vae_options(cfg):
    """The keyword arguments of vae.build_vae that a Config sets (latent size and the ablations)."""
    return dict(dim_E=cfg.dim_E, physics_weights=(cfg.w_constraint, cfg.w_ode, cfg.w_energy),
                stop_gradient=cfg.stop_gradient, rig_labels=cfg.rig_labels)


# --- Stage 3: goal samplers -------------------------------------------------------------------
def sir_draw(weights, rng):
    """Sec. 4.5 step 4 (sampling-importance-resampling): an index drawn with prob. ~ `weights` (uniform if all 0)."""
    w = np.asarray(weights, np.float64)
    w = np.where(np.isfinite(w) & (w > 0), w, 0.0)
    total = w.sum()
    if total <= 0:
        return int(rng.integers(len(w)))
    return int(rng.choice(len(w), p=w / total))


@torch.no_grad()
def pirig_scores(model, z, z_now, horizon):
    """P(z_g) and R(z_g | s_t) of Eq. (11) for candidates z (B, N, D) from current latents z_now (B, D),
    both of physical states read through the decoder's f_I^theta (y_now = f_I^theta(mu_I(x_t)))."""
    B, N, D = z.shape
    phys = model.physics
    y_goal = phys.to_ode(model.physical_state(z.reshape(B * N, D)))  # (B, N, D) -> (B*N, ode_dim)
    y_now = phys.to_ode(model.physical_state(torch.as_tensor(z_now)))  # (B, ode_dim)
    y_now = y_now.repeat_interleave(N, 0)  # (B*N, ode_dim), row b*N + i is candidate i of start b
    P = phys.validity(y_goal)
    R = phys.reachability(y_goal, y_now, horizon)
    return P.reshape(B, N).numpy(), R.reshape(B, N).numpy()


SAMPLER_WEIGHTS = {"PR": lambda P, R: P * R, "P": lambda P, R: P, "R": lambda P, R: R,  # Config.sampler:
                   "top1": lambda P, R: (P * R == (P * R).max(-1, keepdims=True)) * 1.0,  # Eq. (11), ablations
                   "none": lambda P, R: np.ones_like(P)}


def pirig_goal(model, z_now, n_candidates, horizon, rng, generator, weights="PR"):
    """Eq. (11): z_g ~ p(z) P(z) R(z | s_t) by Sec. 4.5's four steps, one goal per row of z_now; `weights`: step 4's
    (Config.sampler: P * R, or an ablation's). A goal is a physical state: the candidates draw z_I from the prior and
    keep the current frame's appearance z_E (frames' mu_E are far from N(0, I): a prior z_E paints no valid scene)."""
    B = len(z_now)  # (B, D) current latents
    z = model.sample_prior(B * n_candidates, generator=generator).reshape(B, n_candidates, -1)  # step 1
    z[:, :, model.dim_I:] = torch.as_tensor(z_now)[:, None, model.dim_I:]  # z_E of the current frame
    P, R = pirig_scores(model, z, z_now, horizon)                           # steps 2-3
    w = SAMPLER_WEIGHTS[weights](P, R)
    pick = [sir_draw(w[b], rng) for b in range(B)]                          # step 4: prob. ~ P * R
    return z[np.arange(B), pick].numpy()  # (B, D)


def skew_weights(log_p, alpha):
    """Skew-Fit's sampling weights w_i proportional to p^(x_i)^alpha, normalised (log space)."""
    lw = alpha * np.asarray(log_p, np.float64)
    w = np.exp(lw - lw.max())
    return w / w.sum()


# --- Stage 3: one goal space per method (everything that differs between the methods) ---------
class GoalSpace:
    """RIG's goal space (Nair et al. 2018), the base of the latent methods: the agent observes mu(x) of
    q(z|x) and is rewarded -||z - z_g|| (Eq. 4); the behaviour goal of an episode and HER's "env" relabel
    goals are prior samples z ~ N(0, I). Subclasses change only what differs for their method."""

    latent = True   # does the agent work in a VAE's latent space (else true states, and no frames)
    images = False  # does the replay buffer keep the frames (Skew-Fit re-encodes them)

    def __init__(self, env, model, cfg, rng, generator):
        self.env, self.model, self.cfg, self.rng, self.generator = env, model, cfg, rng, generator
        self.data = None  # the exploration data (train sets it; Skew-Fit's retrains may mix it in)
        self.goal_image = None  # the last episode goal's image, if the method has one (Skew-Fit re-encodes it)
        self.obs_dim = self.goal_dim = model.latent_dim if model is not None else None

    @torch.no_grad()
    def encode(self, images, x0=None):
        """Frames (84, 84, 3) or (B, 84, 84, 3) uint8 -> the agent's latents as float32 numpy (x0: CC-RIG's context)."""
        images = np.asarray(images)
        x = images[None] if images.ndim == 3 else images  # (84, 84, 3) -> (1, 84, 84, 3)
        z = self.latent(x, x0).numpy().astype(np.float32)
        return z[0] if images.ndim == 3 else z

    def latent(self, x, x0):
        """(B, 84, 84, 3) frames -> (B, D) tensor: mu of q(z|x)."""
        return self.model.encode(x)

    def observe(self, obs, x0):
        """What the agent sees of obs; x0 is the episode's first frame (CC-RIG's context)."""
        return self.encode(obs["image"], x0)

    def observe_batch(self, obs, x0):
        """observe of a list of obs at once, one encode; x0 (B, 84, 84, 3): each one's first frame."""
        return self.encode(np.stack([o["image"] for o in obs]), x0)  # (B, 84, 84, 3) -> (B, O)

    def achieved(self, obs, observation):
        """The achieved goal of obs (latent methods: the observation itself)."""
        return observation

    def reward(self, achieved_goal, goal):
        """RIG's reward -||z - z_g||_2 in the latent space (vectorised over leading dims)."""
        return -np.linalg.norm(np.asarray(achieved_goal) - np.asarray(goal), axis=-1)

    def begin_epoch(self, seeds, explore):
        """Called with the reset seeds and exploration-start flags of the epoch's episodes."""

    @torch.no_grad()
    def episode_goal(self, k, obs):
        """The behaviour goal of the epoch's k-th episode, which starts at obs: z_g ~ N(0, I)."""
        return self.model.sample_prior(1, generator=self.generator)[0].numpy()

    def env_goals(self, n, rng, obs=None):
        """HER's "env" relabel goals: n draws of the method's goal distribution (obs: the n transitions' own)."""
        return rng.standard_normal((n, self.goal_dim)).astype(np.float32)

    def end_epoch(self, epoch, buffer):
        """Called after the epoch's episodes and updates, before its evaluation."""

    def epoch_info(self):
        """Extra columns of the epoch's progress.csv row (the same keys every epoch)."""
        return {}

    def eval_goals(self, obs, x_goals, x0):
        """The evaluation goals (goal images x_goals (B, 84, 84, 3)) in the agent's goal space, episodes from obs."""
        return self.encode(x_goals, x0)

    @torch.no_grad()
    def imagined(self, n, data):
        """n latent goals as the method's sampler proposes them (for the goal validity rate)."""
        return self.model.sample_prior(n, generator=self.generator)


class PIRIGGoals(GoalSpace):
    """PI-RIG: behaviour goals from Eq. (11) (pirig_goal) and HER's "env" relabel goals from that distribution: the last
    POOL behaviour goals, each from its episode's start frame (Config.her_env_goals = "prior": N(0, I) as RIG)."""

    POOL = 1000

    def __init__(self, *args):
        super().__init__(*args)
        for key, valid in (("sampler", SAMPLER_WEIGHTS), ("her_env_goals", ("sampler", "prior"))):
            if getattr(self.cfg, key) not in valid:
                raise ValueError(f"{key} must be one of {', '.join(valid)}, got {getattr(self.cfg, key)!r}")
        self.pool = None

    def sample(self, z_now):
        """Eq. (11) goals, one per row of the current latents z_now."""
        return pirig_goal(self.model, z_now, self.cfg.n_candidates, self.cfg.horizon or self.env.max_episode_steps,
                          self.rng, self.generator, self.cfg.sampler)

    def begin_epoch(self, seeds, explore):
        # All of the epoch's goals in one batched RK4 rollout, each from its own first frame
        # (resets are seeded, so the frame is known before the episode runs)
        starts = np.stack([self.env.reset(seed=int(sd), explore=bool(ex))[0]["image"]
                           for sd, ex in zip(seeds, explore)])  # (n_episodes, 84, 84, 3)
        self.goals = self.sample(self.encode(starts))
        if self.cfg.her_env_goals == "sampler":
            self.pool = np.concatenate([self.goals, *([] if self.pool is None else [self.pool])])[:self.POOL]

    def reward(self, achieved_goal, goal):
        """-||z_I - z_g,I||: a goal is the physical state z_I, not the appearance z_E (no action changes it)."""
        I = self.model.dim_I
        return super().reward(np.asarray(achieved_goal)[..., :I], np.asarray(goal)[..., :I])

    def episode_goal(self, k, obs):
        return self.goals[k]

    def env_goals(self, n, rng, obs=None):
        return super().env_goals(n, rng) if self.pool is None else self.pool[rng.integers(len(self.pool), size=n)]

    @torch.no_grad()
    def imagined(self, n, data):
        """Eq. (11) from the current states of n random real frames."""
        starts = data["image"][self.rng.choice(len(data["image"]), n)]
        z_now = self.model.encode(starts).numpy()
        return torch.as_tensor(np.concatenate([self.sample(z_now[i:i + 100]) for i in range(0, n, 100)]))


class CCRIGGoals(GoalSpace):
    """CC-RIG: z_g = [z ~ N(0, I), c(x_0)]; the agent's latent is [mu_z(x | x_0), c(x_0)]."""

    def __init__(self, *args):
        super().__init__(*args)
        self._x0 = self._c = None  # the last context frame(s) encoded, and c(x_0) of it

    def latent(self, x, x0):
        """[mu_z(x | x_0), c(x_0)] of frames x (B, 84, 84, 3) and their context x0, one frame or one per frame; c(x_0)
        is computed once per context array (an episode's first frame, the same object at each of its steps)."""
        x0s = x0[None] if x0.ndim == 3 else x0  # one context for every frame, or one each
        if x0 is not self._x0:
            self._x0, self._c = x0, self.model.context_dist(x0s)[0]  # (1 or B, context_dim)
        return torch.cat([self.model.encode_z(x, x0s), self._c.expand(len(x), -1)], 1)  # (B, z_dim + context_dim)

    @torch.no_grad()
    def episode_goal(self, k, obs):
        return self.model.sample_prior(obs["image"][None], generator=self.generator)[0].numpy()

    def env_goals(self, n, rng, obs=None):
        """[z ~ N(0, I), c(x_0)] with each transition's own context c(x_0), the last context_dim of its observation."""
        return np.concatenate([rng.standard_normal((n, self.model.z_dim)).astype(np.float32),
                               np.asarray(obs)[:, self.model.z_dim:]], 1)

    @torch.no_grad()
    def imagined(self, n, data):
        x0 = data["image"][self.rng.choice(np.flatnonzero(data["episode_start"]), n)]
        return self.model.sample_prior(x0, generator=self.generator)


class SkewFitGoals(GoalSpace):
    """Skew-Fit (Pong et al. 2020): score replay frames by p^(x), draw goals and the online VAE's training data
    proportional to p^(x)^alpha, retrain the VAE, re-encode the replay buffer (its frames and its episodes' goal
    images, as rlkit's buffer does). Until the first retrain the goals are prior samples, as RIG's."""

    images = True

    def __init__(self, *args):
        super().__init__(*args)
        self.pool, self.weights = None, None
        self.opt = torch.optim.Adam(self.model.parameters(), lr=1e-3)  # one optimiser: its state carries over
        self.retrain_log = {"ess": float("nan"), **{f"{p}_prior": float("nan") for p in envs.PARTS[self.env.name]}}

    def score(self, buffer):
        """p^(x) of a fresh uniform draw of skew_pool stored frames -> skewed weights over that pool."""
        idx = buffer.frame_index()
        pick = self.rng.choice(len(idx), min(self.cfg.skew_pool, len(idx)), replace=False)
        self.score_pool(buffer.images[idx[pick, 0], idx[pick, 1]])

    def score_pool(self, pool):
        self.pool = pool  # (P, 84, 84, 3) uint8
        # in chunks of 32 frames (x K samples): 1.0-1.7x the frames/s of 256 on one core (run_all.py --bench)
        log_p = np.concatenate([vae.skew_log_p(self.model, self.pool[i:i + 32], K=self.cfg.skew_K).numpy()
                                for i in range(0, len(self.pool), 32)])
        self.weights = skew_weights(log_p, self.cfg.skew_alpha)

    def end_epoch(self, epoch, buffer):
        """Every skew_retrain_every epochs: score a fresh pool of replay frames with the current model, fit the VAE
        (its beta, its optimiser) to frames drawn ~ p^(x)^alpha, a share skew_explore_share of each batch from the
        exploration frames it was first fitted on, then score a fresh pool with the retrained model (the goals until
        the next retrain), re-encode the buffer and run the VAE check (retrain_log, a column of progress.csv)."""
        if epoch % self.cfg.skew_retrain_every:
            return
        self.score(buffer)
        n_explore = int(round(self.cfg.skew_explore_share * self.cfg.vae_batch))
        self.model.train()
        for _ in range(self.cfg.skew_retrain_steps):
            i = self.rng.choice(len(self.pool), self.cfg.vae_batch - n_explore, p=self.weights)
            j = self.rng.integers(len(self.data["image"]), size=n_explore)
            loss, _ = self.model.loss({"image": torch.as_tensor(np.concatenate([self.pool[i],
                                                                                self.data["image"][j]]))})
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()
        self.model.eval()
        self.score(buffer)
        buffer.relabel_all(lambda imgs: self.encode(imgs))
        check = vae_check(self, self.env, self.cfg, log=None)
        self.retrain_log = {"ess": float(1 / np.sum(self.weights ** 2)),  # effective sample of the pool's weights
                            **{f"{p}_prior": c["prior"] for p, c in check["parts"].items()}}

    def episode_goal(self, k, obs):
        """A replay frame drawn ~ p^(x)^alpha, encoded (before the first retrain: a prior sample); the goal's image
        (a prior sample decoded) goes to the buffer with the episode, to be re-encoded after each retrain."""
        if self.pool is None:
            z = super().episode_goal(k, obs)
            self.goal_image = as_uint8(self.model.decode(torch.as_tensor(z[None])))[0]
            return z
        self.goal_image = self.pool[self.rng.choice(len(self.pool), p=self.weights)]
        return self.encode(self.goal_image)

    def epoch_info(self):
        return self.retrain_log

    @torch.no_grad()
    def imagined(self, n, data):
        """Skew-Fit proposes replay frames drawn ~ p^(x)^alpha, through its VAE (none scored yet: exploration's)."""
        if self.pool is None:
            self.score_pool(data["image"][self.rng.choice(len(data["image"]), self.cfg.skew_pool, replace=False)])
        return self.model.encode(self.pool[self.rng.choice(len(self.pool), n, p=self.weights)])


class OracleGoals(GoalSpace):
    """Oracle: true states, given and rewarded (env.compute_reward) on the whole true goal [hand, object]."""

    latent = False

    def __init__(self, env, model, cfg, rng, generator):
        super().__init__(env, model, cfg, rng, generator)
        self.obs_dim, self.goal_dim = env.state_dim, env.goal_dim
        self.pool = np.stack([env.sample_goal(rng) for _ in range(10_000)]).astype(np.float32)

    def observe(self, obs, x0):
        return obs["state"]

    def achieved(self, obs, observation):
        return obs["achieved_goal"]

    def reward(self, achieved_goal, goal):
        return self.env.compute_reward(achieved_goal, goal)

    def episode_goal(self, k, obs):
        return obs["desired_goal"]

    def env_goals(self, n, rng, obs=None):
        return self.pool[rng.integers(len(self.pool), size=n)]

    def observe_batch(self, obs, x0):
        return np.stack([o["state"] for o in obs])

    def eval_goals(self, obs, x_goals, x0):
        return np.stack([o["desired_goal"] for o in obs])


GOAL_SPACES = dict(pirig=PIRIGGoals, rig=GoalSpace, skewfit=SkewFitGoals, ccrig=CCRIGGoals, oracle=OracleGoals)


# --- Stage 4: evaluation ----------------------------------------------------------------------
def evaluation_goals(env, cfg):
    """The fixed evaluation goals and their images, the same for every method of one seed."""
    rng = np.random.default_rng(list(seeds_of(cfg).eval_goals))
    goals = np.stack([env.sample_goal(rng) for _ in range(cfg.eval_goals)])
    return goals, np.stack([env.render_goal(g) for g in goals])  # images (E, 84, 84, 3) uint8


def image_distance(x, x_goal):
    """||x - x_g||_2 over the flattened image in [0, 1] (multiworld's image distance)."""
    return float(np.linalg.norm((x.astype(np.float32) - x_goal.astype(np.float32)).ravel() / 255.0))


def evaluate(eval_envs, space, agent, eval_goals, seeds):
    """Stage 4: the paper's metrics at the last step of one deterministic episode per fixed goal (means), the share of
    episodes whose object moved over 1 cm, the "not moved" reference (the object distance had it stayed at its
    (seeded) reset), the hand's closest approach to the object (env.hand_object_distance, mean over episodes) and
    the share of the episodes with a goal in the air that lifted the object 1 cm at some step (NaN: no such goal). The episodes run in lockstep, one env each (E of them), behind one batched encode and one actor
    call per step."""
    goals, x_goals = eval_goals
    first = [env.reset(seed=seeds.eval_reset + i, goal=g)[0] for i, (env, g) in enumerate(zip(eval_envs, goals))]
    x0 = np.stack([f["image"] for f in first]) if space.latent else None  # (E, 84, 84, 3): CC-RIG's contexts
    z_g, o, obs = space.eval_goals(first, x_goals, x0), space.observe_batch(first, x0), first
    env0, states = eval_envs[0], np.stack([f["state"] for f in first])
    approach, lifted = env0.hand_object_distance(states), env0.lifted(states)
    for _ in range(env0.max_episode_steps):
        steps = [env.step(a) for env, a in zip(eval_envs, agent.act(o, z_g))]  # (E, A) actions
        obs, infos = [s[0] for s in steps], [s[4] for s in steps]
        o = space.observe_batch(obs, x0)  # obs = next_obs
        states = np.stack([ob["state"] for ob in obs])
        approach, lifted = np.fmin(approach, env0.hand_object_distance(states)), lifted | env0.lifted(states)
        if all(s[2] or s[3] for s in steps):  # truncation is a time limit: every episode has the same length
            break
    obj = env0.object_index
    rows = [dict(object_distance=info["object_distance"], hand_distance=info["hand_distance"],
                 vae_distance=float(np.linalg.norm(z_T - g_)) if space.latent else float("nan"),
                 image_distance=image_distance(ob["image"], x_g), success=float(info["success"]),
                 moved=float(np.linalg.norm(ob["achieved_goal"][obj] - f["achieved_goal"][obj]) > 0.01),  # > 1 cm
                 not_moved_distance=float(np.linalg.norm(f["achieved_goal"][obj] - goal[obj])))  # left at its start
            for ob, info, z_T, g_, x_g, f, goal in zip(obs, infos, o, z_g, x_goals, first, goals)]
    held = env0.lifted(np.stack([env0.goal_to_state(g) for g in goals]))  # goals with the object in the air
    return {**{k: float(np.mean([r[k] for r in rows])) for k in rows[0]}, "closest_approach": float(np.mean(approach)),
            "lifted": float(lifted[held].mean()) if held.any() else float("nan")}


class StateRegressor(nn.Module):
    """The validity judge's reader: a conv net fitted to real frames' normalised states, independent of every VAE."""

    def __init__(self, state_mean, state_std):
        super().__init__()
        self.encoder = vae.ConvEncoder(3)
        self.head = nn.Linear(self.encoder.feature_dim, len(state_mean))
        self.register_buffer("mean", torch.as_tensor(state_mean))  # de-normalisation: state = mean + std * out
        self.register_buffer("std", torch.as_tensor(state_std))

    def forward(self, x):
        return self.head(self.encoder(vae.as_image_tensor(x)))  # (B, S) normalised

    @torch.no_grad()
    def predict(self, x):
        """Frames (uint8 or (B, 3, 84, 84) float) -> states in physical units (numpy)."""
        return torch.cat([self(x[i:i + 256]) * self.std + self.mean for i in range(0, len(x), 256)]).numpy()


def gaussian_blur(x, sigma):
    """(N, 1, H, W) through a separable Gaussian of sigma px (3 sigma each side, edges replicated), as
    B_H x B_W^T with the (n, n) blur matrices B (far faster on a CPU than a one-channel conv2d)."""
    def blur_matrix(n):
        offsets = torch.arange(-int(3 * sigma), int(3 * sigma) + 1.0)
        k = torch.exp(-offsets ** 2 / (2 * sigma ** 2))
        src = (torch.arange(n)[:, None] + offsets.long()).clamp(0, n - 1)  # replicated edges
        return torch.zeros(n, n).scatter_add_(1, src, (k / k.sum()).expand(n, -1))  # (n, n)
    return blur_matrix(x.shape[-2]) @ x @ blur_matrix(x.shape[-1]).T  # (N, 1, H, W)


def band_pass(images, fine=2.0, coarse=8.0):
    """Images (uint8 frames or decoded (B, 3, 84, 84)) -> (B, 3, 84, 84) band-passed per channel: a Gaussian low-pass of
    `fine` px minus one of about `coarse` px (a difference of Gaussians, zero gain for a constant). What is left is
    where the objects are, neither the blur a VAE adds nor a tint or gradient of the background."""
    if len(images) > 256:  # in chunks: bounded memory
        return torch.cat([band_pass(images[i:i + 256], fine, coarse) for i in range(0, len(images), 256)])
    x = vae.as_image_tensor(images)
    B, C, H, W = x.shape
    x = x.reshape(B * C, 1, H, W)
    # the coarse blur at a quarter of the resolution (4x4 means, then sigma / 4), upsampled: ~10x cheaper
    coarse = nn.functional.interpolate(gaussian_blur(nn.functional.avg_pool2d(x, 4), coarse / 4), size=(H, W),
                                       mode="bilinear", align_corners=False)
    return (gaussian_blur(x, fine) - coarse).reshape(B, C, H, W)


@torch.no_grad()
def render_compare(judge, env, images, start=None, valid=True):
    """Render-and-compare: the valid simulator state that best explains each image, and how well -> (distances (B,),
    renders (B, 84, 84, 3) uint8, states). Start from `start` or the judge's reading, moved to the nearest valid state
    (env.nearest_valid); refine it by coordinate descent on the distance, steps from 4x the regressor's error on new
    frames per component, halved at each of judge["sweeps"] sweeps. Distance: L2 between image and render after
    band_pass. valid=False: over states of any kind, nothing projected (a puck inside the hand, a joint past its
    limit)."""
    project = env.nearest_valid if valid else (lambda s: np.asarray(s, np.float32))
    target = band_pass(images)

    def score(states, rows):
        r = np.stack([env.render(s) for s in states[rows]])
        return (target[rows] - band_pass(r)).flatten(1).norm(dim=1).numpy(), r

    states = project(judge["model"].predict(images) if start is None else start)
    d, renders = score(states, np.arange(len(states)))
    step = 2.0 * np.array(list(judge["error"].values()), np.float32)
    for k in range(judge.get("sweeps", Config.judge_sweeps)):
        for j, sign in [(j, sg) for j in range(env.state_dim) for sg in (1, -1)]:
            cand = project(states + sign * step[j] * 2.0 ** (1 - k) * np.eye(env.state_dim, dtype=np.float32)[j])
            rows = np.flatnonzero(np.abs(cand - states).max(1) > 1e-7)  # the projection may undo a step
            if len(rows):
                dc, rc = score(cand, rows)
                won = dc < d[rows]
                better = rows[won]
                states[better], renders[better], d[better] = cand[better], rc[won], dc[won]
    return d, renders, states


def train_state_regressor(data, calib, env, cfg, log=print):
    """The validity judge of one (env, seed): a state regressor fitted on the frames of `data`, and tau, the 95th
    percentile of validity_gap on half of `calib`, real frames of a separately seeded exploration (no method sets tau,
    and the regressor has seen none of them), and tau_residual, about the most part pixels the best valid render leaves
    unexplained there (unexplained) -> dict(model, tau, tau_residual, error per state component, acceptance of calib's other half and of the
    empty scene)."""
    seed_everything(seeds_of(cfg).judge)
    rng = np.random.default_rng(seeds_of(cfg).judge)
    mean, std = vae.state_normaliser(data["state"])
    model = StateRegressor(mean, std)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    target = torch.as_tensor((data["state"] - mean) / std, dtype=torch.float32)
    train, t0 = np.arange(len(target)), time.time()
    for epoch in range(cfg.regressor_epochs):
        rng.shuffle(train)
        for i in range(0, len(train) - 63, 64):
            b = train[i:i + 64]
            loss = ((model(torch.as_tensor(data["image"][b])) - target[b]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    half = len(calib["image"]) // 2  # tau from the first half of the segments, the check on the rest
    err = np.abs(model.eval().predict(calib["image"][:half]) - calib["state"][:half]).mean(0)
    names = envs.SCENE[env.name]["state_names"]
    judge = dict(model=model, error={k: float(e) for k, e in zip(names, err)}, sweeps=cfg.judge_sweeps)
    gap, _, renders, _ = validity_gap(judge, env, calib["image"][:half])
    judge["tau"] = float(np.quantile(gap, 0.95))
    # unexplained pixels: the 99th percentile on real frames, plus 3 (a part shows from 4 px: centroids)
    judge["tau_residual"] = float(np.quantile(unexplained(env, calib["image"][:half], renders), 0.99)) + 3
    judge.update(real_accept=accept_rate(judge, env, calib["image"][half:]),
                 empty_accept=accept_rate(judge, env, env.render_empty()[None]))
    log(f"[validity judge] {cfg.regressor_epochs} epochs in {time.time() - t0:.0f} s | mean abs error on new "
        "frames " + " ".join(f"{k} {e:.4f}" for k, e in zip(names, err)) + f" | tau {judge['tau']:.3f} | accepts "
        f"new real frames {judge['real_accept']:.3f}, the empty scene {judge['empty_accept']:.0f}")
    return judge


def validity_gap(judge, env, images):
    """How much worse the best valid state explains each image than the best state of any kind (the valid descent starts
    where the other ended) -> (gap (B,), its distance, renders, states): ~0 for a blurred valid scene, large for a
    broken one."""
    d_any, _, states = render_compare(judge, env, images, valid=False)
    d, renders, states = render_compare(judge, env, images, start=env.nearest_valid(states))
    return d - d_any, d, renders, states


def unexplained(env, images, renders, margin=4):
    """What the renders leave unexplained -> (B,): the most pixels of one moving part's colour (envs.part_masks) that
    the image shows farther than `margin` px from where its render draws that part. A valid scene's blur or a render a
    pixel off leaves ~0; a part no state draws (a second puck) leaves its whole area."""
    frames = images if isinstance(images, np.ndarray) else as_uint8(torch.as_tensor(images))
    shown, drawn = envs.part_masks(env.name, frames), envs.part_masks(env.name, renders)
    extra = []
    for part in envs.PARTS[env.name]:
        near = nn.functional.max_pool2d(torch.as_tensor(drawn[part][:, None], dtype=torch.float32), 2 * margin + 1, 1,
                                        margin)[:, 0].numpy() > 0
        extra.append((shown[part] & ~near).sum((1, 2)))
    return np.max(extra, 0)


def judge_accepts(judge, env, images):
    """The judge's verdict -> (accepted (B,) bool, renders): an image is physically valid when a valid state explains
    it within tau as well as a state of any kind does (validity_gap), leaves no more part pixels unexplained than a
    real frame's render does (tau_residual: an image with a part no state draws, a second puck, fails however the two
    descents agree), explains it better than the empty scene does (an image whose objects faded away) and no
    worse than with any one moving part hidden (env.render_without: an image lacking the hand is explained better
    without it; a tie: the part is out of sight)."""
    gap, d, renders, states = validity_gap(judge, env, images)
    target = band_pass(images)
    dist = lambda r: (target - band_pass(r)).flatten(1).norm(dim=1).numpy()  # noqa: E731
    complete = d < dist(env.render_empty()[None])
    for part in envs.PARTS[env.name]:
        complete &= d <= dist(np.stack([env.render_without(s, [part]) for s in states])) + 1e-3
    complete &= unexplained(env, images, renders) <= judge["tau_residual"]
    return (gap <= judge["tau"]) & complete, renders


def accept_rate(judge, env, images):
    """Share of images the render-and-compare judge accepts as physically valid."""
    return float(judge_accepts(judge, env, images)[0].mean())


def validity_judge(env, cfg, log=print):
    """The judge of (env, seed), trained once on its own exploration frames (short segments of 10 steps: many states)
    and on renders of valid states spread over the scene, calibrated on every 5th of cfg.judge_calib_frames of another
    exploration, segmented as the methods' data; cached."""
    name = (f"judge_{env.name}_{cfg.judge_frames}+gap+resid+empty+parts+calib{cfg.judge_calib_frames}_{cfg.regressor_epochs}"
            f"_sweeps{cfg.judge_sweeps}.pt")
    path = cfg.cache_dir and os.path.join(cfg.cache_dir, name)

    def save(judge, p):  # a plain state dict and numbers: loading it runs no code
        save_torch_atomic({**judge, "model": judge["model"].state_dict()}, p)

    def load(p):
        judge = torch.load(p, weights_only=True)
        model = StateRegressor(np.zeros(env.state_dim, np.float32), np.ones(env.state_dim, np.float32))
        model.load_state_dict(judge["model"])
        return {**judge, "model": model.eval()}

    def make():
        seeds, act = seeds_of(cfg), physics.PHYSICS[env.name].act
        data = envs.collect(env, cfg.judge_frames, np.random.default_rng(seeds.judge), act, reset_every=10, log=log)
        # + renders of valid states over the explored box widened by half each side (else a puck at a wall is misread)
        lo, hi, rng = data["state"].min(0), data["state"].max(0), np.random.default_rng((seeds.judge, 1))
        states = env.nearest_valid(rng.uniform(1.5 * lo - 0.5 * hi, 1.5 * hi - 0.5 * lo, data["state"].shape))
        data = dict(state=np.concatenate([data["state"], states]),
                    image=np.concatenate([data["image"], np.stack([env.render(s) for s in states])]))
        calib = envs.collect(env, cfg.judge_calib_frames, np.random.default_rng(seeds.judge_calib), act, log=None)
        return train_state_regressor(data, {k: v[::5] for k, v in calib.items()}, env, cfg, log)

    return cached(path, make, load, save)


def prepare_shared(env_name, cfg, beta_vae=False, log=print):
    """Fill cfg.cache_dir with what the methods of one (env, seed) share: the data, RIG's beta-VAE if beta_vae (RIG and
    Skew-Fit start from it) and the judge -> the stage clock's summary."""
    env, clock = envs.make(env_name), StageClock()
    log(f"[{env_name}/seed{cfg.seed}] collecting {cfg.n_collect} frames, " + "fitting RIG's beta-VAE, " * beta_vae +
        "training the validity judge")
    with clock("data"):
        data = collect_dataset(env, cfg)
    if beta_vae:
        with torch.random.fork_rng(devices=[]), clock("vae_fit"):
            seed_everything(seeds_of(cfg).run)  # as train() seeds it before its fit
            fit_vae("rig", env, data, cfg, log=lambda s: log(f"[rig/{env_name}/seed{cfg.seed}] {s}"))
    if cfg.validity_goals:
        with clock("judge"):
            validity_judge(env, cfg, log)
    env.close()
    return clock.summary()


def save_pairs(left, right, accepted, path, n=24, cols=4):
    """PNG grid of n image pairs side by side (each (B, 3, 84, 84) in [0, 1] or (B, 84, 84, 3) uint8),
    every pair framed green (the judge accepted it) or red (rejected)."""
    from PIL import Image  # Pillow comes with matplotlib
    n = min(n, len(left))
    tiles = np.ones((-(-n // cols) * cols, 90, 174, 3), np.float32)  # blank tiles pad the last row
    for k in range(n):
        tiles[k] = (0.2, 0.7, 0.2) if accepted[k] else (0.85, 0.15, 0.15)
        for x0, im in ((3, left[k]), (87, right[k])):
            im = np.asarray(im)
            tiles[k, 3:87, x0:x0 + 84] = im / 255.0 if im.dtype == np.uint8 else im.transpose(1, 2, 0)
    rows = tiles.reshape(-1, cols, 90, 174, 3).transpose(0, 2, 1, 3, 4)  # (R, 90, C, 174, 3)
    image = Image.fromarray((rows.reshape(rows.shape[0] * 90, cols * 174, 3) * 255 + 0.5).astype(np.uint8))
    write_atomic(path, lambda f: image.save(f, "png"))


# --- The pipeline -----------------------------------------------------------------------------
def train(env_name, method, cfg=None, out_dir=None, log=print):
    """Fig. 1 for one (env, method, seed): data -> VAE -> RL with the method's goals -> evaluation. Writes to out_dir
    (if given): progress.csv (one row per epoch), final.json, vae.pt, agent.pt, imagined_goals.png, reconstructions.png.
    Returns the final metrics dict (cfg.epochs = 0: the VAE, its pictures and its validity rate only); its "stages"
    hold the wall and CPU seconds of each stage (StageClock)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid methods: {', '.join(METHODS)}")
    cfg = cfg or Config()
    tag, clock, code = f"{method}/{env_name}/seed{cfg.seed}", StageClock(), code_version()  # the code at its start
    torch.set_num_threads(1)
    seeds = seeds_of(cfg)
    seed_everything(seeds.run)
    rng, generator = np.random.default_rng(seeds.run), torch.Generator().manual_seed(seeds.run)
    env, t_start = envs.make(env_name), time.time()
    H = env.max_episode_steps
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)

    # Stages 1-2: exploration data (shared by every method of this env and seed), the method's VAE
    data, model, vae_history = None, None, []
    if method != "oracle":
        log(f"[{tag}] collecting {cfg.n_collect} frames")
        with clock("data"):
            data = collect_dataset(env, cfg)
        with torch.random.fork_rng(devices=[]), clock("vae_fit"):  # the VAE's draws leave the agent's weights alone
            model, vae_history = fit_vae(method, env, data, cfg, log=lambda s: log(f"[{tag}] {s}"))

    # Stage 3: RL in the method's goal space
    space = GOAL_SPACES[method](env, model, cfg, rng, generator)
    space.data = data
    agent = TD3(space.obs_dim, space.goal_dim, env.action_dim, cfg.td3, seed=seeds.agent)
    buffer = HERBuffer(space.obs_dim, space.goal_dim, env.action_dim, H,
                       min(cfg.td3.capacity, cfg.epochs * cfg.steps_per_epoch + H), space.reward,
                       env_goal_sampler=space.env_goals, fractions=cfg.td3.fractions,
                       image_shape=(84, 84, 3) if space.images else None)
    eval_goals, eval_envs = evaluation_goals(env, cfg), [envs.make(env_name) for _ in range(cfg.eval_goals)]
    history, t_env, owed, t_rl = [], 0, 0.0, time.time()
    for epoch in range(1, cfg.epochs + 1):
        t_epoch, steps0 = time.time(), t_env
        t_env, owed = rl_epoch(epoch, env, space, agent, buffer, cfg, rng, t_env, owed, clock)
        with clock("skewfit_retrain" if method == "skewfit" else "end_epoch"):
            space.end_epoch(epoch, buffer)
        # Stage 4: evaluation on the fixed goals
        with clock("evaluation"):
            metrics, now = evaluate(eval_envs, space, agent, eval_goals, seeds), time.time()
        history.append(dict(epoch=epoch, env_steps=t_env, **metrics, **space.epoch_info(),
                            steps_per_s=round((t_env - steps0) / (now - t_epoch), 1), wall_s=round(now - t_start, 1)))
        log(epoch_line(tag, history[-1], (now - t_rl) / epoch * (cfg.epochs - epoch), cfg.epochs)
            + "".join(f" | {k} {v:.2f}" for k, v in space.epoch_info().items()))
        if out_dir:
            write_csv_atomic(os.path.join(out_dir, "progress.csv"), history)

    validity = dict(goal_validity_rate=None, regressor_error=None)
    if space.latent and cfg.validity_goals:
        with clock("judge"):
            validity = goal_validity_rate(env, space, data, cfg, out_dir, tag, log)
    with clock("vae_check"):
        check = vae_check(space, env, cfg, log=lambda s: log(f"[{tag}] {s}")) if space.latent else None
    final = dict(env=env_name, method=method, seed=cfg.seed, code=code, **(history[-1] if history else {}), **validity,
                 vae_check=check, vae_final_loss=vae_history[-1].get("loss") if vae_history else None,
                 eval_goals=eval_goals[0].tolist(), config=dataclasses.asdict(cfg))
    if out_dir:
        if model is not None:
            save_torch_atomic(model.state_dict(), os.path.join(out_dir, "vae.pt"))
        save_torch_atomic(agent.state_dict(), os.path.join(out_dir, "agent.pt"))
    final.update(clock.summary(), wall_s=round(time.time() - t_start, 1))  # (history's last row has one too)
    if out_dir:
        write_atomic(os.path.join(out_dir, "final.json"), json.dumps(final, indent=1))  # last: marks the run done
    for e in (env, *eval_envs):
        e.close()
    return final


def rl_epoch(epoch, env, space, agent, buffer, cfg, rng, t_env, owed, clock):
    """Stage 3, one epoch: training episodes toward the method's goals up to epoch * steps_per_epoch env steps, each
    followed by the gradient steps it owes (Eq. 2, `owed` carries a fraction over) -> (env steps so far, owed)."""
    n_episodes = -(-(epoch * cfg.steps_per_epoch - t_env) // env.max_episode_steps)
    seeds_ep = rng.integers(2 ** 31, size=n_episodes)
    # A share explore_starts of training episodes starts from an exploration start; evaluations never do
    explore = rng.random(n_episodes) < cfg.explore_starts
    with clock("goal_sampling"):
        space.begin_epoch(seeds_ep, explore)
    for k, seed in enumerate(seeds_ep):
        with clock("env_steps"):
            obs, _ = env.reset(seed=int(seed), explore=bool(explore[k]), render=space.latent)
            o, ag, acts, goal, imgs = run_episode(env, space, agent, k, obs, rng, cfg.td3.start_steps - t_env)
            buffer.add_episode(o, ag, acts, goal, images=imgs, goal_image=space.goal_image)
        t_env += len(acts)
        # Eq. (2): the gradient steps owed for this episode's env steps, on HER-relabelled batches
        if t_env >= min(cfg.td3.start_steps, cfg.td3.batch_size):
            owed += cfg.td3.updates_per_step * len(acts)
            with clock("td3_updates"):
                while owed >= 1:
                    agent.update(buffer.sample(cfg.td3.batch_size, rng))
                    owed -= 1
    return t_env, owed


def run_episode(env, space, agent, k, obs, rng, random_steps=0):
    """The epoch's k-th training episode from its first obs, toward the goal the method proposes;
    the first random_steps actions are uniform (TD3's warm-up). -> observations (T+1, O),
    achieved goals (T+1, G), actions (T, A), the goal, and the frames (T+1, 84, 84, 3) or None."""
    x0 = obs["image"]
    o = [space.observe(obs, x0)]
    goal = space.episode_goal(k, obs)  # Fig. 1: the imagined (or true) goal of the episode
    ag, acts, imgs = [space.achieved(obs, o[0])], [], [x0]
    for t in range(env.max_episode_steps):
        a = rng.uniform(-1, 1, env.action_dim).astype(np.float32) if t < random_steps else agent.explore(o[-1], goal)
        obs, _, terminated, truncated, _ = env.step(a, render=space.latent)  # obs = next_obs
        o.append(space.observe(obs, x0))
        ag.append(space.achieved(obs, o[-1]))
        acts.append(a)
        imgs.append(obs["image"])
        if terminated or truncated:  # truncation is a time limit, not a terminal: bootstrap
            break
    return np.stack(o), np.stack(ag), np.stack(acts), goal, np.stack(imgs) if space.images else None


def epoch_line(tag, row, eta, epochs):
    """The progress line of one epoch (row: one row of progress.csv)."""
    return (f"[{tag}] epoch {row['epoch']}/{epochs} | env steps {row['env_steps']} | {row['steps_per_s']:.0f} steps/s"
            f" | object {row['object_distance']:.4f} | hand {row['hand_distance']:.4f} | vae {row['vae_distance']:.3f}"
            f" | image {row['image_distance']:.2f} | success {row['success']:.2f} | ETA {eta:.0f} s")


def goal_validity_rate(env, space, data, cfg, out_dir, tag, log):
    """Beyond the paper: the share of the method's imagined goals (decoded) that the render-and-compare
    judge accepts, beside the judge's acceptance of real frames, of the empty scene and of the method's
    own reconstructions of real frames (the ceiling of this method under this judge)."""
    judge = validity_judge(env, cfg, log=lambda s: log(f"[{tag}] {s}"))
    n_real = min(200, cfg.validity_goals)
    real = data["image"][np.random.default_rng(seeds_of(cfg).judge).choice(len(data["image"]), n_real)]
    with torch.no_grad():
        images = space.model.decode(space.imagined(cfg.validity_goals, data))  # (n, 3, 84, 84)
        recon = space.model.decode(space.model.encode(real))
    valid, renders = judge_accepts(judge, env, images)
    recon_valid = judge_accepts(judge, env, recon)[0]
    out = dict(goal_validity_rate=float(valid.mean()), judge_real_accept=judge["real_accept"],
               judge_empty_accept=judge["empty_accept"], recon_accept=float(recon_valid.mean()),
               judge_tau=judge["tau"], regressor_error=judge["error"])
    log(f"[{tag}] goal validity rate {valid.mean():.3f} of {len(valid)} imagined goals | judge accepts real "
        f"frames {out['judge_real_accept']:.3f}, the empty scene {out['judge_empty_accept']:.0f}, this "
        f"method's reconstructions {out['recon_accept']:.3f}")
    if out_dir:  # each imagined goal beside the judge's render; each real frame beside its reconstruction
        save_pairs(images, renders, valid, os.path.join(out_dir, "imagined_goals.png"))
        save_pairs(real, recon, recon_valid, os.path.join(out_dir, "reconstructions.png"))
    return out


def load_run(run_dir, cache_dir=""):
    """(final, cfg, env, space) of a finished run from its plain files: final.json and vae.pt (a plain state dict,
    loaded with weights_only=True: loading runs no code)."""
    with open(os.path.join(run_dir, "final.json")) as f:
        final = json.load(f)
    c = {k: v for k, v in final["config"].items() if k in Config.__dataclass_fields__}
    cfg = Config(**{**c, "td3": TD3Config(**c["td3"]), "cache_dir": cache_dir})
    method, env, seeds = final["method"], envs.make(final["env"]), seeds_of(cfg)
    model = None
    if method != "oracle":  # (the states only size the label normaliser: its buffers come with the state dict)
        model = vae.build_vae(method, env.name, env.camera_matrix(), np.zeros((2, env.state_dim)), **vae_options(cfg))
        model.load_state_dict(torch.load(os.path.join(run_dir, "vae.pt"), weights_only=True))
        model.eval()
    space = GOAL_SPACES[method](env, model, cfg, np.random.default_rng(seeds.run),
                                torch.Generator().manual_seed(seeds.run))
    return final, cfg, env, space


def rejudge(run_dir, cache_dir, log=print):
    """A finished run's goal validity again under this code's judge (cached in cache_dir, with the data), from its saved
    VAE, no RL: updates final.json and the pictures (Skew-Fit's replay pool is not saved: SkewFitGoals.imagined)."""
    final, cfg, env, space = load_run(run_dir, cache_dir)
    torch.set_num_threads(1)  # as every run: a judge trained on 2 threads differs from one trained on 1
    data = collect_dataset(env, cfg)
    final.update(goal_validity_rate(env, space, data, cfg, run_dir, f"{final['method']}/{env.name}/seed{cfg.seed}", log))
    write_atomic(os.path.join(run_dir, "final.json"), json.dumps(final, indent=1))
    env.close()
    return final


def watch(run_dir, n_goals=3):
    """RUN_DIR/watch.gif: the trained policy's evaluation episodes on the first n_goals fixed goals (evaluate's resets),
    each frame beside its goal image with the object's distance from its goal; matplotlib's Pillow writer."""
    from matplotlib import animation, pyplot as plt
    final, cfg, env, space = load_run(run_dir)
    agent = TD3(space.obs_dim, space.goal_dim, env.action_dim, cfg.td3)
    agent.load_state_dict(torch.load(os.path.join(run_dir, "agent.pt"), weights_only=True))
    (goals, x_goals), seeds, obj = evaluation_goals(env, cfg), seeds_of(cfg), env.object_index
    fig, axes = plt.subplots(1, 2, figsize=(4.2, 2.5))
    shown = [ax.imshow(x_goals[0]) for ax in axes]  # (the agent's frame, its goal)
    for ax in axes:
        ax.axis("off")
    writer, out = animation.PillowWriter(fps=10), os.path.join(run_dir, "watch.gif")
    with writer.saving(fig, out + ".part.gif", dpi=80):
        for i in range(min(n_goals, len(goals))):
            obs, _ = env.reset(seed=seeds.eval_reset + i, goal=goals[i])
            x0 = obs["image"][None] if space.latent else None  # CC-RIG's context (1, 84, 84, 3)
            z_g = space.eval_goals([obs], x_goals[i][None], x0)
            shown[1].set_data(x_goals[i])
            axes[1].set_title(f"goal {i + 1}", fontsize=8)
            for t in range(env.max_episode_steps + 1):
                shown[0].set_data(obs["image"])
                d = np.linalg.norm(obs["achieved_goal"][obj] - goals[i][obj])
                axes[0].set_title(f"{final['method']}, {env.name}, step {t}\nobject {d:.3f} m off", fontsize=8)
                writer.grab_frame()
                if t == env.max_episode_steps:
                    break
                obs, _, terminated, truncated, _ = env.step(agent.act(space.observe_batch([obs], x0), z_g)[0])
                if terminated:
                    break
    plt.close(fig)
    os.replace(out + ".part.gif", out)
    env.close()
    return out


# --- The command line (plumbing) ---------------------------------------------------------------
def main(argv=None):
    p = argparse.ArgumentParser(description="One PI-RIG / baseline run (Fig. 1), or --watch a finished one.")
    p.add_argument("--watch", metavar="RUN_DIR", help="write RUN_DIR/watch.gif of a finished run's policy and exit")
    p.add_argument("--env", default="pusher", choices=envs.ENVS, help="the environment")
    p.add_argument("--method", default="pirig", choices=METHODS, help="the method")
    p.add_argument("--out", default="", help="run folder for progress.csv, final.json, checkpoints "
                   "(default: results/single/ENV/METHOD/seedN; an existing run there is overwritten)")
    add_config_args(p, Config)
    args = p.parse_args(argv)
    if args.watch:
        print(watch(args.watch))
        return
    out = args.out or os.path.join("results", "single", args.env, args.method, f"seed{args.seed}")
    final = train(args.env, args.method, config_from_args(args, Config), out)
    print(json.dumps({k: v for k, v in final.items() if k not in ("config", "eval_goals")}, indent=1))


if __name__ == "__main__":
    main()
