"""Physics models of PI-RIG's tasks: classical RK4 and one smooth ODE per task.

Implements the physics side of the paper's enhanced p^3-VAE (Sections 4.2, 4.4-4.6): the functional F of Eq. (5) (an RK4
rollout of the task ODE y' = f(y, a)), the key points the non-trainable physics layer renders, the validity P(z_g) and
reachability R(z_g | s_t) of Eq. (11) (Sec. 4.5's sampling steps), the physics loss terms of Algorithm 1, line 7
(constraint violations, ODE consistency, the energy bounds of Sec. 4.4; vae.physics_loss weighs them), and one scripted
controller per task (R's rollout policy and the exploration expert). Every scene constant is read from `envs.SCENE`.
Contact and limit switches are sigmoids / softplus of stated sharpness, so every right-hand side is C^1 and the losses
have gradients through contact onsets and limits.

References
- The paper: Nguyen et al., "Physically-Grounded Goal Imagination: Physics-Informed VAE for
  Self-Supervised RL" (the sections, equations and Algorithm 1 cited in this module).
- Runge-Kutta classical 4th-order scheme: E. Hairer, S. Norsett, G. Wanner, "Solving Ordinary
  Differential Equations I", Springer 1993, Section II.1 (Table 1.2).
- Quasi-static pushing (friction dominates, the slider moves only while pushed): M. Mason,
  "Mechanics and planning of manipulator pushing operations", IJRR 5(3), 1986.
- Physics-integrated VAE with a known functional in the decoder: N. Takeishi, A. Kalousis,
  "Physics-integrated variational autoencoders for robust and interpretable generative
  modeling", NeurIPS 2021; p^3-VAE: G. Thoreau et al. 2022 (the paper's [thoreau2022physics]).
"""
import numpy as np
import torch
from torch.nn.functional import softplus  # softplus(x, beta) = log(1 + exp(beta x)) / beta: a C^inf max(0, x)

import envs


# --------------------------------------------------------------------------- RK4
def rk4_step(f, y, u, h):
    """One classical RK4 step of y' = f(y, u) with u held constant over the step; y: (B, D), u: (B, A)
    (anything f accepts), h: step in seconds. k1 = f(y), k2 = f(y + h/2 k1), k3 = f(y + h/2 k2),
    k4 = f(y + h k3), y_next = y + h/6 (k1 + 2 k2 + 2 k3 + k4)   (Hairer et al., Table II.1.2)."""
    k1 = f(y, u)
    k2 = f(y + 0.5 * h * k1, u)
    k3 = f(y + 0.5 * h * k2, u)
    k4 = f(y + h * k3, u)
    return y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rk4(f, y0, u, h, steps):
    """RK4 rollout over `steps` steps of size h, the functional F of Eq. (5): the final state (B, D).
    u is either constant, shape (B, A), or one control per step, shape (steps, B, A)."""
    y, per_step = y0, torch.is_tensor(u) and u.dim() == y0.dim() + 1
    for i in range(steps):
        y = rk4_step(f, y, u[i] if per_step else u, h)
    return y


# ------------------------------------------------------------------ smooth primitives
# Sharpness of the smooth switches, in 1/m (1/rad for joint angles): sigmoid(k x) rises from
# 0.12 to 0.88 over |x| < 2/k. The stiffest term, about k * v_max / 4, times the RK4 sub-step
# h = dt / SUBSTEPS stays below RK4's stability bound (~2.8) for every task.
K_LIMIT = 3000.0  # 1/m: actuator stops at the hand box / grip range, puck at the walls (~0.7 mm)
K_JOINT = 1000.0  # 1/rad: joint-limit stops (~2 mrad, ~0.4 mm at the fingertip; needs 16 sub-steps)
LIMIT_OFFSET = 2.0  # the stop gate is sigmoid(k (hi - q) - 2): 0.5 at 2/k inside the limit, 0.12 at it
K_CONTACT = 1000.0  # 1/m: pad-cube, grasp and cube-table contact gates (~2 mm)
BETA_V = 500.0  # s/m: softplus sharpness for "only an approaching contact pushes" (log2/BETA_V = 1.4 mm/s)
BETA_STOP = 1000.0  # s/m (s/rad): sp(v) - sp(-v) split of a velocity at a limit (drift log2/BETA_STOP)
SUBSTEPS = 8  # RK4 steps per control step dt (h = 5 ms at dt = 0.04 s); the reacher uses 16
HINGE_EPS = 1e-3  # m (or rad): width of the C^1 hinge used by the violations
# Validity weights of P = exp(-sum w v): 200 per metre, so a violation v of 1 cm gives P = 0.14,
# 3.5 mm 0.5, 1 mm 0.82; a joint angle's is 200/m times the reach in m/rad (shoulder L1 + L2, elbow
# L2), so a joint-limit excess weighs like the fingertip displacement it causes.
W_LENGTH = 200.0
SERVO_SLACK = 1.05  # servos settle up to a residual (<= 2% extra travel): energy bounds allow 5% more


def smooth_hinge(x, eps=HINGE_EPS):
    """C^1 hinge: 0 for x <= 0, x^2 / (2 eps) on (0, eps), x - eps / 2 beyond (exactly 0 when valid)."""
    return torch.where(x <= 0, torch.zeros_like(x), torch.where(x < eps, x * x / (2 * eps), x - eps / 2))


def safe_norm(x, dim=-1, eps=1e-9):
    """Euclidean norm with a finite gradient at 0."""
    return torch.sqrt((x * x).sum(dim) + eps * eps)


def smooth_abs(x, eps=1e-4):
    """sqrt(x^2 + eps^2): a C^inf |x| (eps = 0.1 mm)."""
    return torch.sqrt(x * x + eps * eps)


def box_excess(p, low, high):
    """Distance from points p (B, D) to the box [low, high], 0 inside (env _box_excess; finite gradient)."""
    return safe_norm(torch.maximum(low - p, p - high).clamp(min=0.0), eps=1e-6) - 1e-6


def box_overlap(c1, h1, c2, h2):
    """Penetration depth of axis-aligned boxes: smallest per-axis overlap, 0 apart (env _box_overlap)."""
    return torch.amin(h1 + h2 - torch.abs(c1 - c2), dim=-1).clamp(min=0.0)


def limit_stop(q, v, lo, hi, k):
    """Velocity v of a coordinate q, stopped smoothly at the limits lo <= q <= hi (C^1 in q, v). v = sp(v) - sp(-v)
    exactly (sp = softplus); the outward part is gated by a sigmoid of the distance to the limit:
    q' = sp(v) sigma(k (hi - q) - c) - sp(-v) sigma(k (q - lo) - c), c = LIMIT_OFFSET. Far from the limits q' = v;
    inward motion stays free. Pushing on a limit for one control step overshoots it by ln(1 + k |v| dt e^-c) / k
    (0.7 mm for the hand box); at rest on a limit (v = 0) q drifts inward at < log2 / BETA_STOP (0.03 mm/step)."""
    c = LIMIT_OFFSET
    return (softplus(v, BETA_STOP) * torch.sigmoid(k * (hi - q) - c)
            - softplus(-v, BETA_STOP) * torch.sigmoid(k * (q - lo) - c))


# ------------------------------------------------------------------ base model
class TaskModel:
    """One task's physics (Sec. 4.6): state layout, smooth ODE, key points, violations, P and R. y has `ode_dim`
    components: the env's state layout first (`y[..., :state_dim]`), internal variables a single frame does not show
    (pickplace: the cube's velocity) after them. z_I holds the state components `z_index` (all of them, except the
    reacher's: its joint angles, the tip following by forward kinematics); to_ode completes a z_I-sized state."""

    name, keypoint_names = None, ()

    def __init__(self):
        s = self.scene = envs.SCENE[self.name]
        self.state_names = tuple(s["state_names"])
        self.state_dim = self.ode_dim = len(self.state_names)
        self.z_index = list(range(self.state_dim))
        self.action_dim, self.dt, self.horizon = s["action_dim"], s["dt"], s["max_episode_steps"]
        self.goal_index, self.substeps = list(s["goal_index"]), SUBSTEPS
        # R = exp(-d^2 / sigma^2), sigma = 2 x success threshold: R = 0.78 at the threshold, 0.37 at 2x.
        self.sigma_reach = 2.0 * s["success_threshold"]
        self.weights = {}  # validity weight w per violation name (1/m or 1/rad)

    def c(self, key, like):
        """Scene constant `key` as a tensor of like's dtype and device."""
        return torch.as_tensor(self.scene[key], dtype=like.dtype, device=like.device)

    def hand_box(self, like):
        """(low, high) of the hand box (pusher, pickplace) as tensors like `like`."""
        return self.c("hand_low", like), self.c("hand_high", like)

    # -- ODE -----------------------------------------------------------------------------------
    def to_ode(self, state, velocity=None):
        """(B, state_dim) env state (+ optional d(state)/dt, unused here) -> (B, ode_dim) y."""
        return state

    def dynamics(self, y, u):
        """dy/dt = f(y, u) of the subclass docstring (Sec. 4.6 task model), C^1 in y; u in [-1, 1]^A."""
        raise NotImplementedError

    def step(self, y, u):
        """y(t + dt) from y(t) under u held over one control step: RK4 with `substeps` sub-steps."""
        return rk4(self.dynamics, self.to_ode(y), u.clamp(-1.0, 1.0), self.dt / self.substeps, self.substeps)

    def rollout(self, y, u, k):
        """F of Eq. (5): the state after k control steps from y (k = 0: to_ode(y)) under a control held
        over all steps (B, A), or a closed-loop policy: a callable u(y) -> (B, A) applied at each step."""
        y = self.to_ode(y)
        for _ in range(k):
            y = self.step(y, u(y) if callable(u) else u)
        return y

    # -- geometry and validity -----------------------------------------------------------------
    def forward_kinematics(self, y):
        """(B, K, 3) world key points in keypoint_names order: what the physics layer of Eq. (5) renders."""
        raise NotImplementedError

    def violations(self, y):
        """{name: (B,) >= 0}: the terms of P in Eq. (11), env.violations smoothed (same names, units, tol)."""
        raise NotImplementedError

    def validity(self, y):
        """P(z_g) of Eq. (11) / Sec. 4.5 step 2: exp(-sum_n w_n v_n(y)), 1 exactly when valid."""
        v = self.violations(self.to_ode(y))
        return torch.exp(-sum(self.weights[n] * v[n] for n in v))

    def energy_terms(self, y_t, y_next):
        """{name: (B,) >= 0} energy / smoothness violations of a consecutive pair (see subclasses)."""
        raise NotImplementedError

    # -- reachability --------------------------------------------------------------------------
    def controller(self, y, y_goal):
        """Bounded greedy action in [-1, 1]^A toward y_goal: R's rollout policy and (via `act`) the expert."""
        raise NotImplementedError

    def act(self, state, goal_state):
        """The controller on one env state toward one goal state, numpy in and out: the scripted
        expert of envs.collect (envs.py has no torch), env.goal_to_state(goal) as the goal."""
        y, g = (torch.as_tensor(np.asarray(v, np.float32))[None] for v in (state, goal_state))
        with torch.no_grad():
            return self.controller(self.to_ode(y), self.to_ode(g))[0].numpy().astype(np.float64)

    def reachability(self, y_goal, y_now, horizon=None):
        """R(z_g | s_t) of Eq. (11) / Sec. 4.5 step 3, in [0, 1]: the model rolled out from y_now for `horizon` control
        steps (default: the episode's) under the greedy controller, its final distance d over the goal components scored
        exp(-d^2 / sigma_reach^2); no gradients. y_goal (B, D); y_now (B, D), or (D,) / (1, D) against B goals."""
        horizon = self.horizon if horizon is None else horizon
        with torch.no_grad():
            y_goal, y = self.to_ode(y_goal), self.to_ode(y_now.reshape(-1, y_now.shape[-1]))
            y = y.expand(y_goal.shape[0], -1) if y.shape[0] == 1 else y
            y = self.rollout(y, lambda y: self.controller(y, y_goal), horizon)
            d = safe_norm(y[:, self.goal_index] - y_goal[:, self.goal_index])
            return torch.exp(-(d / self.sigma_reach) ** 2)


def _toward(target, now, step):
    """Greedy bounded action toward target (position servo: next = now + a step): the whole vector
    (target - now) / step scaled down to the box [-1, 1]^n, so the path stays a straight line."""
    a = (target - now) / step
    return a / a.abs().amax(-1, keepdim=True).clamp(min=1.0)


# ------------------------------------------------------------------ reacher
class ReacherModel(TaskModel):
    """2-link planar arm. y = (q1, q2, tip_x, tip_y); tip = FK(q) is carried along by its Jacobian.
    z_I = (q1, q2): to_ode draws the tip by FK, so a decoded state always has the tip its links reach.

    q_i' = limit_stop(q_i, a_i max_joint_step / dt, joint_range_i): the servo reaches the target
    clip(q + a max_joint_step, range) within one control step (env), so the step-averaged joint
    velocity is a max_joint_step / dt, stopped at the joint limits; tip' = J(q) q'."""

    name, keypoint_names = "reacher", ("base", "elbow", "tip")

    def __init__(self):
        super().__init__()
        l1, l2 = self.scene["link_lengths"]
        self.substeps = 2 * SUBSTEPS  # K_JOINT * v_max / 4 * h = 2.3 < 2.8 at h = 2.5 ms
        self.z_index = [0, 1]
        self.weights = {"shoulder_range": W_LENGTH * (l1 + l2), "elbow_range": W_LENGTH * l2, "tip_fk": W_LENGTH}

    def fk(self, q):
        """q (B, 2) -> elbow (B, 2), tip (B, 2) in world xy (the env's Reacher.fk)."""
        (l1, l2), base = self.scene["link_lengths"], self.c("base_xy", q)
        a1, a12 = q[:, 0], q[:, 0] + q[:, 1]
        elbow = base + l1 * torch.stack([torch.cos(a1), torch.sin(a1)], -1)
        return elbow, elbow + l2 * torch.stack([torch.cos(a12), torch.sin(a12)], -1)

    def to_ode(self, state, velocity=None):
        """(B, 2) joint angles -> (B, 4) with the FK tip; a (B, 4) state is left as it is."""
        return state if state.shape[-1] == self.ode_dim else torch.cat([state, self.fk(state)[1]], -1)

    def dynamics(self, y, u):
        (l1, l2), s = self.scene["link_lengths"], self.scene
        lo, hi = self.c("joint_range", y).T  # (2,), (2,)
        q = y[:, :2]
        w = limit_stop(q, u * (s["max_joint_step"] / self.dt), lo, hi, K_JOINT)  # (B, 2)
        a1, a12, w12 = q[:, 0], q[:, 0] + q[:, 1], w[:, 0] + w[:, 1]
        tip_dot = torch.stack([-l1 * torch.sin(a1) * w[:, 0] - l2 * torch.sin(a12) * w12,
                               l1 * torch.cos(a1) * w[:, 0] + l2 * torch.cos(a12) * w12], -1)
        return torch.cat([w, tip_dot], -1)  # (B, 4)

    def forward_kinematics(self, y):
        elbow, _ = self.fk(y[:, :2])
        base, z = self.c("base_xy", y).expand_as(elbow), self.c("arm_z", y).expand(y.shape[0], 1)
        pts = [base, elbow, y[:, 2:4]]  # the tip key point is the state's tip (the simulator's "tip" site)
        return torch.stack([torch.cat([p, z], -1) for p in pts], 1)  # (B, 3, 3)

    def violations(self, y):
        (lo1, hi1), (lo2, hi2) = self.scene["joint_range"]
        q1, q2, tol = y[:, 0], y[:, 1], self.scene["joint_tol"]
        _, tip = self.fk(y[:, :2])
        return {"shoulder_range": smooth_hinge(torch.maximum(lo1 - q1, q1 - hi1) - tol),
                "elbow_range": smooth_hinge(torch.maximum(lo2 - q2, q2 - hi2) - tol),
                "tip_fk": smooth_hinge(safe_norm(y[:, 2:4] - tip) - self.scene["fingertip_tol"])}

    def energy_terms(self, y_t, y_next):
        """joint_speed: |dq| per step is bounded by the servo step max_joint_step (+ SERVO_SLACK)."""
        dq = torch.abs(y_next[:, :2] - y_t[:, :2])
        return {"joint_speed": smooth_hinge(dq - SERVO_SLACK * self.scene["max_joint_step"]).sum(-1)}

    def ik(self, tip):
        """Both IK branches for tip (B, 2): (2, B, 2); unreachable tips get the nearest annulus point."""
        (l1, l2), base = self.scene["link_lengths"], self.c("base_xy", tip)
        p = tip - base
        c2 = (((p * p).sum(-1) - l1 * l1 - l2 * l2) / (2 * l1 * l2)).clamp(-1.0, 1.0)
        sols = []
        for sign in (1.0, -1.0):
            q2 = sign * torch.acos(c2)
            q1 = torch.atan2(p[:, 1], p[:, 0]) - torch.atan2(l2 * torch.sin(q2), l1 + l2 * torch.cos(q2))
            q1 = torch.atan2(torch.sin(q1), torch.cos(q1))  # wrap to (-pi, pi]
            sols.append(torch.stack([q1, q2], -1))
        return torch.stack(sols)

    def controller(self, y, y_goal):
        """Joint-space move to the IK branch (clamped into the joint box) nearer the current q."""
        lo, hi = self.c("joint_range", y).T
        q = y[:, :2]
        sols = torch.maximum(torch.minimum(self.ik(y_goal[:, 2:4]), hi), lo)  # (2, B, 2)
        reach_err = torch.stack([safe_norm(self.fk(s)[1] - y_goal[:, 2:4]) for s in sols])  # (2, B)
        cost = reach_err * 100.0 + (sols - q).abs().amax(-1)  # prefer the branch that reaches
        q_star = torch.where((cost[0] <= cost[1])[:, None], sols[0], sols[1])
        return _toward(q_star, q, self.scene["max_joint_step"])


# ------------------------------------------------------------------ pusher
K_PUSH = 2000.0  # 1/m: hand-puck contact gate (~1 mm), tuned on envs.collect pushes
K_PEN = 400.0  # 1/s: rate at which a contact penetration is resolved by moving the pushed body


class PusherModel(TaskModel):
    """Hand pushes a puck on a table. y = (hand_x, hand_y, puck_x, puck_y).

    v_h = limit_stop(hand, a hand_step / dt, hand box)   (servo reaches its target in one step)
    puck' = limit_stop(puck, c(pen) [sp(v_h . n) + K_PEN hinge(pen)] n, wall box), with
    n = (puck - hand) / |puck - hand|, pen = r_hand + r_puck - |puck - hand| and the contact gate
    c = sigmoid(K_PUSH pen); hand' = v_h - c sp((v_h - puck') . n) n (a puck pinned at a wall stops the hand).
    Quasi-static (Mason 1986): the hand-puck contact is frictionless (env: condim 1), so the puck takes the hand's
    normal velocity; friction and damping stop it within a control step, so no momentum is carried (see energy_loss)."""

    name, keypoint_names = "pusher", ("hand", "puck")

    def __init__(self):
        super().__init__()
        self.weights = {"hand_box": W_LENGTH, "puck_table": W_LENGTH, "hand_puck_overlap": W_LENGTH}

    def puck_box(self, like):
        """Box the puck centre stays in: the walls' inner faces shrunk by the puck radius."""
        r = self.c("puck_radius", like)
        return self.c("table_low", like) + r, self.c("table_high", like) - r

    def dynamics(self, y, u):
        s = self.scene
        hand, puck = y[:, :2], y[:, 2:4]
        hand_dot = limit_stop(hand, u * (s["hand_step"] / self.dt), *self.hand_box(y), K_LIMIT)
        d = puck - hand
        dist = safe_norm(d, eps=1e-6)
        n, pen = d / dist[:, None], s["hand_radius"] + s["puck_radius"] - dist
        gate = torch.sigmoid(K_PUSH * pen)
        speed = gate * (softplus((hand_dot * n).sum(-1), BETA_V) + K_PEN * smooth_hinge(pen))
        puck_dot = limit_stop(puck, speed[:, None] * n, *self.puck_box(y), K_LIMIT)
        # A puck blocked by a wall blocks the hand: remove the hand's approach speed relative to it.
        approach = softplus(((hand_dot - puck_dot) * n).sum(-1), BETA_V)
        hand_dot = hand_dot - (gate * approach)[:, None] * n
        return torch.cat([hand_dot, puck_dot], -1)  # (B, 4)

    def forward_kinematics(self, y):
        z = self.c("puck_height", y).expand(y.shape[0], 1) / 2  # hand and puck touch at this height
        return torch.stack([torch.cat([y[:, :2], z], -1), torch.cat([y[:, 2:4], z], -1)], 1)  # (B, 2, 3)

    def violations(self, y):
        s, tol = self.scene, self.scene["contact_tol"]
        gap = safe_norm(y[:, :2] - y[:, 2:4]) - s["hand_radius"] - s["puck_radius"]
        return {"hand_box": smooth_hinge(box_excess(y[:, :2], *self.hand_box(y)) - s["box_tol"]),
                "puck_table": smooth_hinge(box_excess(y[:, 2:4], *self.puck_box(y)) - tol),
                "hand_puck_overlap": smooth_hinge(-gap - tol)}

    def energy_terms(self, y_t, y_next):
        """hand_speed: per-axis |d hand| <= hand_step (the actuator's bound, + SERVO_SLACK);
        puck_work: friction dominates, so the puck moves no farther than the hand pushing it, and
        only if the hand can touch it within the step: |d puck| <= |d hand| sigma(K (R + |d hand| - dist))."""
        s = self.scene
        dh, dp = y_next[:, :2] - y_t[:, :2], safe_norm(y_next[:, 2:4] - y_t[:, 2:4])
        dh_norm, dist = safe_norm(dh), safe_norm(y_t[:, 2:4] - y_t[:, :2])
        reach = torch.sigmoid(K_CONTACT * (s["hand_radius"] + s["puck_radius"] + dh_norm - dist))
        return {"hand_speed": smooth_hinge(dh.abs() - SERVO_SLACK * s["hand_step"]).sum(-1),
                "puck_work": smooth_hinge(dp - dh_norm * reach - s["contact_tol"])}

    def controller(self, y, y_goal):
        """Get behind the puck (around it if needed), push it along the line to its goal, then the hand to its goal."""
        s = self.scene
        R = s["hand_radius"] + s["puck_radius"]
        hand, puck, target = y[:, :2], y[:, 2:4], y_goal[:, 2:4]
        to_goal = target - puck
        dist = safe_norm(to_goal)
        e = to_goal / dist[:, None]  # push direction
        nrm = torch.stack([-e[:, 1], e[:, 0]], -1)
        along, side = ((hand - puck) * e).sum(-1, keepdim=True), ((hand - puck) * nrm).sum(-1, keepdim=True)
        sgn = torch.where(side >= 0, 1.0, -1.0)
        around_near = puck + along * e + sgn * (R + 0.025) * nrm  # step sideways, out of the way
        around_far = puck - (R + 0.02) * e + sgn * (R + 0.025) * nrm  # then behind it
        line_up = puck - (R + 0.01) * e
        push = puck - R * e + torch.clamp(dist[:, None], max=s["hand_step"]) * e - side * nrm
        way = torch.where(along > -R + 0.01, torch.where(side.abs() < R + 0.015, around_near, around_far),
                          torch.where(side.abs() > 0.01, line_up, push))
        way = torch.where(dist[:, None] < 0.01, y_goal[:, :2], way)  # puck done: hand to its goal
        return _toward(way, hand, s["hand_step"])


# ------------------------------------------------------------------ pickplace
K_TABLE = 1.0e4  # 1/s^2: table contact stiffness per unit mass (rest sag g / K_TABLE ~ 1 mm)
D_TABLE = 200.0  # 1/s: table contact damping per unit mass (critical: 2 sqrt(K_TABLE))
K_HOLD = 100.0  # 1/s: a held cube's internal velocity relaxes to the hand's at this rate
FRICTION_EPS = 0.05  # m/s: Coulomb friction is smoothed below this sliding speed (at N = m g)
# Squeeze gate sigmoid(K_SQUEEZE (-a[2] - A_SQUEEZE)): in the env, a held cube stays put
# for a[2] <= -0.1 and slides out for a[2] >= -0.05 (squeeze force ~ servo stiffness * a[2]).
K_SQUEEZE, A_SQUEEZE = 60.0, 0.075
GRASP_OVERLAP = 0.005  # m: a pad face must overlap the cube face by this much (in y and z) to hold it


class PickPlaceModel(TaskModel):
    """Hand y-z + two-finger gripper (opening along x) + cube, all in the x = 0 plane (envs.SCENE["pickplace"]).
    y = (hand yz, grip, cube yz, cube velocity yz).

    hand' = limit_stop(hand, a[:2] hand_step / dt, hand box), its z low raised to the cube's top + pad height when
    the closed pads are over the cube (on_top: they stand on it);
    grip' = limit_stop(grip, a[2] grip_step / dt, [lo_eff, hi]), lo_eff rising to the cube width
    2 h when the cube lies between the pads (the pads stop on it; a[2] < 0 closes, as in the env);
    held = between * closed * squeeze: smooth indicators that the cube overlaps the pads in y and z,
    that grip <= 2 h + grip_hold_tol, and that a[2] < -0.075 (the env's pads squeeze only while
    commanded to close; slip at weak squeezes is not modelled);
    cube' = held hand' + (1 - held) (v + pad_push) (pad_push: quasi-static shove by a pad, along y);
    v' = held K_HOLD (hand' - v) + (1 - held) (-g e_z + N e_z - mu N v_y / |v_y|_eps e_y - D_TABLE sigma(K pen) v_z e_z),
    with the table's normal force per unit mass N = K_TABLE sp(pen), pen = table_z + h - cube_z: gravity, a stiff
    critically damped table contact and Coulomb friction (cube_friction), smoothed at |v| ~ FRICTION_EPS N / g. The
    table is unbounded in y (the hand box keeps the cube well inside the real one)."""

    name, keypoint_names = "pickplace", ("hand", "cube", "pad_l", "pad_r")

    def __init__(self):
        super().__init__()
        self.ode_dim = self.state_dim + 2
        names = ["hand_box", "grip_range", "cube_off_table", "cube_below_table",
                 "pad_l_cube_overlap", "pad_r_cube_overlap", "palm_cube_overlap", "cube_unsupported"]
        self.weights = {n: W_LENGTH for n in names}

    def to_ode(self, state, velocity=None):
        """Append the cube's velocity (from `velocity` = d(state)/dt, else 0: at rest)."""
        if state.shape[-1] == self.ode_dim:
            return state
        return torch.cat([state, velocity[:, 3:5] if velocity is not None else torch.zeros_like(state[:, :2])], -1)

    def cube_rel(self, y):
        """(B, 2) cube centre minus its grasped position hand + (0, grasp_offset), in (y, z)."""
        return y[:, 3:5] - y[:, :2] - y.new_tensor([0.0, self.scene["grasp_offset"]])

    def grasp(self, y):
        """Smooth indicators (B,) of the cube lying between the pads and of a closed grasp (held
        if the action squeezes), and rel = cube - hand - grasp offset (B, 2)."""
        s = self.scene
        h, (_, py, pz) = s["cube_half"], s["pad_half"]
        rel = self.cube_rel(y)
        a = smooth_abs(rel)
        between = (torch.sigmoid(K_CONTACT * (py + h - GRASP_OVERLAP - a[:, 0]))  # pad faces overlap it in y
                   * torch.sigmoid(K_CONTACT * (pz + h - GRASP_OVERLAP - a[:, 1])))  # ... and in z
        closed = torch.sigmoid(K_CONTACT * (2 * h + s["grip_hold_tol"] - y[:, 2]))
        return between, between * closed, rel

    def dynamics(self, y, u):
        s = self.scene
        h, g, mu = s["cube_half"], s["gravity"], s["cube_friction"]
        hand, grip, cube, vel = y[:, :2], y[:, 2], y[:, 3:5], y[:, 5:7]
        between, grasped, rel = self.grasp(y)
        # The pads squeeze (and friction holds the cube) only while a[2] commands closing (env).
        held = grasped * torch.sigmoid(K_SQUEEZE * (-u[:, 2] - A_SQUEEZE))
        low, high = self.hand_box(y)
        low = torch.stack([low[0].expand_as(grip), low[1] + self.on_top(y) * (self.top_z(y) - low[1])], -1)
        hand_dot = limit_stop(hand, u[:, :2] * (s["hand_step"] / self.dt), low, high, K_LIMIT)
        lo, hi = s["grip_range"]
        lo_eff = lo + between * (2 * h - lo)
        grip_dot = limit_stop(grip, u[:, 2] * (s["grip_step"] / self.dt), lo_eff, hi, K_LIMIT)
        # Free cube: gravity, table normal force N (per unit mass), table damping, Coulomb friction along y.
        pen = s["table_z"] + h - cube[:, 1]
        normal = K_TABLE * softplus(pen, K_CONTACT)  # (B,) ~ g when resting
        # Coulomb friction -mu N v / |v|, smoothed below |v| ~ FRICTION_EPS N / g: the slope at rest
        # stays mu g / FRICTION_EPS (RK4-stable) however hard the table pushes.
        eps2 = (FRICTION_EPS * normal / g) ** 2
        friction = -mu * normal * vel[:, 0] / torch.sqrt(vel[:, 0] ** 2 + eps2 + 1e-12)
        acc_z = -g + normal - torch.sigmoid(K_CONTACT * pen) * D_TABLE * vel[:, 1]
        free_acc = torch.stack([friction, acc_z], -1)  # (B, 2)
        push = torch.stack([self.pad_push(y, hand_dot), torch.zeros_like(grip)], -1)
        cube_dot = held[:, None] * hand_dot + (1 - held)[:, None] * (vel + push)
        vel_dot = held[:, None] * K_HOLD * (hand_dot - vel) + (1 - held)[:, None] * free_acc
        return torch.cat([hand_dot, grip_dot[:, None], cube_dot, vel_dot], -1)  # (B, 7)

    def top_z(self, y):
        """(B,) hand z at which the pads' bottom rests on the cube's top."""
        return y[:, 4] + self.scene["cube_half"] + self.scene["pad_half"][2]

    def on_top(self, y):
        """(B,) smooth indicator that the pads are over the cube, closed narrower than it (they overlap it in x and y):
        the hand cannot descend below top_z (a stop, like the box's)."""
        s = self.scene
        h, (_, py, _) = s["cube_half"], s["pad_half"]
        return (torch.sigmoid(K_CONTACT * (2 * h - y[:, 2])) * torch.sigmoid(K_CONTACT * (py + h - (y[:, 3] - y[:, 0]).abs()))
                * torch.sigmoid(K_CONTACT * (y[:, 1] - self.top_z(y) + 0.005)))

    def pad_push(self, y, hand_dot):
        """(B,) cube velocity along y from the pads pushing it (quasi-static). For each pad: per-axis box overlaps o
        (pad vs cube, x y z); contact gate prod_a sigmoid(K o_a); a pad that overlaps the cube less in y than in x came
        at it from the side and shoves it along y (weight sigmoid(K (o_x - o_y))) with speed sp(pad velocity toward
        the cube) + K_PEN hinge(o_y); one that overlaps it less in x is closing on it (the grip stops: lo_eff)."""
        h, px = self.scene["cube_half"], self.scene["pad_half"][0]
        half = self.c("pad_half", y) + h  # (3,) overlap threshold per axis
        v = torch.zeros_like(y[:, 3])
        for sign in (-1.0, 1.0):  # pad_l at x = -(grip/2 + px), pad_r at +(grip/2 + px); the cube at x = 0
            d = torch.stack([-sign * (y[:, 2] / 2 + px), y[:, 3] - y[:, 0], y[:, 4] - y[:, 1]], -1)  # cube - pad
            o = half - smooth_abs(d)  # (B, 3) overlaps
            gate = torch.sigmoid(K_CONTACT * o).prod(-1)
            w_y = torch.sigmoid(K_CONTACT * (o[:, 0] - o[:, 1]))
            n = torch.tanh(d[:, 1] / 1e-3)  # outward direction along y
            speed = softplus(n * hand_dot[:, 0], BETA_V) + K_PEN * smooth_hinge(o[:, 1])
            v = v + gate * w_y * n * speed
        return v

    def parts(self, y):
        """World centres (B, 3) and half sizes (3,) of pad_l, pad_r and palm (env PickPlace._parts)."""
        (px, _, pz), (_, _, mz) = self.scene["pad_half"], self.scene["palm_half"]
        zeros, pad = torch.zeros_like(y[:, 2]), self.c("pad_half", y)
        hand = torch.stack([zeros, y[:, 0], y[:, 1]], -1)
        off = torch.stack([y[:, 2] / 2 + px, zeros, zeros], -1)
        palm = hand + torch.stack([zeros, zeros, zeros + pz + mz], -1)
        return {"pad_l": (hand - off, pad), "pad_r": (hand + off, pad), "palm": (palm, self.c("palm_half", y))}

    def forward_kinematics(self, y):
        p, zeros = self.parts(y), torch.zeros_like(y[:, :1])
        hand, cube = torch.cat([zeros, y[:, :2]], -1), torch.cat([zeros, y[:, 3:5]], -1)
        return torch.stack([hand, cube, p["pad_l"][0], p["pad_r"][0]], 1)  # (B, 4, 3) world points

    def violations(self, y):
        s, tol = self.scene, self.scene["contact_tol"]
        h, hand, grip, cube = s["cube_half"], y[:, :2], y[:, 2], y[:, 3:5]
        lo, hi = s["grip_range"]
        v = {"hand_box": smooth_hinge(box_excess(hand, *self.hand_box(y)) - s["box_tol"]),
             "grip_range": smooth_hinge(torch.maximum(lo - grip, grip - hi) - tol),  # pads pressed on a cube
             "cube_off_table": smooth_hinge(box_excess(cube[:, :1], self.c("table_low", y)[1:] + h,
                                                       self.c("table_high", y)[1:] - h) - tol),
             "cube_below_table": smooth_hinge(s["table_z"] + h - cube[:, 1] - tol)}
        cube3, cube_half = torch.cat([torch.zeros_like(cube[:, :1]), cube], -1), torch.full((3,), h, dtype=y.dtype)
        for part, (c, half) in self.parts(y).items():
            v[f"{part}_cube_overlap"] = smooth_hinge(box_overlap(c, half, cube3, cube_half) - tol)
        # Above its resting height the cube must be held: centred between closed pads.
        hold = torch.cat([smooth_hinge(self.cube_rel(y).abs() - self.c("hold_tol", y)),
                          smooth_hinge((grip - 2 * h).abs() - s["grip_hold_tol"])[:, None]], -1)
        lifted = smooth_hinge(cube[:, 1] - envs.cube_rest_z(s))
        v["cube_unsupported"] = torch.minimum(lifted, safe_norm(hold, eps=1e-6) - 1e-6)
        return v

    def energy_terms(self, y_t, y_next):
        """hand_speed / grip_speed: per-step displacement within the actuator bounds; cube_lift: the cube's potential
        energy rises only when a closed grip holds it (no other work lifts it): d cube_z <= 0 unless held at t or at
        t + 1 (a grasp that closes within the step)."""
        s, d = self.scene, y_next[:, :5] - y_t[:, :5]
        held = torch.maximum(self.grasp(self.to_ode(y_t))[1], self.grasp(self.to_ode(y_next))[1])
        return {"hand_speed": smooth_hinge(d[:, :2].abs() - SERVO_SLACK * s["hand_step"]).sum(-1),
                "grip_speed": smooth_hinge(d[:, 2].abs() - SERVO_SLACK * s["grip_step"]),
                "cube_lift": (1 - held) * smooth_hinge(d[:, 4] - s["contact_tol"])}

    def controller(self, y, y_goal):
        """Open above the cube, descend, close, carry the cube to its goal (release on a table goal),
        then take the hand to its goal."""
        s = self.scene
        h, step = s["cube_half"], s["hand_step"]
        off = y.new_tensor([0.0, s["grasp_offset"]])
        hand, grip, cube, cube_goal = y[:, :2], y[:, 2:3], y[:, 3:5], y_goal[:, 3:5]
        clear_z = s["table_z"] + 2 * h + s["pad_half"][2] + 0.015  # pads clear a cube on the table
        table_goal = cube_goal[:, 1:2] <= envs.cube_rest_z(s)
        _, held, rel = self.grasp(y)
        held = (held > 0.5)[:, None]
        open_, close = torch.ones_like(grip), -torch.ones_like(grip)
        act = lambda target, g: torch.cat([_toward(target, hand, step), g], -1)  # noqa: E731  [hand to target, grip]
        # Holding: carry (high enough to clear the table while far), release on a table goal.
        carry = cube_goal - off - rel
        far = (cube[:, :1] - cube_goal[:, :1]).abs()
        carry_hi = torch.cat([carry[:, :1], torch.maximum(carry[:, 1:2], torch.full_like(grip, clear_z))], -1)
        carry_target = torch.where(far > 0.03, carry_hi, carry)
        placed = table_goal & ((cube[:, 1:2] - cube_goal[:, 1:2]).abs() < 0.004) & (far < 0.005)
        a_held = torch.where(placed, act(hand, open_), act(carry_target, close))
        # Not holding: done -> hand to its goal; else approach from above, open, descend, close.
        done = safe_norm(cube - cube_goal)[:, None] < 0.015
        y_err = (hand[:, :1] - cube[:, :1]).abs()
        above = torch.cat([cube[:, :1], torch.clamp(cube[:, 1:2] - off[1], min=clear_z)], -1)
        lift_first = torch.cat([hand[:, :1], torch.full_like(grip, clear_z)], -1)
        grasp_at = cube - off
        a_free = torch.where(
            y_err > 0.008,
            torch.where((hand[:, 1:2] < clear_z - 0.01) & (y_err > 0.02), act(lift_first, open_), act(above, open_)),
            torch.where((grip < 2 * h + 0.02) & (hand[:, 1:2] > grasp_at[:, 1:2] + 0.01), act(hand, open_),
                        torch.where((hand[:, 1:2] - grasp_at[:, 1:2]).abs() > 0.004, act(grasp_at, open_),
                                    act(grasp_at, close))))
        # Done: lift straight up out of the way first, then go to the hand goal (open).
        leave = (hand[:, 1:2] < clear_z - 0.005) & (y_err < 0.03)
        a_done = torch.where(leave, act(lift_first, open_), act(y_goal[:, :2], open_))
        return torch.where(held, a_held, torch.where(done, a_done, a_free))


PHYSICS = {"reacher": ReacherModel(), "pusher": PusherModel(), "pickplace": PickPlaceModel()}


# ------------------------------------------------------------------ loss terms (Alg. 1, line 7)
def ode_consistency_loss(model, y_t, u_t, y_next, scale=None):
    """ODE consistency of Alg. 1, line 7: mean_B ||y_{t+1} - RK4(y_t, a_t)||^2 over the z_I components (model.z_index),
    on REAL consecutive frames (x_t, a_t, x_{t+1}). y_t, y_next are z_I-sized, (B, state_dim) or (B, ode_dim); `scale`
    (len(z_index),) divides each component (the data std) so metres and radians weigh alike; else in m^2 / rad^2."""
    Z = model.z_index
    err = model.step(model.to_ode(y_t), u_t)[:, Z] - model.to_ode(y_next)[:, Z]
    return (err if scale is None else err / scale).pow(2).sum(-1).mean()


def constraint_loss(model, y):
    """Constraint part of Alg. 1, line 7 (Sec. 4.4 "Physics Integration", Sec. 4.6): mean over the
    batch of sum_n w_n v_n(y) = -log P(y), P the validity of Eq. (11). Zero on valid states."""
    v = model.violations(model.to_ode(y))
    return sum(model.weights[n] * v[n] for n in v).mean()


def energy_loss(model, y_t, y_next):
    """Energy / smoothness term of Sec. 4.4 ("Conservation Laws") on consecutive states: mean of W_LENGTH (joint speeds
    in rad: x the arm's reach) x the task's energy_terms. Momentum is not conserved in these friction-dominated scenes
    (see the energy_terms), so it is not a loss; actuator-bounded displacement is."""
    terms = model.energy_terms(model.to_ode(y_t), model.to_ode(y_next))
    scale = W_LENGTH * (sum(model.scene["link_lengths"]) if model.name == "reacher" else 1.0)
    return scale * sum(terms.values()).mean()
