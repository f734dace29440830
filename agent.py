"""Goal-conditioned TD3 with a HER replay buffer: the learner every PI-RIG method shares.

Implements the goal-conditioned Q-learning of the paper's Section 3.1: the Bellman error L_Q of Eq. (2), with TD3's
clipped double-Q target standing in for the max over a'. The actor and the twin critics take [observation, goal], true
states (Oracle) or VAE latents (RIG, Skew-Fit, CC-RIG, PI-RIG); the caller passes the reward function and the "env" goal
sampler to the buffer, so this module does not know which method it serves.

References
- TD3: S. Fujimoto, H. van Hoof, D. Meger, "Addressing Function Approximation Error in
  Actor-Critic Methods", ICML 2018 (clipped double-Q, target policy smoothing, delayed actor).
- HER: M. Andrychowicz et al., "Hindsight Experience Replay", NeurIPS 2017 (future strategy,
  running observation normalisation with clipping at 5 sigma).
- RIG: A. Nair, V. Pong et al., "Visual Reinforcement Learning with Imagined Goals", NeurIPS 2018; its
  code (rlkit: `examples/rig/pusher/rig.py`, `oracle.py`, `TD3Trainer`) is the source of the values
  that TD3Config's help marks "rlkit".
"""
import copy
import dataclasses

import numpy as np
import torch
import torch.nn as nn


# --------------------------------------------------------------------------- config
def arg(default, help):
    """A dataclass field with its one-line help (metadata["help"], shown by a CLI's --help)."""
    return dataclasses.field(default=default, metadata=dict(help=help))


def add_config_args(parser, cls, prefix=""):
    """One --flag per dataclass field, with the field's help (nested dataclasses: 'name.' prefix)."""
    for f in dataclasses.fields(cls):
        name, help_ = f"--{prefix}{f.name.replace('_', '-')}", f.metadata.get("help")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(default):
            add_config_args(parser, type(default), prefix=f"{prefix}{f.name}.")
        elif isinstance(default, bool):
            parser.add_argument(name, type=lambda s: s.lower() in ("1", "true", "yes"), default=default, help=help_)
        elif isinstance(default, tuple):
            parser.add_argument(name, type=type(default[0]), nargs=len(default), default=default, help=help_)
        else:
            parser.add_argument(name, type=type(default), default=default, help=help_)


def config_from_args(args, cls, prefix=""):
    """The dataclass cls built from the flags of add_config_args."""
    kw = {}
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(default):
            kw[f.name] = config_from_args(args, type(default), f"{prefix}{f.name}.")
        else:
            v = getattr(args, f"{prefix}{f.name}")
            kw[f.name] = tuple(v) if isinstance(default, tuple) else v
    return cls(**kw)


@dataclasses.dataclass
class TD3Config:
    """TD3 + HER hyperparameters; sources in brackets. Sizes are chosen for a CPU thread: 128x128
    nets update about twice as fast as 256x256 and three times as fast as rlkit's 400x300 at batch
    256, and one update per env step (rlkit: 4 at batch 128) keeps a 100k-step run to minutes."""
    hidden: tuple = arg((128, 128), "hidden layer sizes of the actor and of each critic (rlkit RIG: 400 300)")
    gamma: float = arg(0.99, "discount (rlkit RIG; TD3)")
    tau: float = arg(0.005, "Polyak factor of the target nets (TD3 paper; rlkit TD3Trainer default)")
    lr_actor: float = arg(1e-3, "Adam step size of the actor (TD3 paper; rlkit)")
    lr_critic: float = arg(1e-3, "Adam step size of the twin critics (TD3 paper; rlkit)")
    policy_delay: int = arg(2, "critic updates per actor and target update (TD3)")
    target_noise: float = arg(0.2, "std of the target policy smoothing noise (TD3)")
    noise_clip: float = arg(0.5, "the smoothing noise is clipped to +-noise_clip (TD3)")
    norm_clip: float = arg(100.0, "normalised inputs are clipped to +-norm_clip (HER: 5, see Normalizer)")
    batch_size: int = arg(256, "transitions per gradient step (rlkit RIG: 128)")
    updates_per_step: float = arg(1.0, "gradient steps per env step (rlkit RIG: 4)")
    start_steps: int = arg(2000, "uniform-random env steps before the policy acts (rlkit RIG: 4000)")
    expl_noise: float = arg(0.2, "std of the Gaussian exploration noise (rlkit RIG Oracle: OU, sigma 0.2)")
    random_eps: float = arg(0.1, "probability of a uniform-random action while exploring (HER: 0.3)")
    capacity: int = arg(1_000_000, "replay capacity in transitions (rlkit RIG: 1e6)")
    fractions: tuple = arg((0.1, 0.5, 0.4), "relabel goal shares rollout / env / future (rlkit RIG)")


# --------------------------------------------------------------------------- networks
def mlp(sizes, out_act=None):
    """Fully connected ReLU net; `sizes` = (in, hidden..., out)."""
    layers = [m for n_in, n_out in zip(sizes[:-1], sizes[1:]) for m in (nn.Linear(n_in, n_out), nn.ReLU())]
    return nn.Sequential(*layers[:-1], *([] if out_act is None else [out_act]))  # no ReLU after the output


class Critic(nn.Module):
    """Q(x, a) for x = [obs, goal]; returns (B,)."""

    def __init__(self, in_dim, action_dim, hidden):
        super().__init__()
        self.net = mlp((in_dim + action_dim, *hidden, 1))

    def forward(self, x, a):
        return self.net(torch.cat([x, a], dim=-1)).squeeze(-1)  # (B, X+A) -> (B,)


class Normalizer(nn.Module):
    """Running mean/std of a vector input; x -> clip((x - mean) / std, +-clip), as HER's o_norm / g_norm (std floored at
    eps = 1e-2). TD3.update feeds it every training batch (the relabelled distribution); `act` uses the same statistics.
    HER clips at 5 std, we at 100: with a fixed nominal reset an object coordinate's std is first only the reset noise
    (pusher puck: ~6 mm), so a 5-std clip would hide from the critic every push beyond ~3 cm until many are stored."""

    def __init__(self, dim, clip=100.0, eps=1e-2):
        super().__init__()
        self.clip, self.eps = clip, eps
        for name, shape in (("count", ()), ("mean", dim), ("m2", dim)):
            self.register_buffer(name, torch.zeros(shape))
        self.std = torch.ones(dim)  # sqrt(m2 / count) floored at eps, kept for forward (recomputed by update)

    @torch.no_grad()
    def update(self, x):
        """Merge the batch moments of x (B, dim) into the running ones (Chan et al.'s formula)."""
        n_b, mean_b = x.shape[0], x.mean(0)
        n, delta = self.count + n_b, mean_b - self.mean
        self.m2 += ((x - mean_b) ** 2).sum(0) + delta ** 2 * (self.count * n_b / n)  # m2_b + correction
        self.mean += delta * (n_b / n)
        self.count.copy_(n)
        self.std = (self.m2 / self.count).sqrt_().clamp_min_(self.eps)

    def forward(self, x):
        if self.count < 2:
            return x
        return ((x - self.mean) / self.std).clamp_(-self.clip, self.clip)

    def _load_from_state_dict(self, *args, **kwargs):  # the std of loaded statistics
        super()._load_from_state_dict(*args, **kwargs)
        self.std = (self.m2 / self.count.clamp_min(1)).sqrt().clamp_min(self.eps)


# --------------------------------------------------------------------------- TD3 math
def td3_backup(next_x, reward, done, pi_targ, q1_targ, q2_targ, gamma, target_noise, noise_clip, eps=None):
    """TD3's target for Eq. (2): r + gamma (1 - d) min_i Q_targ_i(s', g, a'~), with
    a'~ = clip(pi_targ(s', g) + clip(target_noise * eps, +-noise_clip), -1, 1), eps ~ N(0, I)
    (target policy smoothing, Fujimoto et al. 2018, Sec. 5.3); the min of the twin target critics is the
    clipped double-Q estimate (Sec. 4.2) that replaces max_a' Q(s', a', g) of Eq. (2). `done` is the TRUE
    terminal only: a time-limit cut must bootstrap (done = 0). eps: given (tests) or torch's global RNG."""
    with torch.no_grad():
        a_targ = pi_targ(next_x)
        epsilon = (target_noise * (torch.randn_like(a_targ) if eps is None else eps)).clamp(-noise_clip, noise_clip)
        a2 = (a_targ + epsilon).clamp(-1.0, 1.0)  # the target action clipped to the action box
        return reward + gamma * (1.0 - done) * torch.min(q1_targ(next_x, a2), q2_targ(next_x, a2))


def critic_loss(batch, q1, q2, pi_targ, q1_targ, q2_targ, gamma, target_noise, noise_clip, eps=None):
    """L_Q of Eq. (2): mean (Q_i(s, a, g) - backup)^2, i = 1, 2 (TD3). `batch` holds tensors obs (B, O), goal (B, G),
    action (B, A), reward (B,), next_obs (B, O), done (B,), already normalised. Returns (loss, info) with the backup."""
    x = torch.cat([batch["obs"], batch["goal"]], dim=-1)            # (B, O+G)
    next_x = torch.cat([batch["next_obs"], batch["goal"]], dim=-1)  # (B, O+G)
    backup = td3_backup(next_x, batch["reward"], batch["done"], pi_targ, q1_targ, q2_targ,
                        gamma, target_noise, noise_clip, eps)
    q1_val, q2_val = q1(x, batch["action"]), q2(x, batch["action"])
    loss = ((q1_val - backup) ** 2).mean() + ((q2_val - backup) ** 2).mean()
    return loss, dict(loss_q=loss.detach(), q1=q1_val.detach(), q2=q2_val.detach(), backup=backup)


def actor_loss(batch, pi, q1):
    """TD3's deterministic policy gradient objective -mean Q_1(s, pi(s, g), g): the actor maximises
    the first critic's estimate of Eq. (1)'s return. Returns (loss, info)."""
    x = torch.cat([batch["obs"], batch["goal"]], dim=-1)  # (B, O+G)
    q_pi = q1(x, pi(x))
    loss = -q_pi.mean()
    return loss, dict(loss_pi=loss.detach(), q_pi=q_pi.detach())


def polyak_update(target, source, tau):
    """theta_targ <- (1 - tau) theta_targ + tau theta, in place, for every parameter (TD3)."""
    with torch.no_grad():  # theta_targ + tau (theta - theta_targ), every parameter in one call
        torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


# --------------------------------------------------------------------------- agent
class TD3:
    """Goal-conditioned TD3 (Fujimoto et al. 2018) on x = [obs, goal]. The networks are initialised
    from torch's global generator (the caller seeds it); `seed` seeds the exploration rng."""

    def __init__(self, obs_dim, goal_dim, action_dim, cfg=None, seed=0):
        self.cfg = cfg = cfg or TD3Config()
        self.obs_dim, self.goal_dim, self.action_dim = obs_dim, goal_dim, action_dim
        self.rng = np.random.default_rng(seed)  # exploration noise only
        in_dim = obs_dim + goal_dim
        self.pi = mlp((in_dim, *cfg.hidden, action_dim), nn.Tanh())  # deterministic policy pi(x) in [-1, 1]^A
        self.q1, self.q2 = (Critic(in_dim, action_dim, cfg.hidden) for _ in range(2))
        self.pi_targ, self.q1_targ, self.q2_targ = (copy.deepcopy(m).requires_grad_(False)
                                                    for m in (self.pi, self.q1, self.q2))
        self.obs_norm, self.goal_norm = Normalizer(obs_dim, cfg.norm_clip), Normalizer(goal_dim, cfg.norm_clip)
        # fused Adam: the same update rule in one kernel per step (faster on a CPU)
        self.pi_opt = torch.optim.Adam(self.pi.parameters(), lr=cfg.lr_actor, fused=True)
        self.q_opt = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=cfg.lr_critic, fused=True)
        self.n_updates = 0

    @torch.no_grad()
    def act(self, obs, goal, noise_std=0.0):
        """pi(obs, goal) (+ N(0, noise_std^2)) clipped to [-1, 1]; numpy (.., O), (.., G) -> (.., A).
        The nets have no dropout or batch norm, so no train/eval mode switch is needed."""
        o, g = (torch.as_tensor(np.asarray(v, dtype=np.float32)) for v in (obs, goal))
        x = torch.cat([self.obs_norm(o), self.goal_norm(g)], dim=-1)  # (.., O+G)
        a = self.pi(x).numpy()
        if noise_std > 0:
            a = a + noise_std * self.rng.standard_normal(a.shape).astype(np.float32)
        return np.clip(a, -1.0, 1.0)

    def explore(self, obs, goal):
        """Behaviour policy: uniform action with prob. random_eps, else act + Gaussian expl_noise."""
        if self.rng.random() < self.cfg.random_eps:
            return self.rng.uniform(-1.0, 1.0, self.action_dim).astype(np.float32)
        return self.act(obs, goal, self.cfg.expl_noise)

    def update(self, batch):
        """One TD3 gradient step on a numpy batch from HERBuffer.sample; returns float info."""
        cfg, b = self.cfg, {k: torch.as_tensor(v) for k, v in batch.items()}
        # Normalise obs / goal with running statistics of the training distribution
        self.obs_norm.update(b["obs"])
        self.goal_norm.update(b["goal"])
        b["obs"], b["next_obs"] = self.obs_norm(b["obs"]), self.obs_norm(b["next_obs"])
        b["goal"] = self.goal_norm(b["goal"])
        # Critic step on Eq. (2) with the clipped double-Q target
        loss_q, info_q = critic_loss(b, self.q1, self.q2, self.pi_targ, self.q1_targ, self.q2_targ,
                                     cfg.gamma, cfg.target_noise, cfg.noise_clip)
        self.q_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        self.q_opt.step()
        info = dict(loss_q=info_q["loss_q"].item(), q=info_q["q1"].mean().item())
        # Delayed actor and target updates
        if self.n_updates % cfg.policy_delay == 0:
            self.q1.requires_grad_(False)  # the actor step must not move the critic
            loss_pi, info_pi = actor_loss(b, self.pi, self.q1)
            self.pi_opt.zero_grad(set_to_none=True)
            loss_pi.backward()
            self.pi_opt.step()
            self.q1.requires_grad_(True)
            for targ, src in ((self.pi_targ, self.pi), (self.q1_targ, self.q1), (self.q2_targ, self.q2)):
                polyak_update(targ, src, cfg.tau)
            info["loss_pi"] = info_pi["loss_pi"].item()
        self.n_updates += 1
        return info

    PARTS = ("pi", "q1", "q2", "pi_targ", "q1_targ", "q2_targ", "obs_norm", "goal_norm", "pi_opt", "q_opt")

    def state_dict(self):
        return {**{n: getattr(self, n).state_dict() for n in self.PARTS}, "n_updates": self.n_updates}

    def load_state_dict(self, state):
        for n in self.PARTS:
            getattr(self, n).load_state_dict(state[n])
        self.n_updates = state["n_updates"]


# --------------------------------------------------------------------------- HER buffer
class HERBuffer:
    """Replay of whole episodes with hindsight goal relabelling (HER; rlkit's RIG buffer).

    A sampled transition (s_t, a_t, s_{t+1}) gets its goal from one of three sources, with probabilities
    `fractions` = (rollout, env, future): the episode's own goal at step t; a fresh goal from `env_goal_sampler(n, rng)`
    (the method's goal distribution); or the achieved goal of a uniformly drawn later step t' in [t+1, T] of the same
    episode. Without a sampler the env share is dropped and the other two renormalised, e.g.
    (0.1, 0.5, 0.4) -> (0.2, 0, 0.8), HER's future strategy with k = 4. The reward is ALWAYS recomputed,
    reward_fn(achieved_goal_{t+1}, goal); `done` is the stored true terminal of step t. Capacity is in transitions,
    stored as (capacity // horizon) episode slots used as a ring. With `image_shape`, one uint8 image per observation is
    kept (Skew-Fit): `images[e, t]` is the frame encoded as `obs[e, t]`; `frame_index()` lists the stored (e, t)."""

    def __init__(self, obs_dim, goal_dim, action_dim, horizon, capacity, reward_fn,
                 env_goal_sampler=None, fractions=(0.1, 0.5, 0.4), image_shape=None):
        f = np.asarray(fractions, dtype=np.float64)
        if f.shape != (3,) or (f < 0).any() or abs(f.sum() - 1.0) > 1e-6:
            raise ValueError(f"fractions must be 3 non-negative shares summing to 1, got {fractions}")
        self.fractions = f if env_goal_sampler is not None else np.array([f[0], 0.0, f[2]]) / (f[0] + f[2])
        self.obs_dim, self.goal_dim, self.action_dim, self.horizon = obs_dim, goal_dim, action_dim, horizon
        self.reward_fn, self.env_goal_sampler = reward_fn, env_goal_sampler
        self.n_slots = max(1, capacity // horizon)
        H, E = horizon, self.n_slots
        self.obs, self.achieved_goal = (np.zeros((E, H + 1, d), np.float32) for d in (obs_dim, goal_dim))
        self.action, self.goal = (np.zeros((E, H, d), np.float32) for d in (action_dim, goal_dim))
        self.terminated, self.length = np.zeros((E, H), np.float32), np.zeros(E, np.int64)
        self.images = None if image_shape is None else np.zeros((E, H + 1, *image_shape), np.uint8)
        self.goal_images = None if image_shape is None else np.zeros((E, *image_shape), np.uint8)
        self.has_goal_image = np.zeros(E, bool)
        self.n_episodes = 0  # episodes ever added; slot of the next one = n_episodes % n_slots
        self._cum = np.zeros(0, np.int64)

    def add_episode(self, obs, achieved_goal, action, goal, terminated=None, images=None, goal_image=None):
        """Store one episode: obs/achieved_goal (T+1, .), action (T, A), goal (G,) or (T, G); with images, the
        goal's own image if it has one (relabel_all re-encodes it)."""
        action, obs, achieved_goal = (np.asarray(v, np.float32) for v in (action, obs, achieved_goal))
        T = action.shape[0]
        if not 1 <= T <= self.horizon or action.shape != (T, self.action_dim):
            raise ValueError(f"action must be (T, {self.action_dim}) with 1 <= T <= {self.horizon}, got {action.shape}")
        if obs.shape != (T + 1, self.obs_dim) or achieved_goal.shape != (T + 1, self.goal_dim):
            raise ValueError(f"obs/achieved_goal must be ({T + 1}, {self.obs_dim}) / ({T + 1}, "
                             f"{self.goal_dim}), got {obs.shape} / {achieved_goal.shape}")
        want = None if self.images is None else (T + 1, *self.images.shape[2:])
        if (images is None) != (want is None) or images is not None and np.shape(images) != want:
            raise ValueError(f"images must be {want} uint8 (None: the buffer was built without image_shape)")
        goal = np.broadcast_to(np.asarray(goal, np.float32), (T, self.goal_dim))  # (G,) or (T, G) -> (T, G)
        e = self.n_episodes % self.n_slots  # checked first: a rejected episode overwrites nothing
        self.obs[e, :T + 1], self.achieved_goal[e, :T + 1] = obs, achieved_goal
        self.action[e, :T], self.goal[e, :T] = action, goal
        self.terminated[e] = 0.0
        if terminated is not None:
            self.terminated[e, :T] = np.asarray(terminated, np.float32).reshape(T)
        if self.images is not None:
            self.images[e, :T + 1] = images
            self.has_goal_image[e] = goal_image is not None
            if goal_image is not None:
                self.goal_images[e] = goal_image
        self.length[e] = T
        self.n_episodes += 1
        self._cum = np.cumsum(self.length)

    def sample(self, batch_size, rng):
        """A relabelled batch: dict(obs, action, reward, next_obs, goal, done), numpy float32."""
        if self.n_episodes == 0:
            raise ValueError("sample() on an empty HERBuffer")
        # Uniform over stored transitions: flat index -> (episode e, step t)
        j = rng.integers(self._cum[-1], size=batch_size)
        e = np.searchsorted(self._cum, j, side="right")
        t = j - (self._cum[e] - self.length[e])
        goal = self.goal[e, t].copy()
        # Relabel: u < f_rollout keeps the rollout goal, then env goals, then future goals
        u = rng.random(batch_size)
        f_roll, f_env, _ = self.fractions
        is_env, is_future = (u >= f_roll) & (u < f_roll + f_env), u >= f_roll + f_env
        if is_env.any():
            goal[is_env] = self.env_goal_sampler(int(is_env.sum()), rng, self.obs[e[is_env], t[is_env]])
        t_future = t + 1 + np.floor(rng.random(batch_size) * (self.length[e] - t)).astype(np.int64)
        goal[is_future] = self.achieved_goal[e[is_future], t_future[is_future]]  # t_future in [t+1, T]
        reward = self.reward_fn(self.achieved_goal[e, t + 1], goal)  # of the relabelled goal at s_{t+1}
        reward = np.asarray(reward, np.float32).reshape(batch_size)
        return dict(obs=self.obs[e, t], action=self.action[e, t], reward=reward,
                    next_obs=self.obs[e, t + 1], goal=goal, done=self.terminated[e, t])

    def frame_index(self):
        """(N, 2) int array of the stored (episode slot, t) frames, t in [0, T_e]."""
        slots = np.flatnonzero(self.length)
        return np.concatenate([np.stack([np.full(self.length[s] + 1, s), np.arange(self.length[s] + 1)], 1)
                               for s in slots]) if len(slots) else np.zeros((0, 2), np.int64)

    def relabel_all(self, encode_fn, chunk=64):
        """Re-encode every stored image: encode_fn(uint8 (N, *image_shape)) -> obs (N, O), used as
        both obs and achieved_goal, and the rollout goal of every episode stored with its goal image
        (others keep theirs). Chunks of 64 frames: on one core the fastest size, 2-3x the frames/s of
        1024 (run_all.py --bench)."""
        if self.images is None:
            raise ValueError("relabel_all needs a buffer built with image_shape")
        idx = self.frame_index()
        for i in range(0, len(idx), chunk):
            e, t = idx[i:i + chunk, 0], idx[i:i + chunk, 1]
            self.obs[e, t] = self.achieved_goal[e, t] = np.asarray(encode_fn(self.images[e, t]), np.float32)
        slots = np.flatnonzero(self.has_goal_image & (self.length > 0))
        for i in range(0, len(slots), chunk):
            e = slots[i:i + chunk]
            self.goal[e] = np.asarray(encode_fn(self.goal_images[e]), np.float32)[:, None]  # (n, 1, G) -> every t
