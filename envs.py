"""Visual goal-conditioned MuJoCo environments for PI-RIG: reacher, pusher, pickplace.

The paper's three tasks (Visual Reacher, Visual Pusher, Visual Pick-and-Place) as MJCF scenes, each with one fixed
camera rendered off-screen by `mujoco.Renderer` to 84x84 uint8 images, behind a Gymnasium-style goal-env API (`make`,
reset, step, compute_reward); with the exact validity of a state (`violations`, `is_valid`), the world->pixel
`camera_matrix` (the p3-VAE's physics layer) and the exploration data (`collect`, partly driven by physics.py's scripted
controller, passed in so that this module needs no torch). Every scene constant is typed once, in `SCENE`.

Control (all envs): each control step (dt = 0.04 s) sets the servo targets from the CURRENT state,
target = clip(position + a * step, box) (reacher: joint angles; pusher: hand xy; pickplace: hand xyz and the finger
opening), held for the frame_skip simulation steps. The servos are critically damped position actuators that settle
within the step, so the dynamics are Markov in the positions-only state. The puck is quasi-static (viscous
damping + Coulomb friction on its slide joints, frictionless hand contact); the cube is dynamic (gravity, friction,
falls when released). Grasping is plain MuJoCo contact with friction (elliptic cone), no welds.

References (numbers only, no code):
- The paper: Nguyen et al., "Physically-Grounded Goal Imagination: Physics-Informed VAE for
  Self-Supervised RL" (its three visual tasks).
- multiworld (Nair, Pong et al.), Sawyer tasks `sawyer_push_nips.py`, `sawyer_pick_and_place.py`:
  metre coordinates with the table around y = 0.6, 0.02 m hand step, fixed nominal resets.
- Gymnasium `Reacher-v5` (reacher.xml): a 2-link planar arm of ~0.1 m links, 50-step episodes.
- MuJoCo documentation: position actuators, `gravcomp`, `mujoco.Renderer`.
"""
import math
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's software rasteriser (llvmpipe): 84x84 frames in the calling thread (its workers only add sync)
os.environ.setdefault("LP_NUM_THREADS", "0")

import mujoco  # noqa: E402  (MUJOCO_GL must be set before mujoco is imported)
import numpy as np  # noqa: E402

ENVS = ("reacher", "pusher", "pickplace")

# All lengths in metres, angles in rad, times in s. The state is positions only (what ONE frame
# shows); the puck and the cube have translational joints only (no rotation), so the state vector
# is the full configuration and set_state(state) is exact.
SCENE = {
    "reacher": dict(
        dt=0.04, sim_timestep=0.004, max_episode_steps=50,  # 10 sim steps a control step; 50 as Reacher-v5
        state_names=("q1", "q2", "tip_x", "tip_y"), goal_names=("tip_x", "tip_y"), goal_index=(2, 3),
        action_dim=2, object_index=(0, 1),  # the object part of the goal vector (here the fingertip itself)
        # Gymnasium Reacher-v5: links of 0.1 m and 0.11 m (to the fingertip), shoulder unlimited, elbow
        # +-3.0 rad. Here 0.12 / 0.10 m (elbow visibly off-centre; the reachable annulus has a hole,
        # r >= 0.07 m), both limited so joint limits matter (Sec. 4.6: "joint limits, kinematic chains").
        link_lengths=(0.12, 0.10), joint_range=((-2.4, 2.4), (-2.5, 2.5)),
        max_joint_step=0.15,  # rad per control step at |a| = 1 (joint target = clip(q + a * step))
        base_xy=(0.0, 0.0), arm_z=0.02, fingertip_radius=0.015, link_radius=0.012,  # arm_z: arm plane height
        fingertip_tol=0.005, joint_tol=0.002,  # validity: |tip - FK(q)| (m), joint past its soft limit (rad)
        # Servo natural frequency w (rad/s; see GoalEnv._tune_servos): w * dt = 8 (6 for 150 rad/s)
        servo_omega=200.0, success_threshold=0.02,
    ),
    "pusher": dict(
        dt=0.04, sim_timestep=0.004, max_episode_steps=50,
        state_names=("hand_x", "hand_y", "puck_x", "puck_y"),
        goal_names=("hand_x", "hand_y", "puck_x", "puck_y"), goal_index=(0, 1, 2, 3),
        action_dim=2, object_index=(2, 3),  # the puck part of the goal vector
        hand_step=0.02,  # multiworld SawyerPushAndReachXYEnv action_scale = 0.02 m
        # multiworld SawyerPushNIPS-v0: hand box x +-0.1, y 0.5-0.7 around the fixed puck start (0, 0.6)
        # (nominal_state), hand goals x +-0.05, y 0.55-0.65. Walls: the hand box grown by R + puck_radius.
        hand_low=(-0.1, 0.5), hand_high=(0.1, 0.7), hand_goal_low=(-0.05, 0.55), hand_goal_high=(0.05, 0.65),
        # Puck goals: y as multiworld, x +-0.13, not +-0.2: a push from the start ends with the hand at
        # goal - R e in its box (R = hand_radius + puck_radius, e the push direction), |x| <= 0.15 at y 0.6,
        # 0.14 at y 0.5 / 0.7; less 1 cm. Starts: the hand box shrunk by R (the hand gets behind the puck).
        puck_goal_low=(-0.13, 0.5), puck_goal_high=(0.13, 0.7), puck_start_low=(-0.05, 0.55),
        puck_start_high=(0.05, 0.65), table_low=(-0.18, 0.42), table_high=(0.18, 0.78),
        cam_height=0.6,  # fovy 45: 0.5 m in view; at 0.48 m the judge's render-and-compare test fails
        hand_radius=0.02,  # multiworld: end effector 0.015 m
        puck_radius=0.03,  # multiworld: 0.04 m; smaller here so pushes around it fit the table
        # Sliding friction mu of the puck on the table, a frictionloss mu m g on its x/y slide joints,
        # plus viscous damping (N s/m): the puck is quasi-static, it stops within one control step.
        puck_friction=0.5, puck_mass=0.05, puck_damping=10.0,
        gravity=9.81,  # (m/s^2) only enters through the frictionloss mu * m * g
        puck_height=0.03,  # the puck is a cylinder; hand and puck touch at z = puck_height / 2
        table_z=0.0, wall_height=0.03, hand_mass=0.1,
        servo_omega=150.0, servo_force=20.0,  # hand servo natural frequency (rad/s), force limit (N)
        contact_tol=0.002, box_tol=0.001,  # validity (m): contact penetration, servo overshoot of the box
        success_threshold=0.05,
    ),
    "pickplace": dict(
        # The y-z pickup of multiworld's SawyerPickupEnvYZEasy-v0 (rlkit's Skew-Fit pickup experiment): the hand's
        # x fixed at 0, a 3-D action (dy, dz, grip), the cube on y and z slides, 50-step episodes, 75% of goals held.
        dt=0.04, sim_timestep=0.004, max_episode_steps=50,
        state_names=("hand_y", "hand_z", "grip", "cube_y", "cube_z"),
        goal_names=("hand_y", "hand_z", "cube_y", "cube_z"),
        goal_index=(0, 1, 3, 4), action_dim=3, object_index=(2, 3),  # the cube part of the goal
        hand_step=0.02,  # multiworld YZEasy: action_scale 0.02 m
        # The hand reference point is the centre of the finger pads. Box: YZEasy's y 0.55-0.65, z 0.05-0.13, but z
        # from 0.03, so the pads reach a cube lying on the table (pad bottom 5 mm above it).
        hand_low=(0.55, 0.03), hand_high=(0.65, 0.13),
        # Table x +-0.10 (the cube and hand stay at x = 0), y 0.45-0.75; inner wall faces keep the cube centre
        # cube_half inside. The walls one sees are wall_height high; a cube dropped while the hand moves can fly
        # over them, so they collide up to a lid at enclosure_height, in geom group 3, which the renderer skips.
        table_low=(-0.1, 0.45), table_high=(0.1, 0.75), wall_height=0.04, enclosure_height=0.4, table_z=0.0,
        cube_half=0.02,  # multiworld: the object rests at z = 0.02
        cube_mass=0.064,  # 0.04 m cube of density 1000 kg/m^3
        cube_friction=1.0,  # sliding friction coefficient of cube-table and cube-pad contacts
        # Opening = distance between the finger inner faces (the fingers move symmetrically along x); its
        # target = clip(grip + grip_step * a[2], grip_range), so a closed grasp squeezes only while
        # a[2] < 0 (force = servo stiffness * gap, <= grip_force, the finger force limit in N).
        grip_range=(0.0, 0.08), grip_step=0.02, grip_force=10.0,
        pad_half=(0.006, 0.015, 0.025),  # finger pad box half sizes (x: thickness, y, z)
        palm_half=(0.058, 0.018, 0.01),  # palm box, directly above the pads
        # Cube centre z - hand z when grasped: the cube is held 1 cm below the pad centre, so its
        # top stays 1.5 cm below the palm and a cube on the table is grasped at hand_low z.
        grasp_offset=-0.01,
        # A cube above its resting height is valid only if held: |cube - hand - (0, grasp_offset)| within
        # hold_tol per axis (y, z) and |grip - 2 cube_half| <= grip_hold_tol.
        hold_tol=(0.015, 0.015), grip_hold_tol=0.005,
        rest_tol=0.004,  # cube z <= table_z + cube_half + rest_tol counts as resting on the table
        contact_tol=0.002, box_tol=0.001,  # validity (m): soft-contact penetration, overshoot of box / range
        # Goals (YZEasy): cube y 0.55-0.65; held in the hand (z 0.05-0.12, the hand's box allowing) or on the table
        cube_goal_low=(0.55, 0.05), cube_goal_high=(0.65, 0.12), air_goal_fraction=0.75,
        # Side camera, 25 deg off the x axis so that the two pads stay apart: the x = 0 plane maps one to one,
        # ~2 px/cm (the cube 8-9 px); a lift and a slide move the cube along different image axes.
        cam_pos=(0.445, 0.39, 0.185), cam_target=(0.0, 0.60, 0.10), cam_fovy=40.0,
        gravity=9.81,  # magnitude, along -z
        # "not moved" is ~0.06 m on these goals: success within 0.02 m (R's sigma = 2x follows it)
        hand_mass=0.1, servo_omega=150.0, servo_force=20.0, success_threshold=0.02,
    ),
}

IMAGE_SIZE = 84
VALID_TOL = 1e-6  # every violation <= this counts as valid (float32 rounding of the state)


def cube_rest_z(scene):
    """Highest cube-centre z that still counts as resting on the table; above it the cube must be held."""
    return scene["table_z"] + scene["cube_half"] + scene["rest_tol"]


# Visual settings shared by the three scenes: no shadows and no multisampling (software GL draws
# many times faster without them); the off-screen buffer is exactly the 84x84 we render.
_VISUAL = """
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="84" offheight="84"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
  </visual>"""

# Saturated colours, one per moving part, against a plain light table.
_RED, _BLUE, _GREEN, _YELLOW = "0.9 0.1 0.1 1", "0.1 0.25 0.95 1", "0.1 0.8 0.15 1", "0.95 0.8 0.05 1"
_TABLE, _FLOOR, _WALL = "0.75 0.75 0.72 1", "0.45 0.45 0.48 1", "0.35 0.35 0.38 1"
_COLOURS = dict(red=_RED, blue=_BLUE, green=_GREEN, yellow=_YELLOW)
# The moving parts of each scene by colour: pirig.vae_check finds them in real and decoded frames
PARTS = {"reacher": dict(link1="red", link2="blue", tip="green"), "pusher": dict(puck="red", hand="blue"),
         "pickplace": dict(cube="red", palm="blue", left_pad="green", right_pad="yellow")}


def part_masks(env_name, images):
    """(N, 84, 84, 3) uint8 frames -> {part: (N, 84, 84) bool}, its saturated colour's pixels (the rest is grey)."""
    R, G, B = np.moveaxis(np.asarray(images).astype(np.int32), -1, 0)
    hue = dict(red=(R > 90) & (R > 1.6 * np.maximum(G, B)), green=(G > 90) & (G > 1.6 * np.maximum(R, B)),
               blue=(B > 90) & (B > 1.6 * np.maximum(R, G)), yellow=(np.minimum(R, G) > 120) & (B < 0.5 * G))
    return {part: hue[colour] for part, colour in PARTS[env_name].items()}


def _f(v):
    """MJCF number list from floats."""
    return " ".join(f"{x:.6g}" for x in np.atleast_1d(v))


def _look_at(pos, target):
    """MJCF camera xyaxes for a camera at pos looking at target with world z up."""
    fwd = np.subtract(target, pos) / np.linalg.norm(np.subtract(target, pos))
    right = np.cross(fwd, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    return _f(np.concatenate([right, np.cross(right, fwd)]))  # right, up


def _walls(s, name, half_z, attrs):
    """MJCF geoms of the four 1 cm thick walls around [table_low, table_high], each half_z high."""
    (x0, y0), (x1, y1), t = s["table_low"], s["table_high"], 0.01
    cx, cy, hx, hy = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 2, (y1 - y0) / 2
    boxes = [((x0 - t, cy, half_z), (t, hy + 2 * t, half_z)), ((x1 + t, cy, half_z), (t, hy + 2 * t, half_z)),
             ((cx, y0 - t, half_z), (hx, t, half_z)), ((cx, y1 + t, half_z), (hx, t, half_z))]
    return "\n".join(f'    <geom name="{name}{i}" type="box" pos="{_f(p)}" size="{_f(sz)}" {attrs}/>'
                     for i, (p, sz) in enumerate(boxes))


# Base class ---------------------------------------------------------------------------------------
class GoalEnv:
    """Gymnasium-style goal env on one MuJoCo scene, rendered by one mujoco.Renderer of the fixed camera "cam" (made on
    the first frame, freed by close()). Subclasses define the scene (`_xml`: MJCF, numbers from SCENE), the servo box
    (`_servo_limits`), validity, goals and, where qpos is not the state, the state <-> qpos maps."""

    name = None

    def __init__(self):
        self.scene = s = SCENE[self.name]
        self.action_dim, self.dt, self.max_episode_steps = s["action_dim"], s["dt"], s["max_episode_steps"]
        self.state_dim, self.goal_dim = len(s["state_names"]), len(s["goal_index"])
        self._goal_index, self.object_index = np.array(s["goal_index"]), np.array(s["object_index"])
        # goal[object_index]: the object's part of the goal, the rest the hand's (reacher: the tip, both)
        rest = np.setdiff1d(np.arange(self.goal_dim), self.object_index)
        self._hand_index = rest if len(rest) else self.object_index
        self._servo_box = self._servo_limits()  # (low, high, step) of the servo targets
        self.model = mujoco.MjModel.from_xml_string(self._xml(s))
        self.frame_skip = int(round(self.dt / self.model.opt.timestep))
        assert abs(self.frame_skip * self.model.opt.timestep - self.dt) < 1e-9
        self.data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)  # render(state) / render_goal never touch self.data
        self._camera, self._renderer = self.model.camera("cam").id, None
        self.rng, self._goal, self._t = np.random.default_rng(), None, 0
        self.set_state(self.nominal_state())
        self._tune_servos()

    # -- servos --------------------------------------------------------------------------------
    def _tune_servos(self):
        """Critically damped position servos: kp = m w^2, kv = 2 m w, m = the effective inertia at the nominal state:
        M_jj for a joint actuator (the other servos hold their joints), 1 / (g^T M^-1 g) for the gripper's tendon with
        moment arm g. With w * dt >= 6 a servo settles to ~2% of its step within one control step."""
        m, d, w = self.model, self.data, self.scene["servo_omega"]
        mujoco.mj_forward(m, d)
        M, G = np.zeros((m.nv, m.nv)), np.zeros((m.nu, m.nv))
        mujoco.mj_fullM(m, d, M)
        mujoco.mju_sparse2dense(G, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind)
        for i in range(m.nu):
            joint = m.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT
            j = m.jnt_dofadr[m.actuator_trnid[i, 0]] if joint else None  # the joint actuator's dof
            mass = M[j, j] if joint else 1.0 / (G[i] @ np.linalg.solve(M, G[i]))
            kp, kv = mass * w * w, 2.0 * mass * w
            m.actuator_gainprm[i, 0], m.actuator_biasprm[i, :3] = kp, (0.0, -kp, -kv)
        self.set_state(self.get_state())

    # -- rendering -----------------------------------------------------------------------------
    def render(self, state=None):
        """(84, 84, 3) uint8 image of the running episode, or of `state` (episode untouched)."""
        d = self.data if state is None else self._scratch
        if state is not None:
            self._write(d, self._vector(state, self.state_dim, "state"))
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, IMAGE_SIZE, IMAGE_SIZE)
            except Exception as e:  # no usable OpenGL: say how to get one
                raise RuntimeError(f"cannot create an off-screen OpenGL context for mujoco's renderer "
                                   f"(MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {e}. Use MUJOCO_GL=egl "
                                   f"(Debian packages libegl1 and libgl1-mesa-dri) or MUJOCO_GL=osmesa "
                                   f"(package libosmesa6); set it before importing mujoco.") from e
        self._renderer.update_scene(d, camera=self._camera)
        return self._renderer.render()

    def render_goal(self, goal):
        """Image of the scene set to `goal` (via goal_to_state); the running episode is unchanged."""
        return self.render(self.goal_to_state(goal))

    def render_empty(self):
        """The scene with every moving part hidden: the image a decoder that draws no object gives."""
        return self.render_without(self.nominal_state(), PARTS[self.name])

    def render_without(self, state, parts):
        """Image of `state` with the named moving parts (keys of PARTS) hidden: the geoms of their colours moved to
        group 3, which the renderer does not draw; the model is restored after."""
        rgba = np.array([_COLOURS[PARTS[self.name][p]].split() for p in parts], np.float32)  # (P, 4)
        group = self.model.geom_group.copy()
        self.model.geom_group[(np.abs(self.model.geom_rgba[:, None] - rgba).max(-1) < 1e-6).any(1)] = 3
        try:
            return self.render(state)
        finally:
            self.model.geom_group[:] = group

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def camera_matrix(self):
        """(3, 4) P with [u, v, w] = P [x, y, z, 1]; pixel (u/w, v/w) = (column, row) from the
        top-left image corner (pixel (r, c) has its centre at (c + 0.5, r + 0.5))."""
        d = self._scratch
        mujoco.mj_forward(self.model, d)
        c, R = d.cam_xpos[self._camera], d.cam_xmat[self._camera].reshape(3, 3)  # R columns = cam x, y, z
        f = 0.5 * IMAGE_SIZE / np.tan(np.deg2rad(self.model.cam_fovy[self._camera]) / 2)
        # camera coords (x right, y up, looking along -z) -> (column, row, depth)
        K = np.array([[f, 0.0, -IMAGE_SIZE / 2], [0.0, -f, -IMAGE_SIZE / 2], [0.0, 0.0, -1.0]])
        return K @ np.hstack([R.T, -(R.T @ c)[:, None]])  # (3, 3) @ (3, 4)

    # -- state ---------------------------------------------------------------------------------
    # The first action_dim state entries are the servo-driven coordinates (module docstring). By
    # default qpos is the state (pusher) or its first entries (reacher: the angles; the tip follows).
    def _coords(self, q):
        """qpos (or qvel) as state entries, float64 (the reacher's: its first two, the angles)."""
        return q

    def _write_qpos(self, d, state):
        d.qpos[:] = state[:self.model.nq]

    def _hold(self, d):
        """Servo targets that keep the configuration where it is."""
        d.ctrl[:] = self._coords(d.qpos)[:self.action_dim]

    def _vector(self, x, n, what, dtype=np.float64):
        """x as an (n,) array of dtype; a ValueError naming `what` for any other shape."""
        x = np.asarray(x, dtype=dtype)
        if x.shape != (n,):
            raise ValueError(f"{self.name}: {what} must have shape ({n},), got {x.shape}")
        return x

    def _write(self, d, state):
        """Set MjData d to `state` at rest, with servo targets holding it, and run mj_forward."""
        mujoco.mj_resetData(self.model, d)  # also clears the solver warm start: same state, same future
        self._write_qpos(d, state)
        self._hold(d)
        mujoco.mj_forward(self.model, d)

    def set_state(self, state):
        self._write(self.data, self._vector(state, self.state_dim, "state"))

    def get_state(self):
        return self._coords(self.data.qpos).astype(np.float32)

    def state_velocity(self):
        """d(state)/dt from the simulator's qvel, in the state layout."""
        return self._coords(self.data.qvel).astype(np.float32)

    # -- episode -------------------------------------------------------------------------------
    def reset(self, seed=None, goal=None, render=True, explore=False):
        """Nominal reset (multiworld's fixed one plus a little noise), or explore=True: collect's exploration start."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.set_state(_exploration_start(self, self.rng) if explore else self._initial_state(self.rng))
        goal = self.sample_goal(self.rng) if goal is None else goal
        self._goal, self._t = self._vector(goal, self.goal_dim, "goal", np.float32).copy(), 0
        return self._observe(render)

    def _advance(self, a):
        """One control step: servo targets = clip(coordinates + a * step, box), then frame_skip sim steps."""
        d, (lo, hi, step) = self.data, self._servo_box
        d.ctrl[:] = np.minimum(np.maximum(self._coords(d.qpos)[:self.action_dim] + a * step, lo), hi)
        mujoco.mj_step(self.model, d, nstep=self.frame_skip)
        mujoco.mj_kinematics(self.model, d)  # mj_step leaves poses one sub-step stale; images need these

    def step(self, action, render=True):
        """Gymnasium-style step; render=False leaves obs["image"] None (the state-based Oracle)."""
        if self._goal is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_dim,) or not np.isfinite(a).all():
            raise ValueError(f"{self.name}: action must be a finite array of shape ({self.action_dim},) "
                             f"in [-1, 1]; got shape {a.shape} with values {np.asarray(action).ravel()[:8]}")
        self._advance(np.minimum(np.maximum(a, -1.0), 1.0))  # out-of-range actions are clipped
        self._t += 1
        obs, info = self._observe(render)
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"]))
        truncated = self._t >= self.max_episode_steps  # a time limit, not a terminal state
        return obs, reward, False, truncated, info

    def _observe(self, render=True):
        """(obs, info) of the current state."""
        state = self.get_state()
        obs = {"image": self.render() if render else None, "state": state,
               "achieved_goal": state[self._goal_index], "desired_goal": self._goal.copy()}
        obj, hand = self._distances(obs["achieved_goal"], obs["desired_goal"])
        return obs, {"object_distance": float(obj), "hand_distance": float(hand),
                     "success": bool(obj < self.scene["success_threshold"])}

    def _distances(self, ag, dg):
        """(object distance, hand distance) of an achieved goal from a desired one."""
        d = ag - dg
        return _norm(d[self.object_index]), _norm(d[self._hand_index])

    def compute_reward(self, achieved_goal, desired_goal, info=None):
        """-||achieved_goal - desired_goal||_2 over the last axis (step reward and Oracle reward)."""
        d = np.asarray(achieved_goal) - np.asarray(desired_goal)
        # one goal (the step reward): a float, without np.linalg.norm's overhead
        return -_norm(d) if d.ndim == 1 else -np.linalg.norm(d, axis=-1)

    # -- validity and goals -------------------------------------------------------------------
    def violations(self, state):
        """{name: magnitude >= 0 (m or rad)}; floats for a (S,) state, (N,) arrays for (N, S)."""
        s = np.asarray(state, dtype=np.float64)
        if s.shape[-1] != self.state_dim or s.ndim not in (1, 2):
            raise ValueError(f"{self.name}: state must be (S,) or (N, S) with S = {self.state_dim}, got {s.shape}")
        v = self._violations(np.atleast_2d(s))
        return {k: float(x[0]) for k, x in v.items()} if s.ndim == 1 else v

    def is_valid(self, state):
        ok = np.all([np.asarray(x) <= VALID_TOL for x in self.violations(state).values()], axis=0)
        return bool(ok) if np.ndim(ok) == 0 else ok

    def nearest_valid(self, states):
        """(N, S) states -> valid states near them (the validity judge's projection): joints into their limits, the
        tip by FK; hand and puck on the table and apart; the cube on the table or held by closed pads (the nearer)."""
        return self._nearest_valid(np.atleast_2d(np.asarray(states, np.float64))).astype(np.float32)

    def goal_to_state(self, goal):
        """A full state whose goal part is `goal` (valid for a valid goal)."""
        return self._goal_to_state(self._vector(goal, self.goal_dim, "goal")).astype(np.float32)

    def _goal_to_state(self, goal):
        return goal.copy()  # the goal is the whole state (pusher)

    def sample_goal(self, rng):
        return self.goal_of(self.sample_goal_state(rng))

    def goal_of(self, state):
        return np.asarray(state, dtype=np.float32)[..., self._goal_index]

    def hand_object_distance(self, states):
        """(N, S) states -> (N,) distance (m) from the hand to where it would act on the object (pusher: the puck's
        centre; pickplace: the cube's grasp pose); NaN for the reacher, whose hand is its object."""
        return np.full(len(states), np.nan)

    def lifted(self, states):
        """(N, S) states -> (N,) bool: the object is more than 1 cm above its rest (pickplace; never elsewhere)."""
        return np.zeros(len(states), bool)


def _norm(v):
    """Euclidean norm of a small 1-D vector (np.linalg.norm is slow for 2-3 entries)."""
    return math.sqrt(float(v @ v))


def _box_excess(p, low, high, tol):
    """Euclidean distance from points p (N, D) to the box [low, high] beyond tol (0 if less)."""
    dist = np.linalg.norm(np.maximum(0.0, np.maximum(np.asarray(low) - p, p - np.asarray(high))), axis=-1)
    return np.maximum(0.0, dist - tol)


def _box_overlap(c1, h1, c2, h2, tol):
    """Penetration depth of axis-aligned boxes (centres c (N, 3), half sizes h), the smallest
    per-axis overlap, beyond tol (0 if less, or if they do not intersect)."""
    return np.maximum(0.0, np.min(np.asarray(h1) + np.asarray(h2) - np.abs(c1 - c2), axis=-1) - tol)


# Reacher: 2-link planar arm with joint limits; goal = fingertip xy. -------------------------------
class Reacher(GoalEnv):
    name = "reacher"

    def _xml(self, s):
        (l1, l2), ((lo1, hi1), (lo2, hi2)), (bx, by) = s["link_lengths"], s["joint_range"], s["base_xy"]
        z, r, rt, ts = s["arm_z"], s["link_radius"], s["fingertip_radius"], s["sim_timestep"]
        return f"""
<mujoco model="reacher">
  <compiler angle="radian"/>
  <option timestep="{ts}" integrator="implicitfast"/>{_VISUAL}
  <default><geom contype="0" conaffinity="0"/>
    <joint solreflimit="{2 * ts} 1" solimplimit="0.95 0.99 0.001"/></default>
  <worldbody>
    <light directional="true" pos="0 0 1" dir="0 0 -1" diffuse="0.35 0.35 0.35"/>
    <camera name="cam" pos="{bx} {by} 0.6" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="floor" type="plane" pos="{bx} {by} 0" size="0.5 0.5 0.5" rgba="{_TABLE}"/>
    <geom name="base" type="cylinder" pos="{bx} {by} {z / 2}" size="{1.6 * r} {z / 2}" rgba="0.2 0.2 0.2 1"/>
    <body name="link1" pos="{bx} {by} {z}">
      <joint name="shoulder" type="hinge" axis="0 0 1" range="{lo1} {hi1}" limited="true" armature="0.002"/>
      <geom type="capsule" fromto="0 0 0 {l1} 0 0" size="{r}" mass="0.05" rgba="{_RED}"/>
      <body name="link2" pos="{l1} 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" range="{lo2} {hi2}" limited="true" armature="0.002"/>
        <geom type="capsule" fromto="0 0 0 {l2} 0 0" size="{r}" mass="0.04" rgba="{_BLUE}"/>
        <geom name="fingertip" type="sphere" pos="{l2} 0 0" size="{rt}" mass="0.01" rgba="{_GREEN}"/>
        <site name="tip" pos="{l2} 0 0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="shoulder" joint="shoulder" kp="1" ctrlrange="{lo1} {hi1}"/>
    <position name="elbow" joint="elbow" kp="1" ctrlrange="{lo2} {hi2}"/>
  </actuator>
</mujoco>"""

    def fk(self, q):
        """Forward kinematics: q (N, 2) -> elbow (N, 2), tip (N, 2) world xy."""
        (l1, l2), base = self.scene["link_lengths"], np.asarray(self.scene["base_xy"])
        a1, a12 = q[:, 0], q[:, 0] + q[:, 1]
        elbow = base + l1 * np.stack([np.cos(a1), np.sin(a1)], -1)
        return elbow, elbow + l2 * np.stack([np.cos(a12), np.sin(a12)], -1)

    def ik(self, tip):
        """Both inverse-kinematics solutions (elbow +/-) for tip (N, 2): (2, N, 2) joint angles;
        an unreachable tip gets the angles of the nearest point of the full annulus."""
        (l1, l2), base = self.scene["link_lengths"], np.asarray(self.scene["base_xy"])
        p = tip - base
        c2 = np.clip((np.sum(p * p, -1) - l1 * l1 - l2 * l2) / (2 * l1 * l2), -1.0, 1.0)
        q2 = np.array([[1.0], [-1.0]]) * np.arccos(c2)  # (2, N): elbow +/-
        q1 = np.arctan2(p[:, 1], p[:, 0]) - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
        return np.stack([np.angle(np.exp(1j * q1)), q2], -1)  # (2, N, 2), q1 wrapped to (-pi, pi]

    def _state_from_q(self, q):
        q = np.atleast_2d(q)
        return np.concatenate([q, self.fk(q)[1]], -1).astype(np.float32)

    def nominal_state(self):
        return self._state_from_q(np.zeros(2))[0]

    def _initial_state(self, rng):
        return self._state_from_q(rng.uniform(-0.1, 0.1, 2))[0]  # Gymnasium Reacher: q ~ U(-0.1, 0.1)

    def _servo_limits(self):
        return (*np.array(self.scene["joint_range"]).T, self.scene["max_joint_step"])

    def _hold(self, d):
        d.ctrl[:] = np.clip(d.qpos[:2], *np.array(self.scene["joint_range"]).T)

    def get_state(self):
        return np.append(self.data.qpos[:2], self.data.site_xpos[0, :2]).astype(np.float32)  # site 0: tip

    def state_velocity(self):
        (l1, l2), (q1, q2), (w1, w2) = self.scene["link_lengths"], self.data.qpos[:2], self.data.qvel[:2]
        s1, c1, s12, c12 = np.sin(q1), np.cos(q1), np.sin(q1 + q2), np.cos(q1 + q2)
        tip_dot = (-l1 * s1 * w1 - l2 * s12 * (w1 + w2), l1 * c1 * w1 + l2 * c12 * (w1 + w2))
        return np.array([w1, w2, *tip_dot], dtype=np.float32)

    def _violations(self, s):
        ((lo1, hi1), (lo2, hi2)), tol = self.scene["joint_range"], self.scene["joint_tol"]
        tip, tip_tol = self.fk(s[:, :2])[1], self.scene["fingertip_tol"]
        # the tip must be where the joint angles put it (so an out-of-reach tip is invalid)
        return {"shoulder_range": np.maximum(0.0, np.maximum(lo1 - s[:, 0], s[:, 0] - hi1) - tol),
                "elbow_range": np.maximum(0.0, np.maximum(lo2 - s[:, 1], s[:, 1] - hi2) - tol),
                "tip_fk": np.maximum(0.0, np.linalg.norm(s[:, 2:4] - tip, axis=-1) - tip_tol)}

    def sample_state(self, rng):
        return self._state_from_q(rng.uniform(*np.array(self.scene["joint_range"]).T))[0]

    def _nearest_valid(self, s):
        return self._state_from_q(np.clip(s[:, :2], *np.array(self.scene["joint_range"]).T))

    def sample_goal_state(self, rng):
        """Tip uniform over the joint-limited reachable set (rejection from the disc of radius L1 + L2)."""
        reach, base = sum(self.scene["link_lengths"]), np.asarray(self.scene["base_xy"])
        while True:
            tip = base + rng.uniform(-reach, reach, 2)
            state = self._goal_to_state(tip)
            if np.linalg.norm(tip - base) <= reach and self.is_valid(state):
                return state

    def _goal_to_state(self, goal):
        """IK branch with the fewest violations; its FK tip equals the goal when reachable."""
        states = self._state_from_q(self.ik(goal[None])[:, 0])  # (2, 4): both branches
        cost = sum(self._violations(states.astype(np.float64)).values())
        return states[int(np.argmin(cost))]


# Pusher: position-controlled hand pushes a quasi-static puck; goal = hand xy + puck xy. -----------
class Pusher(GoalEnv):
    name = "pusher"

    def _xml(self, s):
        (tx0, ty0), (tx1, ty1) = s["table_low"], s["table_high"]
        cx, cy, hx, hy = (tx0 + tx1) / 2, (ty0 + ty1) / 2, (tx1 - tx0) / 2, (ty1 - ty0) / 2
        zc = s["puck_height"] / 2  # hand and puck collision spheres are centred at this height
        ball, mh, fr = f'type="sphere" pos="0 0 {zc}"', s["hand_mass"], s["servo_force"]
        rh, rp, m = s["hand_radius"], s["puck_radius"], s["puck_mass"]
        drag = f'damping="{s["puck_damping"]}" frictionloss="{s["puck_friction"] * m * s["gravity"]}"'
        walls = _walls(s, "wall", s["wall_height"] / 2, f'contype="2" rgba="{_WALL}"')
        # Contacts: puck (contype 1, conaffinity 3) touches the hand (1) and the walls (2); the hand
        # never touches the walls. condim 1 = frictionless hand-puck contact (the puck is pushed
        # along the line of centres); sliding friction on the table is the joints' frictionloss.
        return f"""
<mujoco model="pusher">
  <!-- Euler: the servo damping is explicit, so the contact solver and the integrator agree (with
       implicitfast's implicit servo damping a grasped cube slips ~1 mm per step) -->
  <option timestep="{s['sim_timestep']}" integrator="Euler"/>{_VISUAL}
  <default><geom contype="0" conaffinity="0" condim="1" solref="{2 * s['sim_timestep']} 1"/></default>
  <worldbody>
    <light directional="true" pos="0 0 1" dir="0 0 -1" diffuse="0.35 0.35 0.35"/>
    <camera name="cam" pos="{cx} {cy} {s['cam_height']}" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="floor" type="plane" pos="{cx} {cy} -0.001" size="1 1 1" rgba="{_FLOOR}"/>
    <geom name="table" type="box" pos="{cx} {cy} -0.0005" size="{hx} {hy} 0.0005" rgba="{_TABLE}"/>
{walls}
    <body name="hand">
      <joint name="hand_x" type="slide" axis="1 0 0"/><joint name="hand_y" type="slide" axis="0 1 0"/>
      <geom name="hand" {ball} size="{rh}" mass="{mh}" contype="1" group="3"/>
      <geom type="cylinder" pos="0 0 {2 * zc}" size="{rh} {2 * zc}" mass="0" rgba="{_BLUE}"/>
    </body>
    <body name="puck">
      <joint name="puck_x" type="slide" axis="1 0 0" {drag}/><joint name="puck_y" type="slide" axis="0 1 0" {drag}/>
      <geom name="puck" {ball} size="{rp}" mass="{m}" contype="1" conaffinity="3" group="3"/>
      <geom type="cylinder" pos="0 0 {zc}" size="{rp} {zc}" mass="0" rgba="{_RED}"/>
    </body>
  </worldbody>
  <actuator>
    <position name="hand_x" joint="hand_x" kp="1" forcerange="-{fr} {fr}"/>
    <position name="hand_y" joint="hand_y" kp="1" forcerange="-{fr} {fr}"/>
  </actuator>
</mujoco>"""

    def nominal_state(self):
        return np.array([0.0, 0.5, 0.0, 0.6], dtype=np.float32)  # hand at its box's edge, puck 0.1 m ahead

    def _initial_state(self, rng):
        state = self.nominal_state() + rng.uniform(-0.01, 0.01, 4)
        state[:2] = np.clip(state[:2], self.scene["hand_low"], self.scene["hand_high"])  # valid (is_valid): in its box
        return state.astype(np.float32)

    def _servo_limits(self):
        return np.array(self.scene["hand_low"]), np.array(self.scene["hand_high"]), self.scene["hand_step"]

    def _puck_box(self):
        s, r = self.scene, self.scene["puck_radius"]
        return np.asarray(s["table_low"]) + r, np.asarray(s["table_high"]) - r

    def _violations(self, s):
        sc, tol = self.scene, self.scene["contact_tol"]
        gap = np.linalg.norm(s[:, :2] - s[:, 2:4], axis=-1) - sc["hand_radius"] - sc["puck_radius"]
        return {"hand_box": _box_excess(s[:, :2], sc["hand_low"], sc["hand_high"], sc["box_tol"]),
                "puck_table": _box_excess(s[:, 2:4], *self._puck_box(), tol),
                "hand_puck_overlap": np.maximum(0.0, -gap - tol)}

    def _sample(self, rng, hand, puck, margin):
        s = self.scene
        while True:
            state = np.concatenate([rng.uniform(s[hand + "_low"], s[hand + "_high"]),
                                    rng.uniform(s[puck + "_low"], s[puck + "_high"])]).astype(np.float32)
            if np.linalg.norm(state[:2] - state[2:]) >= s["hand_radius"] + s["puck_radius"] + margin:
                return state

    def sample_state(self, rng):
        return self._sample(rng, "hand", "puck_start", 0.002)  # the exploration starts

    def sample_goal_state(self, rng):
        return self._sample(rng, "hand_goal", "puck_goal", 0.01)

    def hand_object_distance(self, states):
        s = np.asarray(states)
        return np.linalg.norm(s[:, :2] - s[:, 2:4], axis=-1)

    def _nearest_valid(self, s):
        sc, box = self.scene, self._puck_box()
        gap = sc["hand_radius"] + sc["puck_radius"] + sc["contact_tol"] / 2
        hand, puck = np.clip(s[:, :2], sc["hand_low"], sc["hand_high"]), np.clip(s[:, 2:4], *box)
        d = puck - hand
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        u = np.where(n > 1e-9, d / np.maximum(n, 1e-9), (0.0, 1.0))  # hand -> puck direction
        puck = np.where(n < gap, np.clip(hand + gap * u, *box), puck)  # push the puck out of the hand
        n = np.linalg.norm(puck - hand, axis=-1, keepdims=True)  # a wall stopped it: move the hand back
        hand = np.where(n < gap, np.clip(puck - gap * u, sc["hand_low"], sc["hand_high"]), hand)
        return np.concatenate([hand, puck], -1)


# PickPlace: hand y-z + two-finger gripper and one cube in the x = 0 plane; goal = hand yz + cube yz. ----------
class PickPlace(GoalEnv):
    name = "pickplace"

    def _xml(self, s):
        (tx0, ty0), (tx1, ty1) = s["table_low"], s["table_high"]
        cx, cy, t, eh = (tx0 + tx1) / 2, (ty0 + ty1) / 2, 0.01, s["enclosure_height"] / 2
        wx, wy = (tx1 - tx0) / 2 + 2 * t, (ty1 - ty0) / 2 + 2 * t  # half sizes of the table with its walls
        (px, py, pz), (mx, my, mz) = s["pad_half"], s["palm_half"]
        h, mu, gmax, g = s["cube_half"], s["cube_friction"], s["grip_range"][1], s["gravity"]
        fr, ff, ts = s["servo_force"], s["grip_force"], s["sim_timestep"]
        # Contacts: pads and palm (contype 1) touch the cube (conaffinity 3); table and walls
        # (contype 2) touch only the cube (the hand box keeps the pads 5 mm above the table).
        friction = f'condim="3" friction="{mu} 0.005 0.0001"'
        contact, fixed = f'contype="1" conaffinity="1" {friction}', f'contype="2" {friction}'
        pad, palm = f'size="{px} {py} {pz}" mass="0.02"', f'size="{mx} {my} {mz}" mass="{s["hand_mass"]}"'
        cube = f'mass="{s["cube_mass"]}" contype="1" conaffinity="3" {friction}'
        walls = "\n".join([
            _walls(s, "wall", s["wall_height"] / 2, f'rgba="{_WALL}"'),  # drawn, no contacts
            _walls(s, "enclosure", eh, f'{fixed} group="3"'),  # collide with the cube, not drawn
            f'    <geom name="lid" type="box" pos="{cx} {cy} {2 * eh + t}" size="{wx} {wy} {t}" {fixed} group="3"/>'])
        return f"""
<mujoco model="pickplace">
  <!-- Euler (see pusher); elliptic friction cone and impratio 10 as MuJoCo advises for grasping -->
  <option timestep="{ts}" integrator="Euler" gravity="0 0 -{g}" cone="elliptic" impratio="10"/>{_VISUAL}
  <default><geom contype="0" conaffinity="0" solref="{2 * ts} 1" solimp="0.95 0.99 0.001"/>
    <joint solreflimit="{2 * ts} 1" solimplimit="0.95 0.99 0.001"/></default>
  <worldbody>
    <light directional="true" pos="0 0 1" dir="0.5 0.2 -1" diffuse="0.35 0.35 0.35"/>
    <camera name="cam" pos="{_f(s["cam_pos"])}" xyaxes="{_look_at(s["cam_pos"], s["cam_target"])}" fovy="{s["cam_fovy"]}"/>
    <geom name="floor" type="plane" pos="0 {cy} -0.3" size="20 20 20" rgba="{_FLOOR}"/>
    <geom name="table" type="box" pos="{cx} {cy} -0.05" size="{wx} {wy} 0.05" {fixed} rgba="{_TABLE}"/>
{walls}
    <body name="hand" gravcomp="1">
      <joint name="hand_y" type="slide" axis="0 1 0"/><joint name="hand_z" type="slide" axis="0 0 1"/>
      <geom name="palm" type="box" pos="0 0 {pz + mz}" {palm} {contact} rgba="{_BLUE}"/>
      <geom type="cylinder" pos="0 0 {pz + 2 * mz + 0.025}" size="0.012 0.025" mass="0" rgba="{_BLUE}"/>
      <body name="finger_l" gravcomp="1">
        <joint name="finger_l" type="slide" axis="1 0 0" range="{-gmax / 2} 0" limited="true"/>
        <geom name="pad_l" type="box" pos="{-px} 0 0" {pad} {contact} rgba="{_GREEN}"/>
      </body>
      <body name="finger_r" gravcomp="1">
        <joint name="finger_r" type="slide" axis="1 0 0" range="0 {gmax / 2}" limited="true"/>
        <geom name="pad_r" type="box" pos="{px} 0 0" {pad} {contact} rgba="{_YELLOW}"/>
      </body>
    </body>
    <body name="cube">
      <joint name="cube_y" type="slide" axis="0 1 0"/><joint name="cube_z" type="slide" axis="0 0 1"/>
      <geom name="cube" type="box" size="{h} {h} {h}" {cube} rgba="{_RED}"/>
    </body>
  </worldbody>
  <contact><exclude body1="finger_l" body2="finger_r"/></contact>
  <equality><joint joint1="finger_l" joint2="finger_r" polycoef="0 -1 0 0 0" solref="{2 * ts} 1"/></equality>
  <tendon><fixed name="opening"><joint joint="finger_r" coef="1"/><joint joint="finger_l" coef="-1"/></fixed></tendon>
  <actuator>
    <position name="hand_y" joint="hand_y" kp="1" forcerange="-{fr} {fr}"/>
    <position name="hand_z" joint="hand_z" kp="1" forcerange="-{fr} {fr}"/>
    <position name="grip" tendon="opening" kp="1" forcerange="-{ff} {ff}"/>
  </actuator>
</mujoco>"""

    def nominal_state(self):
        s = self.scene  # multiworld YZEasy: hand reset (0, 0.6, 0.13) above the object at (0, 0.6, 0.02), open
        return np.float32([0.6, s["hand_high"][1], s["grip_range"][1], 0.6, s["table_z"] + s["cube_half"]])

    def _initial_state(self, rng):
        s, noise = self.scene, np.concatenate([rng.uniform(-0.01, 0.01, 2), [0.0], rng.uniform(-0.01, 0.01, 1), [0.0]])
        state = self.nominal_state() + noise
        state[:2] = np.clip(state[:2], s["hand_low"], s["hand_high"])  # the reset is valid (is_valid)
        return state.astype(np.float32)

    def _servo_limits(self):
        s = self.scene
        return (np.append(s["hand_low"], s["grip_range"][0]), np.append(s["hand_high"], s["grip_range"][1]),
                np.array([s["hand_step"]] * 2 + [s["grip_step"]]))

    # qpos = hand yz, finger_l, finger_r, cube yz; the fingers move symmetrically, so the
    # opening is finger_r - finger_l and the inner faces sit at -+grip/2.
    def _coords(self, q):
        return np.array([q[0], q[1], q[3] - q[2], q[4], q[5]])

    def _write_qpos(self, d, state):
        d.qpos[:] = np.concatenate([state[:2], [-state[2] / 2, state[2] / 2], state[3:]])

    def _parts(self, s):
        """World centres (N, 3) and half sizes of the pads and the palm for states s (N, 5); x is 0 but the pads'."""
        sc = self.scene
        (px, _, pz), (_, _, mz) = sc["pad_half"], sc["palm_half"]
        hand = np.concatenate([np.zeros((len(s), 1)), s[:, :2]], -1)
        off = np.zeros((len(s), 3))
        off[:, 0] = s[:, 2] / 2 + px
        return {"pad_l": (hand - off, sc["pad_half"]), "pad_r": (hand + off, sc["pad_half"]),
                "palm": (hand + np.array([0.0, 0.0, pz + mz]), sc["palm_half"])}

    def _violations(self, s):
        sc, tol = self.scene, self.scene["contact_tol"]
        h, hand, grip, cube = sc["cube_half"], s[:, :2], s[:, 2], s[:, 3:5]
        # grip_range allows contact_tol: a cube can press the pads against their (soft) joint limits
        v = {"hand_box": _box_excess(hand, sc["hand_low"], sc["hand_high"], sc["box_tol"]),
             "grip_range": _box_excess(grip[:, None], *np.array(sc["grip_range"])[:, None], tol),
             "cube_off_table": _box_excess(cube[:, :1], sc["table_low"][1] + h, sc["table_high"][1] - h, tol),
             "cube_below_table": np.maximum(0.0, sc["table_z"] + h - cube[:, 1] - tol)}
        cube3 = np.concatenate([np.zeros((len(s), 1)), cube], -1)
        for part, (c, half) in self._parts(s).items():
            v[f"{part}_cube_overlap"] = _box_overlap(c, half, cube3, (h, h, h), tol)
        # Above its resting height the cube must be held: centred between closed pads.
        rel = cube - hand - np.array([0.0, sc["grasp_offset"]])
        hold_err = np.sqrt(np.sum(np.maximum(0.0, np.abs(rel) - sc["hold_tol"]) ** 2, -1)
                           + np.maximum(0.0, np.abs(grip - 2 * h) - sc["grip_hold_tol"]) ** 2)
        lifted = cube[:, 1] - cube_rest_z(sc)
        v["cube_unsupported"] = np.where(lifted > 0, np.minimum(np.maximum(lifted, 0.0), hold_err), 0.0)
        return v

    def _held(self, rng):
        """A state with the cube held in the closed gripper at a random pose of the goals' range."""
        s = self.scene
        cube = rng.uniform(s["cube_goal_low"], s["cube_goal_high"])
        return np.concatenate([cube - np.array([0.0, s["grasp_offset"]]), [2 * s["cube_half"]], cube]).astype(np.float32)

    def _on_table(self, rng, cube_low, cube_high, grip=None):
        s = self.scene
        while True:
            cube = np.array([rng.uniform(cube_low, cube_high), s["table_z"] + s["cube_half"]])
            g = rng.uniform(*s["grip_range"]) if grip is None else grip
            state = np.concatenate([rng.uniform(s["hand_low"], s["hand_high"]), [g], cube]).astype(np.float32)
            if self.is_valid(state):
                return state

    def sample_state(self, rng):
        lo, hi = self.scene["hand_low"][0] - 0.03, self.scene["hand_high"][0] + 0.03
        return self._held(rng) if rng.random() < 0.3 else self._on_table(rng, lo, hi)

    def sample_goal_state(self, rng):
        s = self.scene
        if rng.random() < s["air_goal_fraction"]:
            return self._held(rng)
        return self._on_table(rng, s["cube_goal_low"][0], s["cube_goal_high"][0], grip=s["grip_range"][1])

    def _nearest_valid(self, s):
        sc, h = self.scene, self.scene["cube_half"]
        hand, grip = np.clip(s[:, :2], sc["hand_low"], sc["hand_high"]), np.clip(s[:, 2:3], *sc["grip_range"])
        cube_y = np.clip(s[:, 3:4], sc["table_low"][1] + h, sc["table_high"][1] - h)
        resting = np.concatenate([hand, grip, cube_y, np.full_like(grip, sc["table_z"] + h)], -1)
        held = np.concatenate([hand, np.full_like(grip, 2 * h), hand + (0.0, sc["grasp_offset"])], -1)
        near_held = np.sum((held - s) ** 2, -1) < np.sum((resting - s) ** 2, -1)
        out = np.where(near_held[:, None], held, resting)
        # A resting cube under the pads: lift the open hand above it (straight up)
        blocked, clear = ~self.is_valid(out) & ~near_held, sc["table_z"] + 2 * h + sc["pad_half"][2] + 0.005
        out[blocked, 1], out[blocked, 2] = np.maximum(out[blocked, 1], clear), sc["grip_range"][1]
        return out

    def hand_object_distance(self, states):
        s = np.asarray(states)
        return np.linalg.norm(s[:, :2] - s[:, 3:5] + np.array([0.0, self.scene["grasp_offset"]]), axis=-1)

    def lifted(self, states):
        return np.asarray(states)[:, 4] > cube_rest_z(self.scene) + 0.01

    def _goal_to_state(self, goal):
        s = self.scene
        grip = 2 * s["cube_half"] if goal[3] > cube_rest_z(s) else s["grip_range"][1]  # lifted: held
        return np.concatenate([goal[:2], [grip], goal[2:]])


_CLASSES = {"reacher": Reacher, "pusher": Pusher, "pickplace": PickPlace}


def make(name):
    """A new environment by name (one of ENVS)."""
    if name not in _CLASSES:
        raise ValueError(f"unknown environment {name!r}; valid names: {', '.join(ENVS)}")
    return _CLASSES[name]()


# Exploration data (consecutive transitions) for the VAEs and the physics losses -----------------
def _exploration_start(env, rng):
    """A random valid state; half of the time the hand is next to the object, so that random actions push or grasp."""
    state, s = env.sample_state(rng), env.scene
    if env.name == "pusher" and rng.random() < 0.5:
        ang, gap = rng.uniform(0, 2 * np.pi), s["hand_radius"] + s["puck_radius"] + rng.uniform(0.003, 0.03)
        hand = np.clip(state[2:4] + gap * np.array([np.cos(ang), np.sin(ang)]), s["hand_low"], s["hand_high"])
        near = np.concatenate([hand, state[2:4]]).astype(np.float32)
        state = near if env.is_valid(near) else state
    elif env.name == "pickplace" and rng.random() < 0.5 and env.is_valid(state):
        cube = state[3:5]
        if cube[1] <= cube_rest_z(s):  # open hand just above the cube
            jitter = np.array([rng.normal(0, 0.01), rng.uniform(0, 0.06)])
            hand = cube - np.array([0.0, s["grasp_offset"]]) + jitter
            near = np.concatenate([np.clip(hand, s["hand_low"], s["hand_high"]), [s["grip_range"][1]], cube])
            state = near.astype(np.float32) if env.is_valid(near) else state
    return state


def collect(env, n, rng, expert, reset_every=100, log=print):
    """n consecutive transitions of exploration, resetting to a random valid state (`sample_state`, hand sometimes next
    to the object) every reset_every steps. Half of the segments act at random (sticky uniform actions), half follow the
    scripted `expert(state, goal_state) -> action` (physics.TaskModel.act) toward random goals with Gaussian noise
    (pickplace: with random gripper flips, which drop a carried cube). It drives env's own simulator, so call
    env.reset() before running episodes afterwards. Returns numpy arrays: image, next_image (n, 84, 84, 3) uint8; state,
    next_state, velocity, next_velocity (n, S) and action (n, A) float32; episode_start (n,) bool."""
    S, A, H = env.state_dim, env.action_dim, IMAGE_SIZE
    spec = {"image": ((H, H, 3), np.uint8), "state": ((S,), np.float32), "velocity": ((S,), np.float32)}
    data = {p + k: np.empty((n, *shape), dt) for k, (shape, dt) in spec.items() for p in ("", "next_")}
    data.update(action=np.empty((n, A), np.float32), episode_start=np.arange(n) % reset_every == 0)
    t0 = last_log = time.time()
    for i in range(n):
        if i % reset_every == 0:  # a new segment
            env.set_state(_exploration_start(env, rng))
            scripted, goal, sticky, flip = rng.random() < 0.5, env.sample_goal(rng), rng.uniform(-1, 1, A), 0
            goal_state, now = env.goal_to_state(goal), (env.render(), env.get_state(), env.state_velocity())
        if not scripted:
            a = sticky = rng.uniform(-1, 1, A) if rng.random() < 0.3 else sticky  # sticky: kept ~3 steps on average
        else:
            if rng.random() < 0.02 or env._distances(env.goal_of(now[1]), goal)[0] < 0.02:  # reached: next
                goal = env.sample_goal(rng)
                goal_state = env.goal_to_state(goal)
            a = expert(now[1], goal_state) + rng.normal(0, 0.3, A)
            if env.name == "pickplace":
                if flip == 0 and rng.random() < 0.04:
                    flip = int(rng.integers(2, 8))  # open (or close) for a few steps
                if flip > 0:
                    flip -= 1
                    a[2] = -np.sign(a[2]) if a[2] != 0 else 1.0  # the grip
            a = np.clip(a, -1, 1)
        env._advance(a)
        nxt = (env.render(), env.get_state(), env.state_velocity())
        for k, x, x_next in zip(spec, now, nxt):
            data[k][i], data["next_" + k][i] = x, x_next
        data["action"][i], now = a, nxt  # obs = next_obs
        if log is not None and time.time() - last_log > 5.0:
            last_log = time.time()
            log(f"collect {env.name}: {i + 1}/{n} transitions, {(i + 1) / (last_log - t0):.0f}/s")
    if log is not None:
        log(f"collect {env.name}: {n} transitions in {time.time() - t0:.1f} s")
    return data


# CLI ----------------------------------------------------------------------------------------------
def main(argv=None):
    args = sys.argv[1:] if argv is None else argv
    if args != ["--bench"]:
        print("usage: python envs.py --bench (steps/s with 84x84 rendering)")
        return 1
    for name in ENVS:
        env = make(name)
        env.reset(seed=0)  # creates the renderer outside the timing
        t0 = time.perf_counter()
        for a in np.random.default_rng(0).uniform(-1, 1, (1000, env.action_dim)):
            if env.step(a)[3]:
                env.reset()
        print(f"{name}: {1000 / (time.perf_counter() - t0):.0f} steps/s with 84x84 rendering")
    return 0


if __name__ == "__main__":
    sys.exit(main())
