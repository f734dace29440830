"""PI-RIG and its four baselines end to end: the pipeline of the paper's Fig. 1.

Stages (Fig. 1): (1) random interaction data (envs.collect) -> (2) the method's VAE (vae.py) ->
(3) TD3 + HER in the method's goal space with the method's goal sampler (agent.py) -> (4)
evaluation on fixed goal images every epoch. Methods (`METHODS`):

  pirig    p3-VAE (Eqs. 5-10) + the physics-informed sampler of Eq. (11), Sec. 4.4's four steps:
           N candidates z ~ p(z); P = validity of f_I^theta(z_I) under the task physics;
           R = reachability of that state from the current one (RK4 rollout); draw ONE candidate
           with probability proportional to P * R (sampling-importance-resampling, not top-1).
  rig      beta-VAE, goals z_g ~ N(0, I) (Nair et al. 2018; Eq. 4).
  skewfit  beta-VAE retrained online on replay frames drawn proportional to p^(x)^alpha, alpha = -1;
           exploration goals are such frames (Pong et al. 2020).
  ccrig    context-conditioned VAE, z_g = [z ~ N(0, I), c(x_0)] (Nair et al. 2020).
  oracle   true states, and the object part of the true goal (upper bound of the paper's Table 1).

Rewards: latent methods -||z - z_g||_2 (RIG), Oracle -||object - object_g||_2 (Config.oracle_goal;
"state" gives DESIGN.md's -||s - s_g||_2, which stays in the hand-only optimum: README).
Training episodes start from env.reset(explore=True) with probability Config.explore_starts.
Evaluation metrics (shared DESIGN.md): at the last step of each episode on fixed goals, object
distance, hand distance, VAE distance ||mu(x_T) - z_g||, image distance ||x_T - x_g||_2 over the
flattened [0, 1] image (multiworld's definition) and success. Beyond the paper, the goal validity rate: the share of a
method's imagined goals (decoded images) whose state, read by an independent state regressor
trained on real frames, the environment's exact `is_valid` accepts.

References: Nair et al. 2018 (RIG), Pong et al. 2020 (Skew-Fit), Nair et al. 2020 (CC-RIG),
Thoreau et al. 2022 (p3-VAE); the paper, /work/shared/paper/pirig.tex Secs. 4.4, 5.
"""
import argparse
import csv
import dataclasses
import io
import json
import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn as nn

import envs
import vae
from agent import TD3, HERBuffer, TD3Config, oracle_goal_index, set_seed

METHODS = ("pirig", "rig", "skewfit", "ccrig", "oracle")
LATENT_METHODS = METHODS[:4]


@dataclass
class Config:
    """Budget and hyper-parameters of one run; every field is a flag of `python pirig.py`."""
    # Fig. 1, stage 1: random interaction data
    n_collect: int = 10_000          # frames of random exploration for VAE training (RIG: 10k)
    labelled_fraction: float = 0.1   # share of frames keeping their simulator state z_I* (Eq. 8)
    # stage 2: representation
    vae_epochs: int = 12             # passes over the collected frames
    vae_batch: int = 64              # VAE minibatch
    dim_E: int = 2                   # |z_E| of the p3-VAE; every latent method gets |z_I| + |z_E| dims
    # stage 3: RL with imagined goals
    epochs: int = 30                 # RL epochs (paper: 300); one evaluation per epoch
    steps_per_epoch: int = 1000      # env steps per epoch
    explore_starts: float = 0.5      # share of training episodes from env.reset(explore=True) (evaluation: nominal)
    n_candidates: int = 100          # N, candidates from p(z) per PI-RIG goal (Sec. 4.4 step 1)
    skew_alpha: float = -1.0         # alpha of Skew-Fit's weights p^(x)^alpha
    skew_K: int = 10                 # importance samples of Skew-Fit's p^(x)
    skew_pool: int = 1000            # replay frames scored by p^(x) at each Skew-Fit retrain
    skew_retrain_every: int = 3      # epochs between Skew-Fit's online VAE retrains
    skew_retrain_steps: int = 100    # gradient steps of one Skew-Fit retrain
    # stage 4: evaluation
    eval_goals: int = 10             # fixed evaluation goals (the same for every method)
    eval_seed: int = 10_000          # seed of the evaluation goals, separate from training
    validity_goals: int = 1000       # imagined goals judged for the goal validity rate
    regressor_epochs: int = 8        # passes of the independent state regressor over the frames
    oracle_goal: str = "object"      # the Oracle's goal: "object" part of the env goal, or the whole "state"
    seed: int = 0                    # seed of everything else
    cache_dir: str = ""              # where the per-(env, seed) dataset and regressor are cached ("" = none)
    td3: TD3Config = field(default_factory=TD3Config)  # the agent (agent.py)


# ----------------------------------------------------------------------------------------------
# Plumbing: atomic files (an interrupted run never leaves a half-written result)
# ----------------------------------------------------------------------------------------------
def write_atomic(path, data):
    """Write bytes or str to path through a temporary file and a rename."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)


def save_torch_atomic(obj, path):
    buf = io.BytesIO()
    torch.save(obj, buf)
    write_atomic(path, buf.getvalue())


def save_png(fig, path, dpi=110):
    """Save a matplotlib figure as PNG atomically and close it."""
    import matplotlib.pyplot as plt
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    write_atomic(path, buf.getvalue())


def write_csv_atomic(path, rows):
    out = io.StringIO()
    w = csv.DictWriter(out, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_atomic(path, out.getvalue())


def cached(path, make, load, save):
    """Load path if it exists, else make() and save it (atomically); cache off when path is None."""
    if path and os.path.exists(path):
        return load(path)
    obj = make()
    if path:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        save(obj, path)
    return obj


# ----------------------------------------------------------------------------------------------
# Stage 1-2: data and the method's VAE
# ----------------------------------------------------------------------------------------------
def collect_dataset(env, cfg):
    """Fig. 1 stage 1: random-exploration frames with their states; cached per (env, seed)."""
    def make():
        return envs.collect(env, cfg.n_collect, np.random.default_rng(cfg.seed + 1))

    def save(d, p):
        buf = io.BytesIO()
        np.savez(buf, **d)
        write_atomic(p, buf.getvalue())

    def load(p):
        with np.load(p) as z:
            return {k: z[k] for k in z.files}

    path = cfg.cache_dir and os.path.join(cfg.cache_dir, f"data_{cfg.n_collect}.npz")
    return cached(path, make, load, save)


def build_vae(method, env, data, cfg):
    """The method's image model; every latent method gets the p3-VAE's total latent size."""
    dim_I = len(envs.SCENE[env.name]["state_names"])
    latent_dim = dim_I + cfg.dim_E
    if method == "pirig":
        mean, std = vae.state_normaliser(data["state"])
        return vae.P3VAE(env.name, env.camera_matrix(), mean, std, dim_E=cfg.dim_E)
    if method == "ccrig":
        # Half of the latent describes the episode's context x_0 (Nair et al. 2020 use 4 + 4 = 8 of 16)
        return vae.ConditionalVAE(z_dim=latent_dim, context_dim=max(2, latent_dim // 2))
    return vae.BetaVAE(latent_dim=latent_dim)


class Encoder:
    """Frames -> the agent's vectors for one method (mu of q(z|x); CC-RIG: [mu_z, c(x_0)])."""

    def __init__(self, method, model):
        self.method, self.model = method, model

    @torch.no_grad()
    def __call__(self, images, x0=None):
        images = np.asarray(images)
        single = images.ndim == 3
        x = images[None] if single else images  # (84, 84, 3) -> (1, 84, 84, 3)
        if self.method == "ccrig":
            x0 = np.repeat(np.asarray(x0).reshape(1, *x.shape[1:]), len(x), 0)  # one context frame per image
            z = self.model.encode(x, x0)
        else:
            z = self.model.encode(x)
        z = z.numpy().astype(np.float32)
        return z[0] if single else z


def latent_reward(achieved_goal, goal):
    """RIG's reward -||z - z_g||_2 in the latent space (vectorised over leading dims)."""
    return -np.linalg.norm(np.asarray(achieved_goal) - np.asarray(goal), axis=-1)


# ----------------------------------------------------------------------------------------------
# Stage 3: goal samplers
# ----------------------------------------------------------------------------------------------
def sir_draw(weights, rng):
    """Sec. 4.4 step 4: one index drawn with probability proportional to `weights`
    (sampling-importance-resampling); all-zero weights fall back to a uniform draw."""
    w = np.asarray(weights, np.float64)
    w = np.where(np.isfinite(w) & (w > 0), w, 0.0)
    total = w.sum()
    if total <= 0:
        return int(rng.integers(len(w)))
    return int(rng.choice(len(w), p=w / total))


@torch.no_grad()
def pirig_scores(model, z, z_now, horizon):
    """P(z_g) and R(z_g | s_t) of Eq. (11) for candidates z (B, N, D) from current latents z_now (B, D).

    Both are read through the decoder's f_I^theta: the candidate's physical state y_g and the
    current state y_now = f_I^theta(mu_I(x_t)); P = exp(-sum w v(y_g)) from the task model's named
    constraint violations, R from an RK4 rollout of the task model over the episode horizon.
    """
    B, N, D = z.shape
    phys = model.physics
    y_goal = phys.to_ode(model.physical_state(z.reshape(B * N, D)))  # (B, N, D) -> (B*N, ode_dim)
    y_now = phys.to_ode(model.physical_state(torch.as_tensor(z_now)))  # (B, ode_dim)
    y_now = y_now.repeat_interleave(N, 0)  # (B*N, ode_dim), row b*N + i is candidate i of start b
    P = phys.validity(y_goal)
    R = phys.reachability(y_goal, y_now, horizon)
    return P.reshape(B, N).numpy(), R.reshape(B, N).numpy()


def pirig_goal(model, z_now, n_candidates, horizon, rng, generator):
    """Eq. (11): z_g ~ p(z) P(z) R(z | s_t) by Sec. 4.4's four steps; one goal per row of z_now."""
    single = np.ndim(z_now) == 1
    z_now = np.atleast_2d(z_now)  # (D,) -> (1, D)
    B = len(z_now)
    z = model.sample_prior(B * n_candidates, generator=generator).reshape(B, n_candidates, -1)  # step 1
    P, R = pirig_scores(model, z, z_now, horizon)                           # steps 2-3
    pick = [sir_draw(P[b] * R[b], rng) for b in range(B)]                   # step 4: prob. ~ P * R
    goals = z[np.arange(B), pick].numpy()  # (B, D)
    return goals[0] if single else goals


@torch.no_grad()
def prior_goal(model, generator, x0=None):
    """RIG: z_g ~ N(0, I) (Eq. 4's prior); CC-RIG: [z ~ N(0, I), c(x_0)] for the episode's first frame."""
    z = model.sample_prior(1, generator=generator) if x0 is None else model.sample_prior(x0[None], generator=generator)
    return z[0].numpy()


def skew_weights(log_p, alpha):
    """Skew-Fit's sampling weights w_i proportional to p^(x_i)^alpha, normalised (log space)."""
    lw = alpha * np.asarray(log_p, np.float64)
    w = np.exp(lw - lw.max())
    return w / w.sum()


class SkewFit:
    """Skew-Fit's online part: score replay frames by p^(x), draw goals and retraining data
    proportional to p^(x)^alpha, retrain the VAE, re-encode the replay buffer."""

    def __init__(self, model, cfg, rng):
        self.model, self.cfg, self.rng = model, cfg, rng
        self.pool, self.weights = None, None
        self.opt = torch.optim.Adam(model.parameters(), lr=1e-3)

    def score(self, buffer):
        """p^(x) of a random subset of the stored frames -> skewed weights over that pool."""
        idx = buffer.frame_index()
        pick = self.rng.choice(len(idx), min(self.cfg.skew_pool, len(idx)), replace=False)
        self.pool = buffer.images[idx[pick, 0], idx[pick, 1]]  # (P, 84, 84, 3) uint8
        log_p = np.concatenate([vae.skew_log_p(self.model, self.pool[i:i + 256], K=self.cfg.skew_K).numpy()
                                for i in range(0, len(self.pool), 256)])
        self.weights = skew_weights(log_p, self.cfg.skew_alpha)

    def retrain(self, buffer, encode):
        """Fit the VAE to frames drawn proportional to p^(x)^alpha, then score a fresh pool with the
        retrained model and refresh the buffer's latents.

        The training draws use the weights of the last scoring (the first retrain scores first), as
        rlkit's online VAE trains on the priorities of its last latent refresh: one scoring per
        retrain, not two (at 1000 frames x K = 10 a scoring is ~10 s on one core).
        """
        if self.pool is None:
            self.score(buffer)
        self.model.train()
        for _ in range(self.cfg.skew_retrain_steps):
            i = self.rng.choice(len(self.pool), self.cfg.vae_batch, p=self.weights)
            loss, _ = self.model.loss({"image": torch.as_tensor(self.pool[i])})
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()
        self.model.eval()
        self.score(buffer)  # weights of the retrained model: goals now, training data next time
        buffer.relabel_all(encode)

    def goal_image(self):
        return self.pool[self.rng.choice(len(self.pool), p=self.weights)]


# ----------------------------------------------------------------------------------------------
# Stage 4: evaluation
# ----------------------------------------------------------------------------------------------
def evaluation_goals(env, cfg):
    """The fixed evaluation goals and their images: a function of (env, eval_seed, seed) only,
    so every method of one seed is evaluated on the same goals."""
    rng = np.random.default_rng([cfg.eval_seed, cfg.seed])
    goals = np.stack([env.sample_goal(rng) for _ in range(cfg.eval_goals)])
    images = np.stack([env.render_goal(g) for g in goals])  # (E, 84, 84, 3) uint8
    return goals, images


def image_distance(x, x_goal):
    """||x - x_g||_2 over the flattened image in [0, 1] (multiworld's image distance)."""
    return float(np.linalg.norm((x.astype(np.float32) - x_goal.astype(np.float32)).ravel() / 255.0))


def eval_seed_of(cfg, i):
    """Reset seed of the i-th evaluation episode (separate from the training seeds)."""
    return cfg.eval_seed + 7919 * cfg.seed + i


def eval_episode(env, method, agent, encode, goal, x_goal, seed, frames=None, oracle_goal="object"):
    """One deterministic episode toward `goal` (goal image x_goal); returns the last obs, its
    info, and for latent methods (mu(x_T), z_g), else (None, None)."""
    obs, info = env.reset(seed=seed, goal=goal)
    x0 = obs["image"]  # the episode's first frame: CC-RIG's context (ignored by the others)
    if method == "oracle":
        observe, z_g = (lambda o: o["state"]), obs["desired_goal"][oracle_goal_index(env, oracle_goal)]
    else:
        observe, z_g = (lambda o: encode(o["image"], x0)), encode(x_goal, x0)
    for _ in range(env.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(agent.act(observe(obs), z_g))  # obs = next_obs
        if frames is not None:
            frames.append(obs["image"])
        if terminated or truncated:
            break
    if method == "oracle":
        return obs, info, None, None
    return obs, info, observe(obs), z_g


def evaluate(env, method, agent, encode, eval_goals, cfg):
    """Stage 4: the paper's metrics at the last step of one episode per fixed goal (means)."""
    rows = []
    for i, (goal, x_g) in enumerate(zip(*eval_goals)):
        obs, info, z_T, z_g = eval_episode(env, method, agent, encode, goal, x_g, eval_seed_of(cfg, i),
                                           oracle_goal=cfg.oracle_goal)
        rows.append(dict(object_distance=info["object_distance"], hand_distance=info["hand_distance"],
                         vae_distance=float("nan") if z_T is None else float(np.linalg.norm(z_T - z_g)),
                         image_distance=image_distance(obs["image"], x_g), success=float(info["success"])))
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


class StateRegressor(nn.Module):
    """Independent judge of imagined goals: a conv net trained on real frames with simulator
    labels (normalised states); it shares nothing with any method's VAE."""

    def __init__(self, state_mean, state_std):
        super().__init__()
        self.encoder = vae.ConvEncoder(3)
        self.head = nn.Linear(self.encoder.feature_dim, len(state_mean))
        self.register_buffer("mean", torch.as_tensor(state_mean))
        self.register_buffer("std", torch.as_tensor(state_std))

    def forward(self, x):
        return self.head(self.encoder(vae.as_image_tensor(x)))  # (B, S) normalised

    @torch.no_grad()
    def predict(self, x):
        """Frames (uint8 or (B, 3, 84, 84) float) -> states in physical units (numpy)."""
        return torch.cat([self(x[i:i + 256]) * self.std + self.mean for i in range(0, len(x), 256)]).numpy()


def train_state_regressor(data, env, cfg, log=print):
    """Fit the judge on 90% of the frames. Returns dict(model, error, real_valid_rate): its held-out
    mean absolute error per state component, and the share of held-out REAL frames whose read-off
    state is_valid accepts (the ceiling any method's validity rate can reach under this judge)."""
    torch.manual_seed(cfg.seed + 2)
    rng = np.random.default_rng(cfg.seed + 2)
    n = len(data["image"])
    perm = rng.permutation(n)
    test, train = perm[: n // 10], perm[n // 10:]
    mean, std = vae.state_normaliser(data["state"][train])
    model = StateRegressor(mean, std)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    target = torch.as_tensor((data["state"] - mean) / std, dtype=torch.float32)
    t0 = time.time()
    for epoch in range(cfg.regressor_epochs):
        rng.shuffle(train)
        for i in range(0, len(train) - 63, 64):
            b = train[i:i + 64]
            loss = ((model(torch.as_tensor(data["image"][b])) - target[b]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    model.eval()
    states, valid = goal_validity(env, model, data["image"][test])
    err = np.abs(states - data["state"][test]).mean(0)
    real_valid = float(valid[np.array([env.is_valid(s) for s in data["state"][test]])].mean())
    names = envs.SCENE[env.name]["state_names"]
    log(f"[state regressor] {cfg.regressor_epochs} epochs in {time.time() - t0:.0f} s | held-out mean abs error "
        + " ".join(f"{k} {e:.4f}" for k, e in zip(names, err)) + f" | valid real frames judged valid {real_valid:.3f}")
    return dict(model=model, error={k: float(e) for k, e in zip(names, err)}, real_valid_rate=real_valid)


@torch.no_grad()
def imagined_goals(method, model, n, data, cfg, rng, generator, skew=None, horizon=50):
    """n goals as the method's sampler proposes them, decoded to images (n, 3, 84, 84) in [0, 1]."""
    if method == "rig":
        z = model.sample_prior(n, generator=generator)
    elif method == "skewfit":
        # Skew-Fit proposes replay frames drawn proportional to p^(x)^alpha; decoded through its VAE
        pool = skew.pool if skew is not None and skew.pool is not None else data["image"]
        w = skew.weights if skew is not None and skew.weights is not None else None
        z = model.encode(pool[rng.choice(len(pool), n, p=w)])
    elif method == "ccrig":
        x0 = data["image"][rng.choice(np.flatnonzero(data["episode_start"]), n)]
        z = model.sample_prior(x0, generator=generator)
    else:  # pirig: Eq. (11) from current states of real frames
        starts = data["image"][rng.choice(len(data["image"]), n)]
        z_now = model.encode(starts).numpy()
        z = torch.as_tensor(np.concatenate([pirig_goal(model, z_now[i:i + 100], cfg.n_candidates, horizon, rng, generator)
                                            for i in range(0, n, 100)]))
    return model.decode(z)


def validity_judge(env, data, cfg, log=print):
    """The state regressor of (env, seed), trained once and cached beside the data."""
    path = cfg.cache_dir and os.path.join(cfg.cache_dir, f"judge_{cfg.n_collect}_{cfg.regressor_epochs}.pt")
    return cached(path, lambda: train_state_regressor(data, env, cfg, log),
                  lambda p: torch.load(p, weights_only=False), save_torch_atomic)


def prepare_shared(env_name, cfg, log=print):
    """Fill cfg.cache_dir with what every method of one (env, seed) shares: data and judge."""
    torch.set_num_threads(1)
    env = envs.make(env_name)
    log(f"[{env_name}/seed{cfg.seed}] collecting {cfg.n_collect} frames, training the validity judge")
    validity_judge(env, collect_dataset(env, cfg), cfg, log)
    env.close()


def goal_validity(env, regressor, images):
    """States read off imagined goal images by the judge, and which of them env.is_valid accepts."""
    states = regressor.predict(images)
    valid = np.array([env.is_valid(s) for s in states])
    return states, valid


def save_goal_grid(images, valid, path, title, n=32):
    """PNG grid of imagined goals, each framed green (valid) or red (invalid)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    n = min(n, len(images))
    cols = 8
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 1.2, rows * 1.3))
    for k, ax in enumerate(np.atleast_1d(axes).ravel()):
        ax.set_xticks([]), ax.set_yticks([])
        if k >= n:
            ax.axis("off")
            continue
        ax.imshow(np.asarray(images[k]).transpose(1, 2, 0))  # (3, 84, 84) -> (84, 84, 3)
        for s in ax.spines.values():
            s.set_edgecolor("tab:green" if valid[k] else "tab:red")
            s.set_linewidth(3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_png(fig, path, dpi=80)


# ----------------------------------------------------------------------------------------------
# The pipeline
# ----------------------------------------------------------------------------------------------
def train(env_name, method, cfg=None, out_dir=None, log=print):
    """Fig. 1 for one (env, method, seed): data -> VAE -> RL with the method's goals -> evaluation.

    Writes to out_dir (if given): progress.csv (one row per epoch), final.json, vae.pt, agent.pt,
    imagined_goals.png. Returns the final metrics dict.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid methods: {', '.join(METHODS)}")
    cfg = cfg or Config()
    torch.set_num_threads(1)
    rng = set_seed(cfg.seed)  # the one seeding function (agent.py); evaluation has its own seed
    generator = torch.Generator().manual_seed(cfg.seed)
    env = envs.make(env_name)
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
    t_start = time.time()
    tag = f"{method}/{env_name}/seed{cfg.seed}"
    H = env.max_episode_steps

    # Stage 1: random interaction data (shared by every method of this env and seed)
    data = None
    if method != "oracle":
        log(f"[{tag}] collecting {cfg.n_collect} frames")
        data = collect_dataset(env, cfg)

    # Stage 2: the method's representation
    model, vae_history, encode = None, [], None
    if method != "oracle":
        model = build_vae(method, env, data, cfg)
        vae_data = vae.prepare_data(data, cfg.labelled_fraction, seed=cfg.seed)
        vae_history = vae.train_vae(model, vae_data, cfg.vae_epochs, cfg.vae_batch, seed=cfg.seed,
                                    log=lambda s: log(f"[{tag}] {s}"))
        encode = Encoder(method, model)

    # Stage 3: RL in the method's goal space
    if method == "oracle":
        gi = oracle_goal_index(env, cfg.oracle_goal)  # the part of the true goal it is given
        obs_dim, goal_dim = env.state_dim, len(gi)
        reward_fn = env.compute_reward  # -||ag - g|| of the parts it is given
        pool = np.stack([env.sample_goal(rng)[gi] for _ in range(10_000)]).astype(np.float32)
        env_goals = lambda n, r: pool[r.integers(len(pool), size=n)]  # noqa: E731
    else:
        obs_dim = goal_dim = model.latent_dim
        reward_fn = latent_reward
        if method == "ccrig":
            contexts = []  # c(x_0) of the episodes seen so far: the "env" relabel goals' context
            env_goals = lambda n, r: np.concatenate(  # noqa: E731
                [r.standard_normal((n, model.z_dim)).astype(np.float32),
                 np.stack(contexts)[r.integers(len(contexts), size=n)]], 1)
        else:
            env_goals = lambda n, r: r.standard_normal((n, goal_dim)).astype(np.float32)  # noqa: E731
    agent = TD3(obs_dim, goal_dim, env.action_dim, dataclasses.replace(cfg.td3, seed=cfg.seed))
    buffer = HERBuffer(obs_dim, goal_dim, env.action_dim, H, min(cfg.td3.capacity, cfg.epochs * cfg.steps_per_epoch + H),
                       reward_fn, env_goal_sampler=env_goals, fractions=cfg.td3.fractions,
                       image_shape=(84, 84, 3) if method == "skewfit" else None)
    skew = SkewFit(model, cfg, rng) if method == "skewfit" else None
    eval_goals = evaluation_goals(env, cfg)

    history, t_env, owed = [], 0, 0.0
    t_rl = time.time()
    for epoch in range(1, cfg.epochs + 1):
        t_epoch, steps0 = time.time(), t_env
        n_episodes = -(-(epoch * cfg.steps_per_epoch - t_env) // H)
        seeds = rng.integers(2 ** 31, size=n_episodes)
        # Training episodes start from an exploration start (hand next to the object, ...) with
        # probability explore_starts, else from the nominal reset; every evaluation is nominal.
        explore = rng.random(n_episodes) < cfg.explore_starts
        if method == "pirig":
            # Eq. (11) for all of this epoch's episodes in one batched RK4 rollout, each from its own
            # first frame (resets are seeded, so the frame is known before the episode runs)
            starts = np.stack([env.reset(seed=int(sd), explore=bool(ex))[0]["image"]
                               for sd, ex in zip(seeds, explore)])
            pirig_goals = pirig_goal(model, encode(starts), cfg.n_candidates, H, rng, generator)
        for episode, seed in enumerate(seeds):
            obs, _ = env.reset(seed=int(seed), explore=bool(explore[episode]))
            x0 = obs["image"]
            if method == "oracle":
                s, goal = obs["state"], obs["desired_goal"][gi]
            else:
                s = encode(x0, x0)
                if method == "pirig":
                    goal = pirig_goals[episode]
                elif method == "ccrig":
                    goal = prior_goal(model, generator, x0)
                    contexts.append(goal[model.z_dim:])
                elif method == "skewfit" and skew.pool is not None:
                    goal = encode(skew.goal_image())  # a replay frame drawn ~ p^(x)^alpha
                else:  # rig (and skewfit before its first retrain): the prior
                    goal = prior_goal(model, generator)
            o, ag, acts, imgs = [s], [obs["achieved_goal"][gi] if method == "oracle" else s], [], [x0]
            for _ in range(H):
                if t_env < cfg.td3.start_steps:
                    a = rng.uniform(-1, 1, env.action_dim).astype(np.float32)
                else:
                    a = agent.explore(o[-1], goal)
                obs, _, terminated, truncated, _ = env.step(a)  # obs = next_obs
                t_env += 1
                if method == "oracle":
                    o.append(obs["state"]), ag.append(obs["achieved_goal"][gi])
                else:
                    z = encode(obs["image"], x0)
                    o.append(z), ag.append(z), imgs.append(obs["image"])
                acts.append(a)
                if terminated or truncated:  # truncation is a time limit, not a terminal: bootstrap
                    break
            buffer.add_episode(np.stack(o), np.stack(ag), np.stack(acts), goal,
                               images=np.stack(imgs) if method == "skewfit" else None)
            # Gradient steps owed for this episode's env steps
            if t_env >= min(cfg.td3.start_steps, cfg.td3.batch_size):
                owed += cfg.td3.updates_per_step * len(acts)
                while owed >= 1:
                    agent.update(buffer.sample(cfg.td3.batch_size, rng))
                    owed -= 1
        if skew is not None and epoch % cfg.skew_retrain_every == 0:
            skew.retrain(buffer, lambda imgs: encode(imgs))
        # Stage 4: evaluation on the fixed goals
        metrics = evaluate(env, method, agent, encode, eval_goals, cfg)
        now = time.time()
        row = dict(epoch=epoch, env_steps=t_env, **metrics,
                   steps_per_s=round((t_env - steps0) / (now - t_epoch), 1), wall_s=round(now - t_start, 1))
        history.append(row)
        eta = (now - t_rl) / epoch * (cfg.epochs - epoch)
        log(f"[{tag}] epoch {epoch}/{cfg.epochs} | env steps {t_env} | {row['steps_per_s']:.0f} steps/s | "
            f"object {metrics['object_distance']:.4f} | hand {metrics['hand_distance']:.4f} | "
            f"vae {metrics['vae_distance']:.3f} | image {metrics['image_distance']:.2f} | "
            f"success {metrics['success']:.2f} | ETA {eta:.0f} s")
        if out_dir:
            write_csv_atomic(os.path.join(out_dir, "progress.csv"), history)

    # Goal validity rate of the method's imagined goals (beyond the paper)
    validity = dict(goal_validity_rate=None, regressor_error=None)
    if method != "oracle":
        judge = validity_judge(env, data, cfg, log=lambda s: log(f"[{tag}] {s}"))
        images = imagined_goals(method, model, cfg.validity_goals, data, cfg, rng, generator, skew, H)
        _, valid = goal_validity(env, judge["model"], images)
        validity = dict(goal_validity_rate=float(valid.mean()), regressor_error=judge["error"],
                        judge_real_valid_rate=judge["real_valid_rate"])
        log(f"[{tag}] goal validity rate {valid.mean():.3f} of {len(valid)} imagined goals")
        if out_dir:
            save_goal_grid(images, valid, os.path.join(out_dir, "imagined_goals.png"),
                           f"{method} on {env_name}: imagined goals (green = valid, red = invalid)")

    final = dict(env=env_name, method=method, seed=cfg.seed, **history[-1], **validity,
                 vae_final_loss=vae_history[-1].get("loss") if vae_history else None,
                 eval_goals=eval_goals[0].tolist(), config=dataclasses.asdict(cfg))
    final["wall_s"] = round(time.time() - t_start, 1)
    if out_dir:
        if model is not None:
            save_torch_atomic(model.state_dict(), os.path.join(out_dir, "vae.pt"))
        save_torch_atomic(agent.state_dict(), os.path.join(out_dir, "agent.pt"))
        write_atomic(os.path.join(out_dir, "final.json"), json.dumps(final, indent=1))  # last: marks the run done
    env.close()
    return final


# ----------------------------------------------------------------------------------------------
# Looking at a trained policy, and the command line (plumbing)
# ----------------------------------------------------------------------------------------------
def load_run(run_dir):
    """Rebuild (env, method, cfg, model, agent, encode) of a finished run from its files."""
    with open(os.path.join(run_dir, "final.json")) as f:
        final = json.load(f)
    c = dict(final["config"])
    c.setdefault("oracle_goal", "state")  # runs from before the field existed were given the whole state
    cfg = Config(**{**c, "td3": TD3Config(**{k: tuple(v) if isinstance(v, list) else v for k, v in c["td3"].items()})})
    env = envs.make(final["env"])
    method, model, encode = final["method"], None, None
    if method != "oracle":
        n_state = len(envs.SCENE[env.name]["state_names"])
        stub = dict(state=np.zeros((2, n_state), np.float32))  # mean/std are overwritten by the checkpoint
        model = build_vae(method, env, stub, cfg)
        model.load_state_dict(torch.load(os.path.join(run_dir, "vae.pt")))
        model.eval()  # evaluation mode for the encoder
        encode = Encoder(method, model)
        dim = model.latent_dim
    else:
        dim = None
    goal_dim = dim or len(oracle_goal_index(env, cfg.oracle_goal))
    agent = TD3(dim or env.state_dim, goal_dim, env.action_dim, cfg.td3)
    agent.load_state_dict(torch.load(os.path.join(run_dir, "agent.pt"), weights_only=False))
    return env, method, cfg, model, agent, encode


def watch(run_dir, n_goals=3, out=None):
    """GIF of the trained policy on the first evaluation goals, each frame beside its goal image."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter
    env, method, cfg, model, agent, encode = load_run(run_dir)
    goals, goal_images = evaluation_goals(env, cfg)
    clips = []
    for i in range(min(n_goals, len(goals))):
        frames = []
        eval_episode(env, method, agent, encode, goals[i], goal_images[i], eval_seed_of(cfg, i), frames, cfg.oracle_goal)
        clips += [(f, goal_images[i], i) for f in frames]
    fig, (ax_now, ax_goal) = plt.subplots(1, 2, figsize=(4, 2.2))
    ims = [ax.imshow(clips[0][k]) for ax, k in ((ax_now, 0), (ax_goal, 1))]
    for ax, t in ((ax_now, "policy"), (ax_goal, "goal")):
        ax.set_title(t, fontsize=8), ax.axis("off")

    def show(k):
        ims[0].set_data(clips[k][0]), ims[1].set_data(clips[k][1])
        return ims

    out = out or os.path.join(run_dir, "watch.gif")
    FuncAnimation(fig, show, frames=len(clips), blit=True).save(out, writer=PillowWriter(fps=10))
    plt.close(fig)
    env.close()
    return out


def add_dataclass_args(parser, cls, prefix=""):
    """One --flag per dataclass field (nested dataclasses get a 'name.' prefix)."""
    for f in dataclasses.fields(cls):
        name = f"--{prefix}{f.name.replace('_', '-')}"
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(default):
            add_dataclass_args(parser, type(default), prefix=f"{prefix}{f.name}.")
        elif isinstance(default, bool):
            parser.add_argument(name, type=lambda s: s.lower() in ("1", "true", "yes"), default=default)
        elif isinstance(default, tuple):
            parser.add_argument(name, type=type(default[0]), nargs=len(default), default=default)
        else:
            parser.add_argument(name, type=type(default), default=default)


def config_from_args(args, cls=Config, prefix=""):
    kw = {}
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(default):
            kw[f.name] = config_from_args(args, type(default), f"{prefix}{f.name}.")
        else:
            v = getattr(args, f"{prefix}{f.name}")
            kw[f.name] = tuple(v) if isinstance(default, tuple) else v
    return cls(**kw)


def main(argv=None):
    p = argparse.ArgumentParser(description="One PI-RIG / baseline run (Fig. 1), or --watch a finished run.")
    p.add_argument("--env", default="pusher", help=f"one of {', '.join(envs.ENVS)}")
    p.add_argument("--method", default="pirig", help=f"one of {', '.join(METHODS)}")
    p.add_argument("--out", default="", help="run folder for progress.csv, final.json, checkpoints")
    p.add_argument("--watch", metavar="RUN_DIR", help="write RUN_DIR/watch.gif of a finished run and exit")
    add_dataclass_args(p, Config)
    args = p.parse_args(argv)
    if args.watch:
        print(watch(args.watch))
        return
    if args.env not in envs.ENVS or args.method not in METHODS:
        p.exit(2, f"pirig.py: unknown env or method; envs: {', '.join(envs.ENVS)}; methods: {', '.join(METHODS)}\n")
    final = train(args.env, args.method, config_from_args(args), args.out or None)
    print(json.dumps({k: v for k, v in final.items() if k not in ("config", "eval_goals")}, indent=1))


if __name__ == "__main__":
    main()
