"""The test suite of the PI-RIG reference implementation: python -m pytest -q

One section per module. Every test compares against an independent reference (a closed form,
torch.distributions, a finer integration, the simulator's ground truth, hand-computed numbers)
and fails if what it tests breaks. No GPU and no network are needed.
"""
import collections
import csv
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import PIL.Image
import pytest
import torch

import agent
import envs
import mujoco
import physics
import pirig
import run_all
import vae

torch.set_num_threads(1)  # the CI machine has 2 cores; tests are measured on one


# The pipeline's beta-VAEs train >= 300 steps for their KL warm-up (Config.kl_warmup); the tests' tiny fits 20
SHORT_WARM_UP = (10, 10)


# ==============================================================================================
# envs: Tests of envs.py: frames, seeding, rewards, bad input, validity, camera, solvability.
# ==============================================================================================

# (channel, rgb predicate) for the saturated part colours of envs.py
COLOURS = {
    "red": lambda im: (im[..., 0] > 90) & (im[..., 0] > 1.6 * np.maximum(im[..., 1], im[..., 2])),
    "green": lambda im: (im[..., 1] > 90) & (im[..., 1] > 1.6 * np.maximum(im[..., 0], im[..., 2])),
    "blue": lambda im: (im[..., 2] > 90) & (im[..., 2] > 1.6 * np.maximum(im[..., 0], im[..., 1])),
    "yellow": lambda im: (np.minimum(im[..., 0], im[..., 1]) > 120) & (im[..., 2] < 0.5 * im[..., 1]),
}
PARTS = {"reacher": ("red", "blue", "green"), "pusher": ("red", "blue"),
         "pickplace": ("red", "blue", "green", "yellow")}


@pytest.fixture(scope="module")
def all_envs():
    made = {name: envs.make(name) for name in envs.ENVS}
    yield made
    for env in made.values():
        env.close()


def _mask(image, colour):
    return COLOURS[colour](image.astype(np.int32))


# The key points the physics layer must draw, as MuJoCo poses them: (kind, name) of a body, geom or site
SIM_KEYPOINTS = {"reacher": dict(base=("body", "link1"), elbow=("body", "link2"), tip=("site", "tip")),
                 "pusher": dict(hand=("geom", "hand"), puck=("geom", "puck")),
                 "pickplace": dict(hand=("body", "hand"), cube=("geom", "cube"), pad_l=("geom", "pad_l"),
                                   pad_r=("geom", "pad_r"))}


def sim_keypoints(env, states):
    """{part: world xyz} read off the simulator set to each state: (3,) for a (S,) state, (N, 3) for (N, S)."""
    out = {k: [] for k in SIM_KEYPOINTS[env.name]}
    for s in np.atleast_2d(states):
        env.set_state(s)
        for k, (kind, name) in SIM_KEYPOINTS[env.name].items():
            out[k].append(getattr(env.data, kind)(name).xpos.copy())
    return {k: np.array(v) if np.ndim(states) == 2 else v[0] for k, v in out.items()}


@pytest.mark.parametrize("name", envs.ENVS)
def test_frame_shape_dtype_and_parts_visible(all_envs, name):
    env = all_envs[name]
    obs, _ = env.reset(seed=0)
    img = obs["image"]
    assert img.shape == (84, 84, 3) and img.dtype == np.uint8
    assert img.std() > 10  # not blank
    for colour in PARTS[name]:  # every moving part shows up in its colour
        assert _mask(img, colour).sum() >= 4, f"{name}: no {colour} part visible"
    assert obs["state"].shape == (env.state_dim,) and obs["state"].dtype == np.float32
    assert obs["achieved_goal"].shape == obs["desired_goal"].shape == (env.goal_dim,)


@pytest.mark.parametrize("name", envs.ENVS)
def test_seeding_is_reproducible_and_render_goal_does_not_disturb(all_envs, name):
    env = all_envs[name]
    actions = np.random.default_rng(1).uniform(-1, 1, (15, env.action_dim))
    runs = []
    for disturb in (False, True):
        obs, _ = env.reset(seed=7)
        states, images = [obs["state"]], [obs["image"]]
        for a in actions:
            if disturb:  # goal images in between must not change the episode
                env.render_goal(env.sample_goal(np.random.default_rng(3)))
                env.render(env.sample_state(np.random.default_rng(4)))
            obs = env.step(a)[0]
            states.append(obs["state"])
            images.append(obs["image"])
        runs.append((np.array(states), np.array(images), obs["desired_goal"]))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert np.array_equal(runs[0][2], runs[1][2])
    assert not np.array_equal(env.reset(seed=8)[0]["state"], runs[0][0][0])


@pytest.mark.parametrize("name", envs.ENVS)
def test_exploration_starts_are_valid_seeded_and_spread(all_envs, name):
    """reset(explore=True): valid, reproducible per seed, spread over the workspace (the nominal
    reset stays within its noise of one state), and on pusher / pick-and-place often with the
    hand next to the object."""
    env = all_envs[name]
    nominal = np.stack([env.reset(seed=k, render=False)[0]["state"] for k in range(40)])
    starts = np.stack([env.reset(seed=k, render=False, explore=True)[0]["state"] for k in range(40)])
    assert np.array_equal(starts[3], env.reset(seed=3, render=False, explore=True)[0]["state"])
    assert env.is_valid(starts).all()
    assert starts.std(0).sum() > 5 * nominal.std(0).sum()
    if name != "reacher":
        k = env.goal_dim // 2  # hand = state[:k], object = goal[object_index] = state[-k:]
        gap = np.linalg.norm(starts[:, :k] - starts[:, -k:], axis=1)
        assert (gap < 0.08).mean() > 0.2


@pytest.mark.parametrize("name", envs.ENVS)
def test_compute_reward_equals_step_reward_and_relabelled(all_envs, name):
    env = all_envs[name]
    actions = np.random.default_rng(0).uniform(-1, 1, (6, env.action_dim))
    obs, _ = env.reset(seed=2)
    achieved, rewards = [], []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        assert reward == env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
        assert np.isclose(reward, -np.sqrt(np.sum((obs["achieved_goal"] - obs["desired_goal"]) ** 2)))
        assert terminated is False
        achieved.append(obs["achieved_goal"])
    achieved = np.array(achieved)  # (T, G)
    # Relabelled goals (HER): the vectorised reward equals what the env pays with that goal.
    for g in [env.sample_goal(np.random.default_rng(k)) for k in range(3)]:
        env.reset(seed=2, goal=g)
        rewards = np.array([env.step(a)[1] for a in actions])
        assert np.allclose(env.compute_reward(achieved, g[None]), rewards, rtol=0, atol=1e-6)
    goals = np.stack([env.sample_goal(np.random.default_rng(k)) for k in range(6)]).reshape(2, 3, -1)
    assert env.compute_reward(achieved.reshape(2, 3, -1), goals).shape == (2, 3)


@pytest.mark.parametrize("name", envs.ENVS)
def test_bad_actions_raise_value_error(all_envs, name):
    env = all_envs[name]
    env.reset(seed=0)
    A = env.action_dim
    for bad in (np.zeros(A + 1), np.zeros((1, A)), 0.5, np.full(A, np.nan), np.r_[np.inf, np.zeros(A - 1)]):
        with pytest.raises(ValueError, match=rf"\({A},\)"):
            env.step(bad)
    env.step(np.full(A, 3.0))  # out of range is clipped, not an error


def test_unknown_env_name_lists_valid_names():
    with pytest.raises(ValueError) as err:
        envs.make("cartpole")
    assert "cartpole" in str(err.value) and all(n in str(err.value) for n in envs.ENVS)


def test_no_usable_gl_names_mujoco_gl_and_the_packages(monkeypatch):
    def no_gl(*args):
        raise RuntimeError("no display")

    monkeypatch.setattr(mujoco, "Renderer", no_gl)  # stands in for a machine without OpenGL
    env = envs.make("reacher")
    with pytest.raises(RuntimeError) as err:
        env.reset(seed=0)
    message = str(err.value)
    assert "MUJOCO_GL" in message and "libosmesa6" in message and "libegl1" in message
    assert env.reset(seed=0, render=False)[0]["image"] is None  # the state-only path needs no GL


@pytest.mark.parametrize("name", envs.ENVS)
def test_every_sampled_goal_is_valid(all_envs, name):
    env = all_envs[name]
    rng = np.random.default_rng(5)
    goals = np.stack([env.sample_goal(rng) for _ in range(300)])
    states = np.stack([env.goal_to_state(g) for g in goals])
    assert np.all(env.is_valid(states))
    assert np.allclose(states[:, env._goal_index], goals, atol=1e-6)  # goal_to_state keeps the goal
    if name == "pickplace":  # three goals in four hold the cube in the air (multiworld's YZEasy)
        air = goals[:, 3] > env.scene["cube_half"] + 0.01
        assert 0.68 < air.mean() < 0.82
        assert np.all(goals[air, 3] >= env.scene["cube_goal_low"][1])


def test_is_valid_rejects_hand_made_invalid_states(all_envs):
    reacher, pusher, pick = all_envs["reacher"], all_envs["pusher"], all_envs["pickplace"]
    # reacher: beyond a joint limit (tip consistent with the angles), fingertip out of reach
    (lo1, hi1), (lo2, hi2) = reacher.scene["joint_range"]
    ok = reacher._state_from_q(np.array([0.3, -1.0]))[0]
    beyond = reacher._state_from_q(np.array([hi1 + 0.2, 0.5]))[0]
    beyond2 = reacher._state_from_q(np.array([0.0, lo2 - 0.1]))[0]
    out_of_reach = ok.copy()
    out_of_reach[2:] = [0.3, 0.05]
    assert reacher.is_valid(ok)
    assert not reacher.is_valid(beyond) and reacher.violations(beyond)["shoulder_range"] > 0.19
    assert not reacher.is_valid(beyond2) and reacher.violations(beyond2)["elbow_range"] > 0.09
    assert not reacher.is_valid(out_of_reach) and reacher.violations(out_of_reach)["tip_fk"] > 0
    # pusher: puck inside the hand, puck beyond the walls
    r = pusher.scene["hand_radius"] + pusher.scene["puck_radius"]
    touching = np.array([0.0, 0.6 - r - 0.001, 0.0, 0.6], np.float32)
    inside = np.array([0.0, 0.6 - r / 2, 0.0, 0.6], np.float32)
    off_table = np.array([0.0, 0.5, pusher.scene["table_high"][0] + 0.01, 0.6], np.float32)
    assert pusher.is_valid(touching)
    assert not pusher.is_valid(inside) and pusher.violations(inside)["hand_puck_overlap"] > r / 2 - 0.003
    assert not pusher.is_valid(off_table)
    # pickplace: cube floating away from the gripper, in an open gripper, below the table,
    # a pad inside a cube lying on the table
    s = pick.scene
    h, off, gmax = s["cube_half"], s["grasp_offset"], s["grip_range"][1]
    held = np.array([0.6, 0.1, 2 * h, 0.6, 0.1 + off], np.float32)  # (hand y, z, grip, cube y, z)
    resting = np.array([0.6, 0.12, gmax, 0.6, h], np.float32)
    floating = np.array([0.55, 0.13, gmax, 0.7, 0.12], np.float32)
    open_grip = held.copy()
    open_grip[2] = gmax
    below = resting.copy()
    below[4] = h - 0.01
    pad_in_cube = np.array([0.6, 0.03, 0.02, 0.6, h], np.float32)  # the pads closed inside a resting cube
    assert pick.is_valid(held) and pick.is_valid(resting)
    assert not pick.is_valid(floating) and pick.violations(floating)["cube_unsupported"] > 0.05
    assert not pick.is_valid(open_grip)
    assert not pick.is_valid(below) and pick.violations(below)["cube_below_table"] > 0.005
    assert not pick.is_valid(pad_in_cube)
    # batches give the same answers as single states
    batch = np.stack([held, resting, floating, open_grip, below, pad_in_cube])
    assert list(pick.is_valid(batch)) == [True, True, False, False, False, False]
    v = pick.violations(batch)
    assert all(x.shape == (6,) and np.all(x >= 0) for x in v.values())


@pytest.mark.parametrize("name", envs.ENVS)
def test_nearest_valid_projects_onto_valid_states_and_keeps_valid_ones(all_envs, name):
    env = all_envs[name]
    rng = np.random.default_rng(3)
    valid = np.stack([env.sample_state(rng) for _ in range(200)])
    assert np.abs(env.nearest_valid(valid) - valid).max() < 1e-5
    noisy = valid + rng.normal(0, 0.05, valid.shape).astype(np.float32)
    assert not env.is_valid(noisy).all()
    assert env.is_valid(env.nearest_valid(noisy)).mean() >= 0.99


@pytest.mark.parametrize("name", envs.ENVS)
def test_render_empty_hides_every_moving_part_and_nothing_else(all_envs, name):
    env = all_envs[name]
    empty, frame = env.render_empty(), env.render(env.nominal_state())
    for colour in PARTS[name]:
        assert _mask(empty, colour).sum() == 0 and _mask(frame, colour).sum() > 0
    assert np.mean(np.all(empty == frame, -1)) > 0.8  # the table, walls and floor are unchanged
    assert np.array_equal(env.render(env.nominal_state()), frame)  # the scene is restored
    for part, colour in envs.PARTS[name].items():  # one part hidden: its colour is gone, the others stay
        without = env.render_without(env.nominal_state(), [part])
        assert _mask(without, colour).sum() == 0
        assert all(_mask(without, c).sum() > 0 for c in PARTS[name] if c != colour)


def test_pickplace_enclosure_keeps_a_thrown_cube_on_the_table_and_is_not_drawn():
    env = envs.make("pickplace")
    s = env.scene
    y0, y1 = s["table_low"][1], s["table_high"][1]
    # a cube let go at the top of the hand box, flying at 2 m/s toward a wall and up: it would
    # clear the 4 cm wall (and then fall forever) without the invisible enclosure
    state = np.array([0.55, 0.13, s["grip_range"][1], 0.7, 0.2], np.float32)
    h = s["cube_half"] + s["contact_tol"]
    for v in [(2.0, 1.0), (-2.0, 2.0), (0.0, 4.0)]:
        env.reset(seed=0)
        env.set_state(state)
        env.data.qvel[4:6] = v
        cubes = np.array([env.step(np.zeros(3), render=False)[0]["state"][3:5] for _ in range(50)])
        assert np.all(cubes[:, 0] >= y0 + h - 0.01) and np.all(cubes[:, 0] <= y1 - h + 0.01)
        assert np.all(cubes[:, 1] < s["enclosure_height"]) and cubes[-1, 1] == pytest.approx(s["cube_half"], abs=0.005)
    # the enclosure is in geom group 3, which the renderer leaves out: moving it away changes no pixel
    ids = [i for i in range(env.model.ngeom) if (env.model.geom(i).name or "").startswith(("enclosure", "lid"))]
    assert len(ids) == 5 and all(env.model.geom_group[i] == 3 for i in ids)
    shown = env.render(state)
    env.model.geom_pos[ids] += 100.0
    assert np.array_equal(env.render(state), shown)
    env.model.geom_pos[ids] -= 100.0
    env.model.geom_group[ids] = 0  # drawn, the lid would hide the scene: the comparison can fail
    assert not np.array_equal(env.render(state), shown)
    env.close()


@pytest.mark.parametrize("name,part,colour", [("reacher", "tip", "green"), ("pusher", "puck", "red"),
                                              ("pickplace", "cube", "red")])
def test_camera_matrix_projects_to_rendered_centroid(all_envs, name, part, colour):
    env = all_envs[name]
    P = env.camera_matrix()
    assert P.shape == (3, 4)
    rng = np.random.default_rng(11)
    for _ in range(8):
        state = env.sample_state(rng)
        if name == "pickplace":  # cube on the table somewhere, hand out of the way above it
            cube = np.array([rng.uniform(0.48, 0.72), env.scene["cube_half"]])
            state = np.array([0.65 if cube[0] < 0.6 else 0.55, 0.13, 0.08, *cube], np.float32)
            assert env.is_valid(state)
        rows, cols = np.nonzero(_mask(env.render(state), colour))
        assert len(rows) >= 4
        centroid = np.array([cols.mean() + 0.5, rows.mean() + 0.5])  # pixel centres, (u, v)
        uvw = P @ np.append(sim_keypoints(env, state)[part], 1.0)
        assert np.linalg.norm(uvw[:2] / uvw[2] - centroid) < 2.0


@pytest.mark.parametrize("name", envs.ENVS)
def test_scripted_controller_solves_task(all_envs, name):
    """The physics model's controller (R's rollout policy and the exploration expert) solves the
    task in the simulator itself, from the env's nominal resets."""
    env, expert = all_envs[name], physics.PHYSICS[name].act
    n, lifted = 10, 0
    successes = 0
    for k in range(n):
        obs, info = env.reset(seed=100 + k)
        goal_state = env.goal_to_state(obs["desired_goal"])
        for _ in range(env.max_episode_steps):
            obs, _, _, truncated, info = env.step(expert(obs["state"], goal_state))
        assert truncated
        successes += info["success"]
        if name == "pickplace" and obs["desired_goal"][3] > 0.05 and info["success"]:
            lifted += obs["state"][4] > 0.04  # the cube really is up in the air
    assert successes >= 0.9 * n
    if name == "pickplace":
        assert lifted >= 3


@pytest.mark.parametrize("name", envs.ENVS)
def test_object_index_selects_what_the_object_distance_measures(all_envs, name):
    """goal[object_index] names the object (fingertip / puck / cube) and is the part
    info["object_distance"] measures (the Oracle's goal); the hand distance is the rest."""
    env = all_envs[name]
    obj = {"reacher": "tip", "pusher": "puck", "pickplace": "cube"}[name]
    names = envs.SCENE[name]["goal_names"]
    assert [n for n in names if n.startswith(obj)] == [names[i] for i in env.object_index]
    obs, _ = env.reset(seed=3)
    for a in np.random.default_rng(1).uniform(-1, 1, (5, env.action_dim)):
        obs, _, _, _, info = env.step(a, render=False)
        k = env.object_index
        assert np.isclose(info["object_distance"], np.linalg.norm(obs["achieved_goal"][k] - obs["desired_goal"][k]))
        h = [i for i, n in enumerate(names) if not n.startswith(obj)] or list(k)
        assert np.isclose(info["hand_distance"], np.linalg.norm(obs["achieved_goal"][h] - obs["desired_goal"][h]))


def test_oracle_is_given_the_whole_goal():
    env, rng = envs.make("pusher"), np.random.default_rng(0)
    whole = pirig.OracleGoals(env, None, pirig.Config(), rng, None)  # hand + puck
    assert (whole.obs_dim, whole.goal_dim) == (4, 4)
    obs, _ = env.reset(seed=0)
    ag, g = obs["achieved_goal"], obs["desired_goal"]
    np.testing.assert_allclose(whole.episode_goal(0, obs), g)
    np.testing.assert_allclose(whole.reward(ag, g), -np.linalg.norm(ag - g), rtol=1e-6)
    assert whole.env_goals(5, rng).shape == (5, 4)
    env.close()


# ==============================================================================================
# physics: Tests of physics.py.
# ==============================================================================================

# Transitions per env for the one-step tests (pickplace needs enough falls, lifts and pushes).
N_TRANSITIONS = {"reacher": 600, "pusher": 1000, "pickplace": 1500}
_DATA = {}


def transitions(name):
    """Simulator transitions of random exploration (envs.collect), cached per env."""
    if name not in _DATA:
        env = envs.make(name)
        _DATA[name] = envs.collect(env, N_TRANSITIONS[name], np.random.default_rng(0), physics.PHYSICS[name].act, log=None)
        env.close()
    return _DATA[name]


def one_step(name):
    """(state, next_state, model prediction) as float32 tensors (B, state_dim)."""
    d = transitions(name)
    m = physics.PHYSICS[name]
    s, s2 = torch.tensor(d["state"]), torch.tensor(d["next_state"])
    with torch.no_grad():
        pred = m.step(m.to_ode(s, torch.tensor(d["velocity"])), torch.tensor(d["action"]))
    return s, s2, pred[:, :m.state_dim]


def ratio(s, s2, pred, idx, mask):
    """Mean error of the "nothing moves" predictor / mean error of the model, on `mask`."""
    still = (s2[mask][:, idx] - s[mask][:, idx]).norm(dim=-1).mean()
    model = (s2[mask][:, idx] - pred[mask][:, idx]).norm(dim=-1).mean()
    return (still / model).item()


# ------------------------------------------------------------------ RK4 order
def test_rk4_global_error_falls_16x_when_h_halves():
    """Classical RK4 is 4th order: halving h divides the global error by ~2^4 = 16.

    Reference: the harmonic oscillator x'' = -w^2 x, exact solution x = cos(w t),
    v = -w sin(w t), integrated to T = 2 in float64.
    """
    w = 3.0

    def f(y, u):
        return torch.stack([y[:, 1], -(w ** 2) * y[:, 0]], dim=1)

    T = 2.0
    y0 = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    exact = torch.tensor([[math.cos(w * T), -w * math.sin(w * T)]], dtype=torch.float64)
    errors = [(physics.rk4(f, y0, None, T / n, n) - exact).norm().item() for n in (20, 40, 80, 160)]
    ratios = [errors[i] / errors[i + 1] for i in range(len(errors) - 1)]
    assert all(14.0 < r < 18.0 for r in ratios), (errors, ratios)
    # A control sequence of shape (steps, B, A) is applied step by step: y' = u gives sum(u) h.
    u_seq = torch.arange(4, dtype=torch.float64).reshape(4, 1, 1)
    y = physics.rk4(lambda y, u: u, torch.zeros(1, 1, dtype=torch.float64), u_seq, 0.5, 4)
    assert y.item() == pytest.approx(3.0)


# ------------------------------------------------------------------ layout and key points
@pytest.mark.parametrize("name", envs.ENVS)
def test_model_layout_and_keypoints_match_env(name):
    """State layout from envs.SCENE; forward_kinematics equals the simulator's poses (what is rendered)."""
    env, m = envs.make(name), physics.PHYSICS[name]
    assert m.state_names == tuple(envs.SCENE[name]["state_names"])
    assert m.state_dim == env.state_dim and m.action_dim == env.action_dim and m.dt == env.dt
    assert m.ode_dim >= m.state_dim
    rng = np.random.default_rng(1)
    states = np.stack([env.sample_state(rng) for _ in range(20)])
    kp_env = sim_keypoints(env, states)
    kp = m.forward_kinematics(m.to_ode(torch.tensor(states, dtype=torch.float64)))
    assert kp.shape == (20, len(m.keypoint_names), 3)
    assert set(m.keypoint_names) == set(kp_env)
    for k, key in enumerate(m.keypoint_names):
        np.testing.assert_allclose(kp[:, k].numpy(), kp_env[key], atol=1e-6)
    y = m.to_ode(torch.tensor(states))
    assert torch.equal(y[:, :m.state_dim], torch.tensor(states))
    # z_I holds z_index; to_ode of the z_I part alone completes it (the reacher's tip by FK)
    assert m.z_index == ([0, 1] if name == "reacher" else list(range(m.state_dim)))
    y_I = m.to_ode(torch.tensor(states[:, m.z_index], dtype=torch.float64))
    np.testing.assert_allclose(y_I[:, :m.state_dim].numpy(), states, atol=1e-6)
    env.close()


# ------------------------------------------------------------------ one-step prediction vs MuJoCo
@pytest.mark.parametrize("name,part,idx", [
    ("reacher", "joints", [0, 1]), ("reacher", "tip", [2, 3]),
    ("pusher", "hand", [0, 1]), ("pusher", "puck", [2, 3]),
    ("pickplace", "hand", [0, 1]), ("pickplace", "grip", [2]), ("pickplace", "cube", [3, 4]),
])
def test_one_step_prediction_beats_nothing_moves(name, part, idx):
    """On simulator transitions in which the part moved (> 1 mm or 1 mrad), the model's one-step
    prediction error is at most half that of predicting "nothing moves"."""
    s, s2, pred = one_step(name)
    moved = (s2[:, idx] - s[:, idx]).norm(dim=-1) > 1e-3
    assert moved.sum() >= 50, f"too few transitions where the {part} moved"
    r = ratio(s, s2, pred, idx, moved)
    assert r >= 2.0, f"{name} {part}: nothing-moves error / model error = {r:.2f}"


@pytest.mark.parametrize("event", ["push", "lift", "fall"])
def test_pickplace_cube_events_each_beat_nothing_moves(event):
    """The cube's contact events one by one: pushed sideways (|dz| < 2 mm), lifted (dz > 5 mm),
    falling (dz < -5 mm; the simulator's velocity enters via to_ode)."""
    s, s2, pred = one_step("pickplace")
    d = s2[:, 3:5] - s[:, 3:5]  # (cube y, cube z)
    mask = {"push": (d[:, 0].abs() > 1e-3) & (d[:, 1].abs() < 2e-3),
            "lift": d[:, 1] > 5e-3, "fall": d[:, 1] < -5e-3}[event]
    assert mask.sum() >= 20, f"too few {event} transitions ({int(mask.sum())})"
    r = ratio(s, s2, pred, [3, 4], mask)
    assert r >= 2.0, f"cube {event}: nothing-moves error / model error = {r:.2f}"


def test_reacher_joint_limits_stop_the_arm():
    """Transitions that end at a joint limit: the smooth limit stop must still predict them."""
    s, s2, pred = one_step("reacher")
    lo, hi = torch.tensor(envs.SCENE["reacher"]["joint_range"], dtype=torch.float32).T
    at_limit = ((s2[:, :2] < lo + 0.01) | (s2[:, :2] > hi - 0.01)).any(-1)
    moved = (s2[:, :2] - s[:, :2]).norm(dim=-1) > 1e-3
    assert (at_limit & moved).sum() >= 10
    assert ratio(s, s2, pred, [0, 1, 2, 3], at_limit & moved) >= 2.0


def _scripted_case(case):
    """(env name, start state, actions, state indices of the part that must move)."""
    if case == "reacher_into_limits":
        return "reacher", [1.9, 2.0, 0.0, 0.0], [[1.0, 1.0]] * 8, [0, 1, 2, 3]
    if case in ("pusher_push", "pusher_pinned_at_wall"):
        s = envs.SCENE["pusher"]
        R = s["hand_radius"] + s["puck_radius"]
        if case == "pusher_push":  # an off-centre push: the puck slides along the contact normal
            return "pusher", [-0.1 - R - 0.01, 0.6, -0.1, 0.61], [[1.0, 0.0]] * 10, [2, 3]
        x = s["table_high"][0] - s["puck_radius"] - 0.015  # puck 15 mm from the wall, hand behind it
        return "pusher", [x - R - 0.005, 0.6, x, 0.6], [[1.0, 0.0]] * 6, [0, 1, 2, 3]
    s = envs.SCENE["pickplace"]
    h, off, gmax = s["cube_half"], s["grasp_offset"], s["grip_range"][1]
    if case == "pickplace_drop":  # held in the air, then the gripper opens: free fall onto the table
        return "pickplace", [0.6, 0.1 - off, 2 * h, 0.6, 0.1], [[0, 0, 1.0]] * 10, [3, 4]
    if case == "pickplace_grasp_lift":  # close on a cube on the table, then lift it
        return "pickplace", [0.6, h - off, gmax, 0.6, h], [[0, 0, -1.0]] * 3 + [[0, 1.0, -1.0]] * 6, [3, 4]
    # a closed gripper sweeps sideways (along y) into a cube on the table: the pad shoves it
    return "pickplace", [0.55, h - off, 0.0, 0.6, h], [[1.0, 0, -1.0]] * 6, [3, 4]


@pytest.mark.parametrize("case", ["reacher_into_limits", "pusher_push", "pusher_pinned_at_wall",
                                  "pickplace_drop", "pickplace_grasp_lift", "pickplace_pad_push"])
def test_scripted_rollouts_follow_the_simulator(case):
    """Multi-step rollouts from rest (no simulator velocity: gravity, grasp, contact and limits
    must come from the model) follow MuJoCo at least 2x better than "nothing moves"."""
    name, state, actions, idx = _scripted_case(case)
    env, m = envs.make(name), physics.PHYSICS[name]
    state, actions = np.asarray(state, np.float32), np.asarray(actions, np.float64)
    env.reset(seed=0)
    env.set_state(state)
    sim = np.stack([state] + [env.step(a)[0]["state"] for a in actions])  # (k + 1, S)
    y, model = m.to_ode(torch.tensor(state)[None]), [torch.tensor(state)]
    with torch.no_grad():
        for a in actions:
            y = m.step(y, torch.tensor(a, dtype=torch.float32)[None])
            model.append(y[0, :m.state_dim])
    model = torch.stack(model).numpy()
    err_model = np.linalg.norm(model[:, idx] - sim[:, idx], axis=-1).mean()
    err_still = np.linalg.norm(sim[0, idx] - sim[:, idx], axis=-1).mean()
    assert err_still > 0.01, "the scripted event did not happen in the simulator"
    assert err_still >= 2.0 * err_model, (case, err_still, err_model)
    env.close()


# ------------------------------------------------------------------ violations vs ground truth
def _random_states(env, rng, n):
    """States spread over a box 30% larger than the valid ones: valid and invalid mixed."""
    valid = np.stack([env.sample_state(rng) for _ in range(100)])
    lo, hi = valid.min(0), valid.max(0)
    return rng.uniform(lo - 0.3 * (hi - lo), hi + 0.3 * (hi - lo), (n, len(lo))).astype(np.float32)


def _invalid_states(name):
    """Hand-made invalid states, each with the violation it must show."""
    s = envs.SCENE[name]
    if name == "reacher":
        (l1, l2), (lo, hi) = s["link_lengths"], np.array(s["joint_range"]).T

        def state(q, tip_shift=(0.0, 0.0)):
            a1, a12 = q[0], q[0] + q[1]
            tip = np.array([l1 * np.cos(a1) + l2 * np.cos(a12), l1 * np.sin(a1) + l2 * np.sin(a12)])
            return np.concatenate([q, tip + np.asarray(s["base_xy"]) + tip_shift])

        return [(state([hi[0] + 0.1, 0.0]), "shoulder_range"), (state([0.0, lo[1] - 0.1]), "elbow_range"),
                (state([0.3, 0.5], (0.03, 0.0)), "tip_fk"),
                (np.array([0.0, 0.0, 1.5 * (l1 + l2), 0.0]), "tip_fk")]  # tip out of reach
    if name == "pusher":
        tx1 = s["table_high"][0]
        return [(np.array([s["hand_high"][0] + 0.02, 0.6, -0.1, 0.6]), "hand_box"),
                (np.array([0.0, 0.5, tx1, 0.6]), "puck_table"),  # puck centre inside the wall
                (np.array([0.0, 0.6, 0.01, 0.6]), "hand_puck_overlap")]
    h, off, gmax = s["cube_half"], s["grasp_offset"], s["grip_range"][1]
    rest = s["table_z"] + h
    closed_on = np.array([0.6, rest - off, 0.02, 0.6, rest])  # pads closed inside a resting cube (both)
    return [(np.array([0.6, 0.13, gmax, 0.5, rest + 0.05]), "cube_unsupported"),  # floating (hand y, z, grip, cube y, z)
            (np.array([0.6, 0.1, 2 * h, 0.6, 0.1 + off - 0.03]), "cube_unsupported"),  # slipped
            (np.array([0.6, 0.13, gmax, 0.5, rest - 0.015]), "cube_below_table"),
            (np.array([0.6, s["hand_high"][1] + 0.03, gmax, 0.5, rest]), "hand_box"),
            (np.array([0.6, 0.13, gmax + 0.02, 0.5, rest]), "grip_range"),
            (np.array([0.6, 0.13, gmax, s["table_high"][1] + 0.02, rest]), "cube_off_table"),
            (closed_on, "pad_l_cube_overlap"), (closed_on, "pad_r_cube_overlap")]


@pytest.mark.parametrize("name", envs.ENVS)
def test_violations_agree_with_env_ground_truth(name):
    """Same names; on sampled valid states (sample_state, goal_to_state(sample_goal)) every term
    is 0 and P > 0.9; each hand-made invalid state shows its violation and P < 0.5; on random
    states every term matches env.violations to 1 mm (1 mrad) and P > 0.5 <=> is_valid wherever
    the env's total violation is 0 or above 5 mm (3.5 mm gives P = 0.5 by the chosen weights)."""
    env, m = envs.make(name), physics.PHYSICS[name]
    rng = np.random.default_rng(2)
    valid = np.stack([env.sample_state(rng) for _ in range(150)]
                     + [env.goal_to_state(env.sample_goal(rng)) for _ in range(150)])
    assert env.is_valid(valid).all()
    v_model = m.violations(m.to_ode(torch.tensor(valid)))
    assert set(v_model) == set(env.violations(valid)) == set(m.weights)
    assert all((v == 0).all() for v in v_model.values())
    assert (m.validity(torch.tensor(valid)) > 0.9).all()

    for state, term in _invalid_states(name):
        assert not env.is_valid(state) and env.violations(state)[term] > 0, (term, env.violations(state))
        y = torch.tensor(state, dtype=torch.float32)[None]
        assert m.violations(m.to_ode(y))[term].item() > 0, term
        assert m.validity(y).item() < 0.5, (term, m.validity(y).item())

    states = _random_states(env, rng, 2000)
    v_env, v_mod = env.violations(states.astype(np.float64)), m.violations(m.to_ode(torch.tensor(states)))
    for k in v_env:
        assert np.abs(v_env[k] - v_mod[k].numpy()).max() <= 1.1e-3, k
    total = sum(v_env.values())
    clear = (total == 0) | (total > 5e-3)
    P = m.validity(torch.tensor(states)).numpy()
    assert clear.sum() > 1000 and np.array_equal((P > 0.5)[clear], env.is_valid(states)[clear])
    env.close()


# ------------------------------------------------------------------ reachability
def _reach_cases(name, start):
    """(near goal, far/unreachable goal) states for a start state."""
    s = envs.SCENE[name]
    if name == "reacher":
        env = envs.make(name)
        near = env.goal_to_state(start[2:4] + np.array([0.0, 0.03]))
        far = start.copy()
        far[2:4] = [1.3 * sum(s["link_lengths"]), 0.0]  # beyond the arm's reach
        return near, far
    if name == "pusher":
        near = start + np.array([0.0, -0.02, 0.0, 0.03], np.float32)  # puck 3 cm along, hand behind
        far = start.copy()
        far[2] = s["table_high"][0] + 0.05  # puck goal beyond the wall
        return near, far
    near = start.copy()
    near[:2] = start[3:5] - np.array([0.0, s["grasp_offset"]]) + np.array([0.0, 0.05])
    near[2], near[4] = 2 * s["cube_half"], start[4] + 0.05  # cube picked up 5 cm
    far = near.copy()
    far[3] = 0.5  # cube in the air 5 cm beyond the hand's reach in y: nothing can hold it there
    return near, far


@pytest.mark.parametrize("name", envs.ENVS)
def test_reachability_near_goal_beats_far_or_unreachable_goal(name):
    """R (RK4 rollout of the model under the greedy controller over the episode) is high for a
    nearby valid goal, low for an unreachable one, and for a far goal it falls with the horizon."""
    env, m = envs.make(name), physics.PHYSICS[name]
    obs, _ = env.reset(seed=3)
    start = obs["state"]
    near, far = _reach_cases(name, start)
    R = m.reachability(torch.tensor(np.stack([near, far])), torch.tensor(start)[None])
    assert ((R >= 0) & (R <= 1)).all()
    assert R[0] > 0.8 and R[1] < 0.2, R
    goal = env.goal_to_state(env.sample_goal(np.random.default_rng(4)))
    r_short, r_full = (m.reachability(torch.tensor(goal)[None], torch.tensor(start)[None], horizon=k).item()
                       for k in (2, m.horizon))
    assert r_full > r_short
    env.close()


@pytest.mark.parametrize("name", envs.ENVS)
def test_reachability_rollout_matches_simulator_under_same_controller(name):
    """The rollout inside R is physics, not a heuristic: driving MuJoCo with the same greedy
    controller from the same start ends at about the same goal distance (short horizons, so
    that the goals are only partly reached and the distances differ)."""
    env, m = envs.make(name), physics.PHYSICS[name]
    horizon = {"reacher": 3, "pusher": 15, "pickplace": 6}[name]
    rng = np.random.default_rng(5)
    d_model, d_sim, r_model = [], [], []
    for k in range(6):
        obs, _ = env.reset(seed=10 + k)
        start, goal = obs["state"], env.goal_to_state(env.sample_goal(rng))
        g = m.to_ode(torch.tensor(goal)[None])
        r_model.append(m.reachability(g, torch.tensor(start)[None], horizon=horizon).item())
        y = m.to_ode(torch.tensor(start)[None])
        for _ in range(horizon):
            y_sim = m.to_ode(torch.tensor(env.get_state())[None], torch.tensor(env.state_velocity())[None])
            env.step(m.controller(y_sim, g)[0].numpy().astype(np.float64))
            y = m.step(y, m.controller(y, g))
        d_model.append(np.linalg.norm(y[0, m.goal_index].numpy() - goal[m.goal_index]))
        d_sim.append(np.linalg.norm(env.get_state()[m.goal_index] - goal[m.goal_index]))
    d_model, d_sim, r_model = np.array(d_model), np.array(d_sim), np.array(r_model)
    np.testing.assert_allclose(r_model, np.exp(-(d_model / m.sigma_reach) ** 2), atol=1e-4)
    assert d_sim.max() - d_sim.min() > 0.03, d_sim  # goals at different distances
    assert np.abs(d_model - d_sim).mean() < 0.2 * d_sim.mean() + 0.005, (d_model, d_sim)
    env.close()


# ------------------------------------------------------------------ losses and smoothness
@pytest.mark.parametrize("name", envs.ENVS)
def test_losses_on_real_and_corrupted_data(name):
    """ODE consistency is much smaller on real consecutive frames than on mismatched pairs;
    constraint_loss is 0 on valid states and positive with a gradient on invalid ones; the
    energy/smoothness term is ~0 on real transitions and positive for a teleporting hand."""
    d, m = transitions(name), physics.PHYSICS[name]
    s, s2, a = (torch.tensor(d[k][:300]) for k in ("state", "next_state", "action"))
    real = physics.ode_consistency_loss(m, s, a, s2)
    shuffled = physics.ode_consistency_loss(m, s, a, s2.roll(1, 0))
    assert real < 0.05 * shuffled
    env = envs.make(name)
    valid = torch.tensor(np.stack([env.sample_state(np.random.default_rng(k)) for k in range(20)]))
    assert physics.constraint_loss(m, valid) == 0
    env.close()
    bad = torch.tensor(_invalid_states(name)[0][0], dtype=torch.float32, requires_grad=True)
    loss = physics.constraint_loss(m, bad[None])
    loss.backward()
    assert loss > 0 and bad.grad.abs().sum() > 0
    e_real = physics.energy_loss(m, s, s2)
    jump = s2.clone()
    jump[:, 0] += 0.1  # 10 cm (or 0.1 rad) in one step: beyond any actuator
    assert e_real < 1e-3 and physics.energy_loss(m, s, jump) > 0.5


@pytest.mark.parametrize("name", envs.ENVS)
def test_dynamics_smooth_and_rollouts_bounded(name):
    """The right-hand side is C^1 (its Jacobian changes little between nearby states, incl.
    contact onsets) and random-action rollouts stay finite and near the workspace."""
    m = physics.PHYSICS[name]
    d = transitions(name)
    y = m.to_ode(torch.tensor(d["state"][:64], dtype=torch.float64),
                 torch.tensor(d["velocity"][:64], dtype=torch.float64))
    u = torch.tensor(d["action"][:64], dtype=torch.float64)
    f = lambda y_: m.dynamics(y_, u)  # noqa: E731
    eps = 1e-7
    for j in range(m.ode_dim):
        e = torch.zeros(m.ode_dim, dtype=torch.float64)
        e[j] = eps
        fd_a = (f(y + e) - f(y - e)) / (2 * eps)
        fd_b = (f(y + 2 * e) - f(y)) / (2 * eps)
        assert torch.isfinite(fd_a).all() and (fd_a - fd_b).abs().max() < 1e-2 * (1 + fd_a.abs().max())
    g = torch.Generator().manual_seed(0)
    y = m.to_ode(torch.tensor(d["state"][:32]))
    for _ in range(30):
        y = m.step(y, torch.rand(32, m.action_dim, generator=g) * 2 - 1)
    assert torch.isfinite(y).all() and y[:, :m.state_dim].abs().max() < 5.0
    # A decoder early in training can emit any state: outputs and gradients must stay finite.
    wild = (torch.randn(256, m.ode_dim, generator=g) * 0.5).requires_grad_(True)
    u_wild = torch.rand(256, m.action_dim, generator=g) * 2 - 1
    loss = (m.step(wild, u_wild).pow(2).sum() + physics.constraint_loss(m, wild)
            + physics.ode_consistency_loss(m, wild, u_wild, wild.detach()) + physics.energy_loss(m, wild, 1.1 * wild))
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(wild.grad).all()


# ==============================================================================================
# vae: Tests of vae.py. Budget: well under 60 s.
# ==============================================================================================

@pytest.fixture(scope="module")
def pusher_data():
    env = envs.make("pusher")
    data = vae.prepare_data(envs.collect(env, 256, np.random.default_rng(0), physics.PHYSICS[env.name].act), 0.25, seed=0)
    cam = env.camera_matrix()
    env.close()
    return data, cam


def make_p3(data, cam, env_name="pusher", **kw):
    mean, std = vae.state_normaliser(data["state"])
    return vae.P3VAE(env_name, cam, mean, std, **kw)


def test_gaussian_kl_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    mu, logvar = torch.randn(5, 7, generator=g), torch.randn(5, 7, generator=g)
    mu_p, logvar_p = torch.randn(5, 7, generator=g), torch.randn(5, 7, generator=g)
    D = torch.distributions
    q = D.Normal(mu, (0.5 * logvar).exp())
    ref = D.kl_divergence(q, D.Normal(mu_p, (0.5 * logvar_p).exp())).sum(-1)
    assert torch.allclose(vae.gaussian_kl(mu, logvar, mu_p, logvar_p), ref, atol=1e-5)
    ref0 = D.kl_divergence(q, D.Normal(torch.zeros(5, 7), torch.ones(5, 7))).sum(-1)
    assert torch.allclose(vae.gaussian_kl(mu, logvar), ref0, atol=1e-5)


def test_log_densities_match_torch_distributions():
    g = torch.Generator().manual_seed(1)
    x, x_hat = torch.rand(3, 3, 84, 84, generator=g), torch.rand(3, 3, 84, 84, generator=g)
    ref = torch.distributions.Normal(x_hat, 0.1).log_prob(x).flatten(1).sum(1)
    assert torch.allclose(vae.reconstruction_log_lik(x, x_hat, 0.1), ref, rtol=1e-5)
    z, mu, logvar = torch.randn(4, 6, generator=g), torch.randn(4, 6, generator=g), torch.randn(4, 6, generator=g)
    ref = torch.distributions.Normal(mu, (0.5 * logvar).exp()).log_prob(z).sum(-1)
    assert torch.allclose(vae.diag_normal_log_prob(z, mu, logvar), ref, atol=1e-5)


def test_unsupervised_elbo_stops_gradient_to_decoder_but_reaches_encoder(pusher_data):
    data, cam = pusher_data
    model = make_p3(data, cam)
    x, x1 = vae.as_image_tensor(data["image"][:8]), vae.as_image_tensor(data["next_image"][:8])
    U, _ = vae.unsupervised_elbo(model, x, x1, torch.as_tensor(data["action"][:8]))
    (-U.mean()).backward()
    for name, p in model.decoder.named_parameters():
        assert p.grad is None or p.grad.abs().max() == 0, name
    # the gradient reaches the shared conv E, and reaches f_I through the decoder's input graph
    assert model.encoder.conv[0].weight.grad.abs().max() > 0
    assert model.f_I.mu.weight.grad.abs().max() > 0
    assert model.f_E_head.mu.weight.grad.abs().max() > 0
    # the ablation without the stop-gradient: U trains the decoder too
    model.zero_grad()
    model.stop_gradient = False
    (-vae.unsupervised_elbo(model, x, x1, torch.as_tensor(data["action"][:8]))[0].mean()).backward()
    assert model.decoder.renderer.out.weight.grad.abs().max() > 0
    model.stop_gradient = True
    # the supervised ELBO, by contrast, does train the decoder
    model.zero_grad()
    L, _ = vae.supervised_elbo(model, x, model.normalise(data["state"][:8]), x1, torch.as_tensor(data["action"][:8]))
    (-L.mean()).backward()
    assert model.decoder.renderer.out.weight.grad.abs().max() > 0


def test_rig_labels_add_lambda_times_label_regression_on_labelled_frames(pusher_data):
    data, cam = pusher_data
    plain = vae.build_vae("rig", "pusher", cam, data["state"])
    labelled = vae.build_vae("rig", "pusher", cam, data["state"], rig_labels=True)
    labelled.load_state_dict(plain.state_dict(), strict=False)  # the same weights, plus the normaliser
    batch = vae.make_batch(data, np.arange(16))
    assert batch["labelled"].any() and not batch["labelled"].all()
    losses = []
    for model in (plain, labelled):
        torch.manual_seed(0)  # the same reparameterisation draw
        losses.append(model.loss(batch)[0])
    lab = batch["labelled"].bool()
    mu = plain.encode(batch["image"])[lab, :4]
    z_star = (batch["state"][lab] - labelled.label_state.state_mean) / labelled.label_state.state_std
    expected = 1e4 * ((mu - z_star) ** 2).sum(-1).mean()
    assert (losses[1] - losses[0]).item() == pytest.approx(expected.item(), rel=1e-3)


def test_physics_loss_energy_term_reaches_f_I_theta(pusher_data):
    """The energy bounds of Sec. 4.4 are part of the physics loss (Alg. 1, l. 7): zero on real
    consecutive states, positive where the readout teleports the hand, and their gradient reaches
    the decoder's f_I^theta; they take no label, so they act on unlabelled frames too."""
    data, cam = pusher_data
    s, s2, a = (torch.as_tensor(data[k][:16]) for k in ("state", "next_state", "action"))
    grads = {}
    for w_energy in (10.0, 0.0):
        model = make_p3(data, cam, w_constraint=0.0, w_ode=0.0, w_energy=w_energy)
        _, info = vae.physics_loss(model, model.normalise(s), model.normalise(s), model.normalise(s2), a)
        assert info["energy"] < 1e-3  # real transitions respect the bounds
        jump = s2.clone()
        jump[:, :2] += 0.1  # the hand 10 cm farther in one control step (the servo moves 2 cm)
        loss, info = vae.physics_loss(model, model.normalise(s), model.normalise(s), model.normalise(jump), a)
        assert info["energy"] > 0.5
        loss.backward()
        grads[w_energy] = max(float(p.grad.abs().max()) for p in model.decoder.f_I_theta.parameters())
    assert grads[10.0] > 0 and grads[0.0] == 0  # the energy term, and nothing else here, moves f_I^theta


def test_physics_layer_has_no_trainable_parameters(pusher_data):
    data, cam = pusher_data
    model = make_p3(data, cam)
    layer = model.decoder.physics_layer
    assert list(layer.parameters()) == []
    assert "P" in dict(layer.named_buffers())
    trainable = {id(p) for p in model.parameters()}
    assert all(id(b) not in trainable for b in layer.buffers())


@pytest.mark.parametrize("env_name", envs.ENVS)
def test_keypoint_map_peaks_where_camera_matrix_projects(env_name):
    env = envs.make(env_name)
    rng = np.random.default_rng(3)
    state = np.stack([env.sample_state(rng) for _ in range(4)]).astype(np.float32)
    P = env.camera_matrix()
    model = vae.P3VAE(env_name, P, state.mean(0), state.std(0) + 1e-3)
    ph = model.physics
    layer = model.decoder.physics_layer
    maps = layer(ph.to_ode(torch.as_tensor(state)))  # (B, K + links, 84, 84), key points first
    K = len(ph.keypoint_names)
    assert maps.shape[1:] == (K + len(layer.links), 84, 84)
    checked = 0
    for b in range(len(state)):
        kp = sim_keypoints(env, state[b])
        for k, name in enumerate(ph.keypoint_names):
            if name not in kp:
                continue
            u, v, w = P @ np.r_[kp[name], 1.0]
            u, v = u / w, v / w
            if not (2 <= u <= 82 and 2 <= v <= 82):
                continue
            m = maps[b, k]
            r, c = divmod(int(m.argmax()), 84)
            # the peak pixel contains the projected point (its centre is within half a pixel)
            assert abs(c + 0.5 - u) <= 0.5 + 1e-3 and abs(r + 0.5 - v) <= 0.5 + 1e-3, (env_name, name)
            # the map's centroid is the projected point (pixel (r, c) has its centre at (c+.5, r+.5))
            grid = torch.arange(84) + 0.5
            cu = float((m.sum(0) * grid).sum() / m.sum())
            cv = float((m.sum(1) * grid).sum() / m.sum())
            assert abs(cu - u) < 0.05 and abs(cv - v) < 0.05, (env_name, name)
            checked += 1
        # each link map is ~1 on the projected segment's midpoint
        for l, (i, j) in enumerate(layer.links):
            ends = [P @ np.r_[kp[ph.keypoint_names[n]], 1.0] for n in (i, j)]
            mid = sum(e[:2] / e[2] for e in ends) / 2
            assert maps[b, K + l, int(mid[1]), int(mid[0])] > 0.7, (env_name, l)
    assert checked >= 4
    env.close()


def test_spatial_soft_argmax_matches_numpy_mean():
    g = torch.Generator().manual_seed(0)
    n = 42
    coords = (torch.arange(n, dtype=torch.float32) + 0.5) / n * 2 - 1
    h = 3 * torch.randn(2, 3, n, n, generator=g)
    h[1, 0] = -50.0
    h[1, 0, 7, 30] = 50.0  # one cell holds all the mass: row 7, column 30
    out = vae.spatial_soft_argmax(h, coords).numpy()  # (2, 6): [u, v] x 3
    c = coords.numpy().astype(np.float64)
    for b in range(2):
        for k in range(3):
            p = np.exp(h[b, k].double().numpy() - h[b, k].max().item())
            p /= p.sum()
            rows, cols = np.meshgrid(c, c, indexing="ij")  # p[r, col]
            np.testing.assert_allclose(out[b, [k, 3 + k]], [(p * cols).sum(), (p * rows).sum()], atol=2e-4)
    assert abs(out[1, 0] - c[30]) < 1e-5 and abs(out[1, 3] - c[7]) < 1e-5
    enc = vae.ConvEncoder(3)
    x = torch.rand(2, 3, 84, 84, generator=g)
    assert enc(x).shape == (2, enc.feature_dim) and enc.coord_dim == 2 * 32


def test_decoded_images_have_shape_b_3_84_84(pusher_data):
    data, cam = pusher_data
    models = [vae.BetaVAE(4), vae.ConditionalVAE(4, 4), make_p3(data, cam)]
    with torch.no_grad():
        for model in models:
            z = model.sample_prior(data["image"][:5]) if isinstance(model, vae.ConditionalVAE) \
                else model.sample_prior(5)
            x = model.decode(z)
            assert x.shape == (5, 3, 84, 84) and x.min() >= 0 and x.max() <= 1
            assert model.encode(data["image"][:5]).shape == (5, model.latent_dim)
        x1 = models[2].decode(models[2].sample_prior(5), torch.zeros(5, 2), k=1)
        assert x1.shape == (5, 3, 84, 84)


@pytest.mark.parametrize("kind", ["beta", "cvae", "p3"])
def test_each_vae_loss_falls_on_real_frames(pusher_data, kind):
    data, cam = pusher_data
    torch.manual_seed(0)
    model = {"beta": lambda: vae.BetaVAE(4), "cvae": lambda: vae.ConditionalVAE(4, 4),
             "p3": lambda: make_p3(data, cam)}[kind]()
    idx = np.r_[np.flatnonzero(data["labelled"])[:16], np.flatnonzero(~data["labelled"])[:16]]
    fixed = vae.make_batch(data, idx)
    vae.fit_mean_image(model, data["image"])  # the normalisation train_vae would set, fixed first

    def eval_loss():
        torch.manual_seed(1)  # same posterior noise before and after
        with torch.no_grad():
            return model.loss(fixed)[0].item()

    before = eval_loss()
    vae.train_vae(model, data, epochs=3, batch_size=32, lr=2e-3, log=None, warm_up=SHORT_WARM_UP)
    after = eval_loss()
    assert after < 0.9 * before, (kind, before, after)


def test_vae_check_flags_a_collapsed_encoder_not_a_fitted_one(pusher_data):
    # a head that outputs a constant (all frames -> one code) is collapsed; a fitted beta-VAE is not, and
    # train_vae records the flag per epoch and trains past the 2 epochs asked until the KL warm-up is done
    data, _ = pusher_data
    torch.manual_seed(0)
    model = vae.BetaVAE(4)
    vae.fit_mean_image(model, data["image"])
    with torch.no_grad():
        model.head.mu.weight.zero_(), model.head.mu.bias.fill_(0.3)
    check = vae.vae_check(model, data["image"])
    assert check["collapsed"] and check["std_mu"].max() < 1e-6 and check["spread"].shape == (4,)
    model = vae.BetaVAE(4)  # a shorter warm-up than the pipeline's, for time
    history = vae.train_vae(model, data, epochs=2, batch_size=32, log=None, warm_up=(80, 20))
    check = vae.vae_check(model, data["image"])
    assert history[-1]["steps"] >= 100 and not history[-1]["collapsed"] and not check["collapsed"], history
    assert check["std_mu"].max() >= 0.05 and np.all(check["mean_sigma"] > 0)


def test_skew_log_p_gives_rare_images_lower_density():
    # constructed data: 90% of frames show a bright square top-left, 10% bottom-right
    n = 200
    img = np.zeros((n, 84, 84, 3), np.uint8)
    rng = np.random.default_rng(0)
    rare = np.arange(n) % 10 == 0
    for i in range(n):
        r, c = (60, 60) if rare[i] else (10, 10)
        r, c = r + rng.integers(-2, 3), c + rng.integers(-2, 3)
        img[i, r:r + 14, c:c + 14] = 230
    torch.manual_seed(0)
    model = vae.BetaVAE(2)
    vae.train_vae(model, {"image": img}, epochs=4, batch_size=32, lr=2e-3, log=None, warm_up=SHORT_WARM_UP)
    logp = vae.skew_log_p(model, img, K=10, generator=torch.Generator().manual_seed(0))
    assert logp.shape == (n,) and torch.isfinite(logp).all()
    assert logp[rare].mean() < logp[~rare].mean()
    # Skew-Fit weights p^(x)^alpha with alpha = -1 then favour the rare frames
    w = torch.softmax(-logp, 0)
    assert w[rare].mean() > w[~rare].mean()


# ==============================================================================================
# agent: Tests of agent.py.
# ==============================================================================================

# ------------------------------------------------------------------ TD3 target, by hand
def _hand_batch(done):
    """Three transitions, O = G = A = 1. The target nets are fixed linear maps:
    pi_targ(x) = 0.1 * (next_obs + goal); Q1_targ(x, a) = next_obs + 2 a; Q2_targ(x, a) = 2 next_obs - a.
    """
    b = dict(obs=torch.tensor([[0.0], [0.0], [0.0]]),
             goal=torch.tensor([[1.0], [4.0], [1.0]]),
             next_obs=torch.tensor([[1.0], [3.0], [1.0]]),
             action=torch.tensor([[0.5], [0.5], [0.5]]),
             reward=torch.tensor([-1.0, -2.0, -1.0]),
             done=torch.tensor(done))
    pi_targ = lambda x: 0.1 * (x[:, :1] + x[:, 1:])          # noqa: E731
    q1_targ = lambda x, a: (x[:, 0:1] + 2 * a).squeeze(-1)    # noqa: E731
    q2_targ = lambda x, a: (2 * x[:, 0:1] - a).squeeze(-1)    # noqa: E731
    q1 = lambda x, a: torch.zeros(x.shape[0])                 # noqa: E731
    q2 = lambda x, a: torch.ones(x.shape[0])                  # noqa: E731
    return b, pi_targ, q1_targ, q2_targ, q1, q2


def test_critic_target_hand_computed():
    """min of twin targets, smoothing noise clipped, action clipped, no bootstrap past a terminal.

    gamma = 0.9, target_noise = 0.2, noise_clip = 0.5; eps = (1, 10, -1):
    row 0: pi' = 0.2, noise 0.2*1 = 0.2   -> a' = 0.4; Q1' = 1.8, Q2' = 1.6 -> min 1.6
           backup = -1 + 0.9 * 1.6 = 0.44
    row 1: pi' = 0.7, noise 0.2*10 = 2 clipped to 0.5 -> 1.2, clipped to the action box -> a' = 1.0;
           Q1' = 5.0, Q2' = 5.0 -> 5.0; backup = -2 + 0.9 * 5 = 2.5
    row 2: true terminal (done = 1): backup = r = -1 (no bootstrap).
    With Q1 = 0, Q2 = 1: loss = mean(b^2) + mean((1 - b)^2).
    """
    b, pi_targ, q1_targ, q2_targ, q1, q2 = _hand_batch([0.0, 0.0, 1.0])
    eps = torch.tensor([[1.0], [10.0], [-1.0]])
    loss, info = agent.critic_loss(b, q1, q2, pi_targ, q1_targ, q2_targ, gamma=0.9, target_noise=0.2,
                                   noise_clip=0.5, eps=eps)
    expected = torch.tensor([0.44, 2.5, -1.0])
    assert torch.allclose(info["backup"], expected, atol=1e-6)
    expected_loss = (expected ** 2).mean() + ((1 - expected) ** 2).mean()
    assert torch.allclose(loss, expected_loss, atol=1e-6)
    # Row 1 again with a smaller clip: noise 0.2*10 clipped to 0.1 -> a' = 0.8; Q1' = 4.6, Q2' = 5.2
    _, info = agent.critic_loss(b, q1, q2, pi_targ, q1_targ, q2_targ, 0.9, 0.2, 0.1, eps)
    assert info["backup"][1].item() == pytest.approx(-2 + 0.9 * 4.6, abs=1e-6)


def test_time_limit_truncation_bootstraps():
    """An episode cut by the time limit stores done = 0 everywhere, so its last transition
    bootstraps (backup = r + gamma * min Q'); a true terminal stores done = 1 at its step only."""
    T = 4
    reward_fn = lambda ag, g: -np.abs(ag - g).sum(-1)  # noqa: E731
    buf = agent.HERBuffer(1, 1, 1, horizon=T, capacity=100, reward_fn=reward_fn, fractions=(1.0, 0.0, 0.0))
    s = np.arange(T + 1, dtype=np.float32)[:, None]  # (T+1, 1), obs t = t
    buf.add_episode(s, s, np.zeros((T, 1)), np.array([9.0]))  # time-limit cut: terminated=None
    batch = buf.sample(500, np.random.default_rng(0))
    assert (batch["done"] == 0).all()
    last = batch["obs"][:, 0] == T - 1
    assert last.any()
    # The last transition of the truncated episode bootstraps: same as row 0 of the hand batch
    b, pi_targ, q1_targ, q2_targ, q1, q2 = _hand_batch(batch["done"][:3].tolist())
    backup = agent.td3_backup(torch.cat([b["next_obs"], b["goal"]], -1), b["reward"], b["done"], pi_targ,
                              q1_targ, q2_targ, 0.9, 0.2, 0.5, eps=torch.ones(3, 1))
    assert backup[0].item() == pytest.approx(-1 + 0.9 * 1.6, abs=1e-6)
    # A true terminal at the last step: done = 1 there and only there
    buf2 = agent.HERBuffer(1, 1, 1, horizon=T, capacity=100, reward_fn=reward_fn, fractions=(1.0, 0.0, 0.0))
    buf2.add_episode(s, s, np.zeros((T, 1)), np.array([9.0]), terminated=[False, False, False, True])
    batch = buf2.sample(500, np.random.default_rng(0))
    np.testing.assert_array_equal(batch["done"], (batch["obs"][:, 0] == T - 1).astype(np.float32))


# ------------------------------------------------------------------ Polyak
def test_polyak_update_arithmetic():
    """theta_targ <- (1 - tau) theta_targ + tau theta: 2 -> 0.9*2 + 0.1*12 = 3.0; -1 -> -0.9 + 0.4 = -0.5."""
    target, source = torch.nn.Linear(1, 1), torch.nn.Linear(1, 1)
    with torch.no_grad():
        target.weight.fill_(2.0), target.bias.fill_(-1.0)
        source.weight.fill_(12.0), source.bias.fill_(4.0)
    agent.polyak_update(target, source, tau=0.1)
    assert target.weight.item() == pytest.approx(3.0, abs=1e-6)
    assert target.bias.item() == pytest.approx(-0.5, abs=1e-6)
    assert source.weight.item() == 12.0 and source.bias.item() == 4.0  # the source is untouched


# ------------------------------------------------------------------ HER buffer
ROLLOUT_TAG, ENV_TAG = -1.0, -2.0


def _tagged_buffer(fractions, n_episodes=6, T=10, sampler=True):
    """Achieved goal / obs of episode k at step t = (k, t, 0); rollout goals = (ROLLOUT_TAG, k, 0);
    env goals = (ENV_TAG, u, 0). Reward = a non-symmetric function of (ag, g), so a reward
    computed from the wrong achieved goal or the rollout goal is detected."""
    reward_fn = lambda ag, g: -(np.abs(ag - g) * np.array([1.0, 3.0, 7.0])).sum(-1) + 0.01 * ag[..., 1]  # noqa: E731
    env_sampler = (lambda n, rng, obs: np.stack([np.full(n, ENV_TAG), rng.random(n), np.zeros(n)], 1)) if sampler else None
    buf = agent.HERBuffer(3, 3, 2, horizon=T, capacity=T * n_episodes, reward_fn=reward_fn,
                          env_goal_sampler=env_sampler, fractions=fractions)
    for k in range(n_episodes):
        Tk = T - (k % 3)  # episodes of different lengths
        s = np.stack([np.full(Tk + 1, k), np.arange(Tk + 1), np.zeros(Tk + 1)], 1).astype(np.float32)
        buf.add_episode(s, s, np.zeros((Tk, 2)), np.array([ROLLOUT_TAG, k, 0.0]))
    return buf, reward_fn


def test_relabelled_rewards_equal_reward_fn_of_relabelled_goal():
    buf, reward_fn = _tagged_buffer((0.1, 0.5, 0.4))
    batch = buf.sample(4000, np.random.default_rng(1))
    # obs == achieved goal here, so next_obs is the achieved goal of s_{t+1}
    np.testing.assert_allclose(batch["reward"], reward_fn(batch["next_obs"], batch["goal"]), rtol=1e-6, atol=1e-6)
    # and the goals really were relabelled (all three sources present)
    tags = batch["goal"][:, 0]
    assert (tags == ROLLOUT_TAG).any() and (tags == ENV_TAG).any() and (tags >= 0).any()
    assert all(v.dtype == np.float32 for v in batch.values())


def test_future_goals_come_from_later_steps_of_the_same_episode():
    buf, _ = _tagged_buffer((0.0, 0.0, 1.0))
    batch = buf.sample(4000, np.random.default_rng(2))
    ep, t = batch["obs"][:, 0], batch["obs"][:, 1]
    g_ep, g_t = batch["goal"][:, 0], batch["goal"][:, 1]
    T_ep = buf.length[ep.astype(int)]
    assert (g_ep == ep).all()  # same episode
    assert ((g_t >= t + 1) & (g_t <= T_ep)).all()  # a later step, up to the final observation
    early = t < T_ep - 1
    assert (g_t[early] == t[early] + 1).any() and (g_t[early] == T_ep[early]).any()  # both ends of [t+1, T]
    # a transition at the last step can only get the final observation as future goal
    last = t == T_ep - 1
    assert last.any() and (g_t[last] == T_ep[last]).all()


@pytest.mark.parametrize("fractions,sampler,expected", [
    ((0.1, 0.5, 0.4), True, (0.1, 0.5, 0.4)),
    ((0.3, 0.2, 0.5), True, (0.3, 0.2, 0.5)),
    ((0.1, 0.5, 0.4), False, (0.2, 0.0, 0.8)),  # no env sampler: HER's future-only mix
])
def test_relabel_fractions_match_configuration(fractions, sampler, expected):
    n = 20000
    buf, _ = _tagged_buffer(fractions, sampler=sampler)
    tags = buf.sample(n, np.random.default_rng(3))["goal"][:, 0]
    observed = ((tags == ROLLOUT_TAG).mean(), (tags == ENV_TAG).mean(), (tags >= 0).mean())
    for p, q in zip(observed, expected):
        assert abs(p - q) <= 4 * np.sqrt(q * (1 - q) / n) + 1e-9  # 4 sigma of a binomial share


# ------------------------------------------------------------------ fast learning
class PointReach:
    """Tiny 2-D point reaching: p' = clip(p + 0.1 a, +-1), goal uniform in [-1, 1]^2, 20 steps."""

    horizon, step_size = 20, 0.1

    def __init__(self, rng):
        self.rng = rng

    def reset(self, goal=None):
        self.p = 0.05 * self.rng.standard_normal(2).astype(np.float32)
        self.g = self.rng.uniform(-1, 1, 2).astype(np.float32) if goal is None else goal
        return self.p.copy()

    def step(self, a):
        self.p = np.clip(self.p + self.step_size * np.clip(a, -1, 1), -1, 1).astype(np.float32)
        return self.p.copy()

    @staticmethod
    def reward(ag, g):
        return -np.linalg.norm(ag - g, axis=-1)


def _eval_point(td3, goals, seed):
    env, d = PointReach(np.random.default_rng(seed)), []
    for g in goals:
        p = env.reset(goal=g)
        for _ in range(env.horizon):
            p = env.step(td3.act(p, g))
        d.append(np.linalg.norm(p - g))
    return float(np.mean(d))


def test_td3_her_learns_point_reaching_fast():
    """TD3 + HER cuts the final distance >= 5x within 3000 env steps (seeded; no timed assertion
    on a shared machine)."""
    cfg = agent.TD3Config(hidden=(64, 64), batch_size=128, start_steps=400)
    rng = np.random.default_rng(0)
    env = PointReach(rng)
    torch.manual_seed(0)  # the networks' initialisation
    td3 = agent.TD3(2, 2, 2, cfg, seed=0)
    buf = agent.HERBuffer(2, 2, 2, env.horizon, 10_000, PointReach.reward,
                          env_goal_sampler=lambda n, r, obs: r.uniform(-1, 1, (n, 2)).astype(np.float32))
    eval_goals = np.random.default_rng(123).uniform(-1, 1, (30, 2)).astype(np.float32)
    d_before = _eval_point(td3, eval_goals, seed=7)
    steps = 0
    while steps < 3000:
        p = env.reset()
        obs, acts = [p], []
        for _ in range(env.horizon):
            a = rng.uniform(-1, 1, 2) if steps < cfg.start_steps else td3.explore(p, env.g)
            p = env.step(a)  # obs = next_obs
            obs.append(p), acts.append(a)
            steps += 1
        buf.add_episode(np.stack(obs), np.stack(obs), np.stack(acts), env.g)
        if steps >= cfg.start_steps:
            for _ in range(env.horizon):
                td3.update(buf.sample(cfg.batch_size, rng))
    d_after = _eval_point(td3, eval_goals, seed=7)
    assert d_after * 5 <= d_before, (d_before, d_after)


def test_relabel_all_re_encodes_the_frames_and_the_goal_images_it_was_given():
    enc = lambda imgs: imgs.reshape(len(imgs), -1)[:, :2].astype(np.float32) + 100  # noqa: E731 (a stand-in encoder)
    buf = agent.HERBuffer(2, 2, 2, horizon=3, capacity=9, reward_fn=lambda ag, g: -np.abs(ag - g).sum(-1),
                          image_shape=(2, 1, 1))
    frames = np.arange(8, dtype=np.uint8).reshape(4, 2, 1, 1)
    for k, goal_image in enumerate([frames[3], None]):
        buf.add_episode(np.zeros((4, 2)), np.zeros((4, 2)), np.zeros((3, 2)), np.full(2, -5.0 - k),
                        images=frames + k, goal_image=goal_image)
    buf.relabel_all(enc)
    np.testing.assert_array_equal(buf.obs[1, :4], enc(frames + 1))
    np.testing.assert_array_equal(buf.achieved_goal[0, :4], enc(frames))
    np.testing.assert_array_equal(buf.goal[0, :3], np.broadcast_to(enc(frames[3:]), (3, 2)))  # from its image
    np.testing.assert_array_equal(buf.goal[1, :3], np.full((3, 2), -6.0))  # no image: kept


# ==============================================================================================
# pirig and run_all
# ==============================================================================================

TINY = dict(n_collect=240, vae_epochs=1, beta_vae_epochs=1, vae_batch=32, epochs=2, steps_per_epoch=100, eval_goals=2,
            validity_goals=24, check_frames=100, judge_frames=240, judge_calib_frames=200, judge_sweeps=2,
            regressor_epochs=1, n_candidates=16, skew_retrain_every=1, skew_retrain_steps=2, skew_pool=48, skew_K=2, kl_warmup=SHORT_WARM_UP)


def tiny_config(seed=0, cache_dir=""):
    td3 = dataclasses.replace(pirig.TD3Config(), hidden=(32, 32), batch_size=32, start_steps=50,
                              updates_per_step=0.25)
    return pirig.Config(**TINY, td3=td3, seed=seed, cache_dir=cache_dir)


@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("cache"))


METRICS = ("object_distance", "hand_distance", "vae_distance", "image_distance", "success")


@pytest.mark.parametrize("method", pirig.METHODS)
def test_every_method_runs_end_to_end(method, tmp_path, shared_cache):
    final = pirig.train("pusher", method, tiny_config(cache_dir=shared_cache), str(tmp_path), log=lambda s: None)
    for k in ("object_distance", "hand_distance", "image_distance", "success"):
        assert np.isfinite(final[k]), k
    assert np.isfinite(final["vae_distance"]) == (method != "oracle")
    stages = final["stages"]  # the stage clock: its stages and "other" add up to the run's wall time
    assert {"env_steps", "td3_updates", "evaluation", "other"} <= set(stages) and final["peak_rss_mb"] > 100
    assert abs(sum(v["wall_s"] for v in stages.values()) - final["wall_s"]) < 0.5
    assert ("skewfit_retrain" in stages) == (method == "skewfit") and ("judge" in stages) == (method != "oracle")
    if method != "oracle":
        assert 0.0 <= final["goal_validity_rate"] <= 1.0
        assert os.path.exists(tmp_path / "imagined_goals.png")
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    if method == "skewfit":  # the VAE check after each retrain, and the effective sample of the pool's weights
        assert all(0 <= float(r["hand_prior"]) <= 1 and 1 <= float(r["ess"]) <= 48 for r in rows)
    assert final["code"]["hash"] == pirig.code_version()["hash"] and len(final["code"]["hash"]) == 12
    if method == "ccrig":  # a GIF of the trained policy (CC-RIG's: it needs the episode's context)
        with PIL.Image.open(pirig.watch(str(tmp_path), n_goals=1)) as gif:
            assert 2 <= gif.n_frames <= envs.make("pusher").max_episode_steps + 1 and gif.size[0] > gif.size[1]
    for name in ("final.json", "agent.pt"):
        assert os.path.exists(tmp_path / name)
    assert not [p for p in os.listdir(tmp_path) if ".tmp" in p]  # atomic writes leave no temp files
    if method != "oracle":  # re-judged from its saved VAE: the same reconstructions, the same verdicts on them
        recon = (tmp_path / "reconstructions.png").read_bytes()
        again = pirig.rejudge(str(tmp_path), shared_cache, log=lambda s: None)
        assert (tmp_path / "reconstructions.png").read_bytes() == recon
        assert again["recon_accept"] == final["recon_accept"] and 0.0 <= again["goal_validity_rate"] <= 1.0


def test_zero_epochs_trains_only_the_vae_and_draws_it(tmp_path, shared_cache):
    cfg = dataclasses.replace(tiny_config(cache_dir=shared_cache), epochs=0)
    final = pirig.train("pusher", "rig", cfg, str(tmp_path), log=lambda s: None)
    assert "object_distance" not in final and 0.0 <= final["goal_validity_rate"] <= 1.0
    assert {"imagined_goals.png", "reconstructions.png", "vae.pt"} <= set(os.listdir(tmp_path))
    assert not os.path.exists(tmp_path / "progress.csv")
    final = pirig.train("pusher", "rig", dataclasses.replace(cfg, validity_goals=0), str(tmp_path / "b"), log=lambda s: None)
    assert final["goal_validity_rate"] is None  # validity_goals = 0: no judge


def test_gaussian_blur_matches_a_replicate_padded_convolution():
    """pirig.gaussian_blur (blur matrices) against torch's conv2d with replicate padding, at two sizes."""
    x = torch.rand(6, 1, 84, 84, generator=torch.Generator().manual_seed(0))
    for sigma, img in ((2.0, x), (1.5, x[..., :21, :30])):
        r = int(3 * sigma)
        k = torch.exp(-torch.arange(-r, r + 1.0) ** 2 / (2 * sigma ** 2))
        k = (k / k.sum()).view(1, 1, 1, -1)
        F = torch.nn.functional
        ref = F.conv2d(F.conv2d(F.pad(img, (r, r, r, r), mode="replicate"), k), k.transpose(2, 3))
        assert torch.allclose(pirig.gaussian_blur(img, sigma), ref, atol=1e-6)
    assert torch.allclose(pirig.gaussian_blur(torch.full((1, 1, 9, 9), 0.3), 2.0), torch.tensor(0.3))  # a constant


@torch.no_grad()
def test_eq11_P_makes_pusher_goals_valid_and_R_keeps_them_near_the_start():
    """Coursework exercise 6: one Eq. (11) goal from each of 100 seeded exploration starts under every
    candidate weighting of Config.sampler (PR, P, R, top1, none), all from the same 100 candidates and
    random numbers. The p3-VAE's f_I^theta is the de-normalisation it starts as, so the physics alone
    (P, R with a 3-step rollout) decides; z_now holds each start's true state. Printed (-s): the share of
    valid goal states (env.is_valid), the puck's mean distance from its start, the spread of its goals."""
    env, B, N = envs.make("pusher"), 100, 100
    data = envs.collect(env, 1000, np.random.default_rng(0), physics.PHYSICS["pusher"].act, log=None)
    model = vae.build_vae("pirig", "pusher", env.camera_matrix(), data["state"])  # normalised as the data
    starts = np.stack([env.reset(seed=i, explore=True, render=False)[0]["state"] for i in range(B)])
    z_now = torch.cat([model.normalise(starts), torch.zeros(B, model.dim_E)], 1)
    z = model.sample_prior(B * N, generator=torch.Generator().manual_seed(0)).reshape(B, N, -1)
    P, R = pirig.pirig_scores(model, z, z_now, horizon=3)
    stats = {}
    print("\nsampler  valid  puck from start (m)  spread (m)")
    for name, weights in pirig.SAMPLER_WEIGHTS.items():
        w, draws = weights(P, R), np.random.default_rng(0)  # the same random numbers for each
        goal = model.physical_state(z[np.arange(B), [pirig.sir_draw(w[b], draws) for b in range(B)]]).numpy()
        stats[name] = (env.is_valid(goal).mean(), np.linalg.norm(goal[:, 2:] - starts[:, 2:], axis=1).mean(),
                       goal[:, 2:].std(0).mean())
        print(f"{name:7s}  {stats[name][0]:.2f}  {stats[name][1]:19.3f}  {stats[name][2]:10.3f}")
    assert stats["P"][0] > stats["none"][0] + 0.1  # P filters out invalid physical states
    assert stats["R"][1] < 0.9 * stats["none"][1]  # a 3-step rollout moves the hand 6 cm at most
    assert stats["PR"][1] < 0.9 * stats["P"][1]  # R keeps Eq. (11)'s puck goals nearer the start
    assert stats["top1"][2] <= stats["PR"][2] + 1e-9


def test_sir_draw_frequencies_match_P_times_R():
    P = np.array([0.9, 0.5, 0.05, 0.7, 0.0, 0.3])
    R = np.array([0.2, 0.8, 1.0, 0.5, 0.9, 0.1])
    p = P * R / (P * R).sum()
    rng = np.random.default_rng(0)
    n = 20_000
    counts = np.bincount([pirig.sir_draw(P * R, rng) for _ in range(n)], minlength=len(P))
    assert counts[4] == 0  # P = 0: never drawn
    keep = p > 0
    chi2 = (((counts - n * p) ** 2)[keep] / (n * p[keep])).sum()
    assert chi2 < 15.1  # chi-square, 4 degrees of freedom, p = 0.995
    # top-1 would always return index 1; SIR must not
    assert counts[0] > 0.1 * n and counts[3] > 0.2 * n


class _KnownScoresModel:
    """Stand-in with a fixed candidate set whose P and R are known, to test pirig_goal's draw."""

    dim_I = 1  # the candidate's only dimension is z_I

    def __init__(self, P, R):
        self.P, self.R = P, R
        self.physics = self

    def sample_prior(self, n, generator=None):
        return torch.arange(n, dtype=torch.float32)[:, None]  # candidate i is the latent [i]

    def physical_state(self, z):
        return z

    def to_ode(self, y):
        return y

    def validity(self, y):
        return torch.as_tensor(self.P)[y[:, 0].long()]

    def reachability(self, y_goal, y_now, horizon):
        return torch.as_tensor(self.R)[y_goal[:, 0].long()]


def test_pirig_goal_draws_proportional_to_P_times_R():
    P = np.array([0.1, 0.6, 0.3, 0.0])
    R = np.array([1.0, 0.5, 0.1, 1.0])
    model = _KnownScoresModel(P, R)
    rng = np.random.default_rng(1)
    n = 6000
    draws = [int(pirig.pirig_goal(model, np.zeros((1, 1), np.float32), 4, 10, rng, None)[0, 0]) for _ in range(n)]
    freq = np.bincount(draws, minlength=4) / n
    np.testing.assert_allclose(freq, P * R / (P * R).sum(), atol=0.03)


def test_physics_filter_raises_valid_share_of_prior_samples():
    env = envs.make("pusher")
    data = envs.collect(env, 200, np.random.default_rng(0), physics.PHYSICS[env.name].act)
    mean, std = pirig.vae.state_normaliser(data["state"])
    model = pirig.vae.P3VAE("pusher", env.camera_matrix(), mean, std, dim_E=2)
    gen = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)
    z = model.sample_prior(400, generator=gen)
    raw = np.mean([env.is_valid(s) for s in model.physical_state(z).detach().numpy()])
    P = model.physics.validity(model.physics.to_ode(model.physical_state(z))).detach().numpy()
    picks = [pirig.sir_draw(P[i:i + 20], rng) + i for i in range(0, 400, 20)]  # SIR over N = 20 candidates
    filtered = np.mean([env.is_valid(s) for s in model.physical_state(z[picks]).detach().numpy()])
    env.close()
    assert filtered > raw + 0.15, (raw, filtered)


def test_pirig_her_env_goals_come_from_its_own_sampler_pool_and_its_reward_reads_z_I():
    env = envs.make("pusher")
    data = envs.collect(env, 200, np.random.default_rng(0), physics.PHYSICS[env.name].act, log=None)
    model = vae.build_vae("pirig", "pusher", env.camera_matrix(), data["state"])
    cfg = pirig.Config(n_candidates=8)
    space = pirig.PIRIGGoals(env, model, cfg, np.random.default_rng(0), torch.Generator().manual_seed(0))
    space.begin_epoch(np.arange(4), np.zeros(4, bool))
    first = space.goals
    starts = np.stack([env.reset(seed=i)[0]["image"] for i in range(4)])
    z_now = space.encode(starts)  # each goal keeps its start frame's z_E; its z_I is a prior draw
    np.testing.assert_allclose(first[:, model.dim_I:], z_now[:, model.dim_I:], atol=1e-5)
    assert np.abs(first[:, :model.dim_I] - z_now[:, :model.dim_I]).max() > 0.1
    space.begin_epoch(np.arange(4, 7), np.zeros(3, bool))
    np.testing.assert_array_equal(space.pool, np.concatenate([space.goals, first]))  # this epoch's first
    assert space.pool.shape == (7, model.latent_dim)
    drawn = space.env_goals(50, np.random.default_rng(1))
    assert all(any(np.array_equal(g, p) for p in space.pool) for g in drawn)  # every HER goal is a pool goal
    prior = pirig.PIRIGGoals(env, model, dataclasses.replace(cfg, her_env_goals="prior"), np.random.default_rng(0), None)
    prior.begin_epoch(np.arange(4), np.zeros(4, bool))
    assert prior.pool is None and prior.env_goals(50, np.random.default_rng(1)).std() > 0.5  # N(0, I)
    for bad in (dict(sampler="PQ"), dict(her_env_goals="replay")):
        with pytest.raises(ValueError, match="must be one of"):
            pirig.PIRIGGoals(env, model, dataclasses.replace(cfg, **bad), np.random.default_rng(0), None)
    # the reward compares z_I (the physical state, the first dim_I dims) alone: z_E is appearance
    z, g = np.random.default_rng(2).standard_normal((2, 5, model.latent_dim))
    I = len(physics.PHYSICS["pusher"].z_index)
    np.testing.assert_allclose(space.reward(z, g), -np.sqrt(((z[:, :I] - g[:, :I]) ** 2).sum(1)), rtol=1e-6)
    g[:, I:] += 5.0
    np.testing.assert_allclose(space.reward(z, g), -np.sqrt(((z[:, :I] - g[:, :I]) ** 2).sum(1)), rtol=1e-6)
    env.close()


def test_sampler_ablations_weight_candidates_by_P_R_or_nothing():
    P, R = np.array([[0.9, 0.1, 0.5], [0.2, 0.9, 0.5]]), np.array([[0.2, 1.0, 0.4], [1.0, 0.5, 0.9]])
    top1 = [[0, 0, 1], [0, 1, 1]]  # the best candidate of each row; a tie shares the draw
    expected = {"PR": P * R, "P": P, "R": R, "top1": top1, "none": np.ones_like(P)}
    for name, w in pirig.SAMPLER_WEIGHTS.items():
        np.testing.assert_allclose(w(P, R), expected[name])


def test_ccrig_encode_with_its_context_computed_once_matches_the_full_encoder(all_envs):
    env = all_envs["pusher"]
    data = envs.collect(env, 12, np.random.default_rng(0), physics.PHYSICS["pusher"].act, log=None)
    model = vae.build_vae("ccrig", "pusher", env.camera_matrix(), data["state"]).eval()
    space = pirig.CCRIGGoals(env, model, pirig.Config(), np.random.default_rng(0), None)
    x = data["image"]
    for x0 in (x[0], x[3], x[::-1].copy()):  # one context for all (twice: the cache must refresh), then one each
        ref = model.encode_dist(x, np.broadcast_to(x0, x.shape).copy())[0].detach().numpy()
        np.testing.assert_allclose(space.encode(x, x0), ref, atol=1e-5)
        np.testing.assert_allclose(space.encode(x[2], x0 if x0.ndim == 3 else x0[2]), ref[2], atol=1e-5)

    # HER's "env" goals: a prior z with the transition's own context c(x_0), never another episode's
    obs = space.encode(x, x[0])
    goals = space.env_goals(len(obs), np.random.default_rng(0), obs)
    np.testing.assert_array_equal(goals[:, model.z_dim:], obs[:, model.z_dim:])
    assert goals.shape == obs.shape and 0.5 < goals[:, :model.z_dim].std() < 2  # z ~ N(0, I)


class ZeroAgent:
    def __init__(self, action_dim=2):
        self.action_dim = action_dim

    def act(self, o, g):
        return np.zeros((len(o), self.action_dim), np.float32)


def test_not_moved_reference_is_what_an_agent_that_never_acts_scores(all_envs):
    env = all_envs["pusher"]
    cfg = pirig.Config(eval_goals=4)
    space = pirig.OracleGoals(env, None, cfg, np.random.default_rng(0), None)
    eval_envs = [envs.make("pusher") for _ in range(cfg.eval_goals)]
    m = pirig.evaluate(eval_envs, space, ZeroAgent(), pirig.evaluation_goals(env, cfg), pirig.seeds_of(cfg))
    for e in eval_envs:
        e.close()
    assert m["moved"] == 0.0
    assert m["object_distance"] == pytest.approx(m["not_moved_distance"], abs=2e-3)
    assert m["not_moved_distance"] > 0.05  # the goals are away from the start
    assert m["closest_approach"] > 0.05 and np.isnan(m["lifted"])  # the pusher has no goal in the air


class ScriptedAgent:
    """The physics model's scripted controller as an agent of the Oracle's goal space (true states and goals)."""

    def __init__(self, env):
        self.env = env

    def act(self, o, g):
        return np.stack([physics.PHYSICS[self.env.name].act(s, self.env.goal_to_state(goal)) for s, goal in zip(o, g)])


@pytest.mark.parametrize("agent_kind", ["scripted", "still"])
def test_evaluate_reports_how_near_the_hand_came_and_which_cubes_rose(all_envs, agent_kind):
    env = all_envs["pickplace"]
    cfg = pirig.Config(eval_goals=8, seed=1)
    space = pirig.OracleGoals(env, None, cfg, np.random.default_rng(0), None)
    eval_envs = [envs.make("pickplace") for _ in range(cfg.eval_goals)]
    goals = pirig.evaluation_goals(env, cfg)
    assert 0 < env.lifted(np.stack([env.goal_to_state(g) for g in goals[0]])).sum() < 8  # goals in the air and not
    agent = ScriptedAgent(env) if agent_kind == "scripted" else ZeroAgent(env.action_dim)
    m = pirig.evaluate(eval_envs, space, agent, goals, pirig.seeds_of(cfg))
    for e in eval_envs:
        e.close()
    if agent_kind == "scripted":  # it grasps the cubes it must move and lifts every one asked to rise
        assert m["closest_approach"] < 0.02 and m["lifted"] == 1.0 and m["success"] == 1.0
    else:  # a hand that stays 11 cm above the cube at its reset
        assert m["closest_approach"] > 0.08 and m["lifted"] == 0.0 and m["moved"] == 0.0


class NoisyReader:
    """Stands in for the judge's state regressor: the true state of a frame it saw rendered, plus
    noise of a trained regressor's size, so that render-and-compare is tested on its own."""

    def __init__(self, env, states, noise, rng):
        self.table = {env.render(s).tobytes(): s for s in states}
        self.table[env.render_empty().tobytes()] = env.nominal_state()
        self.noise, self.rng = np.asarray(noise), rng

    def predict(self, images):
        s = np.stack([self.table[np.asarray(im).tobytes()] for im in images])
        return s + self.rng.normal(0, 1, s.shape) * self.noise


def hand_made_invalid_states(env, rng, k):
    """Puck inside the hand; joints 0.4-0.7 rad past a limit; a cube floating with the gripper away."""
    out = []
    for _ in range(k):
        s = env.sample_state(rng).copy()
        if env.name == "pusher":
            s[2:4] = s[:2] + rng.uniform(-0.01, 0.01, 2)
        elif env.name == "reacher":
            j = rng.integers(2)
            lo, hi = env.scene["joint_range"][j]
            s[j] = hi + rng.uniform(0.4, 0.7) if rng.random() < 0.5 else lo - rng.uniform(0.4, 0.7)
            s = env._state_from_q(s[:2])[0]
        else:
            s[3:5] = (rng.uniform(0.55, 0.65), rng.uniform(0.06, 0.1))  # the cube in the air, the hand away
            s[:3] = (0.55 if s[3] > 0.6 else 0.65, 0.13, env.scene["grip_range"][1])
        assert not env.is_valid(s)
        out.append(s)
    return np.stack(out)


READ_NOISE = {"reacher": (0.05, 0.05, 0.005, 0.005), "pusher": (0.01,) * 4, "pickplace": (0.01,) * 2 + (0.005,) + (0.01,) * 2}


@pytest.mark.parametrize("name", envs.ENVS)
def test_render_and_compare_accepts_real_frames_and_rejects_empty_and_invalid_ones(all_envs, name):
    env, rng = all_envs[name], np.random.default_rng(0)
    valid, invalid = np.stack([env.sample_state(rng) for _ in range(100)]), hand_made_invalid_states(env, rng, 20)
    judge = dict(model=NoisyReader(env, np.concatenate([valid, invalid]), READ_NOISE[name], rng),
                 error=dict(zip(env.scene["state_names"], READ_NOISE[name])))
    frames = lambda states: np.stack([env.render(s) for s in states])  # noqa: E731
    gap, _, renders, _ = pirig.validity_gap(judge, env, frames(valid[:60]))
    judge.update(tau=float(np.quantile(gap, 0.95)),
                 tau_residual=float(np.quantile(pirig.unexplained(env, frames(valid[:60]), renders), 0.99)) + 3)
    assert pirig.accept_rate(judge, env, frames(valid[60:])) >= 0.9  # held-out real frames
    doubled = []  # two of everything: every moving part of another frame pasted in, read as the first frame's state
    for a, b in zip(frames(valid[60:80]), frames(valid[80:100])):
        shown = np.any([m[0] for m in envs.part_masks(name, b[None]).values()], 0)
        doubled.append(np.where(shown[..., None], b, a))
    judge["model"].table.update({im.tobytes(): s for im, s in zip(doubled, valid[60:80])})
    assert pirig.accept_rate(judge, env, np.stack(doubled)) <= 0.1
    x = vae.as_image_tensor(frames(valid[60:]))  # a VAE's blur does not decide: blurred real frames pass too
    blurred = pirig.gaussian_blur(x.reshape(-1, 1, 84, 84), 1.5).reshape(x.shape)
    judge["model"].table.update({np.asarray(b).tobytes(): s for b, s in zip(blurred, valid[60:])})
    assert pirig.accept_rate(judge, env, blurred) >= 0.9
    assert pirig.accept_rate(judge, env, env.render_empty()[None]) == 0.0  # nothing moving in the image
    assert pirig.accept_rate(judge, env, frames(invalid)) <= 0.1
    parts = list(envs.PARTS[name])  # an image lacking one moving part, read as the whole state
    lacking = np.stack([env.render_without(s, [parts[i % len(parts)]]) for i, s in enumerate(valid[60:80])])
    judge["model"].table.update({im.tobytes(): s for im, s in zip(lacking, valid[60:80])})
    assert pirig.accept_rate(judge, env, lacking) <= 0.1
    x = vae.as_image_tensor(frames(valid))  # a collapsed decoder's image: the mean of many frames, objects faded
    faded = torch.stack([x[rng.choice(len(x), 30, replace=False)].mean(0) for _ in range(20)])
    judge["model"].table.update({np.asarray(f).tobytes(): s for f, s in zip(faded, valid[60:80])})
    assert pirig.accept_rate(judge, env, faded) <= 0.1
    x = vae.as_image_tensor(frames(valid[60:64]))  # a uniform tint changes nothing after the filter
    assert (pirig.band_pass(x) - pirig.band_pass(x + 0.1)).abs().max() < 1e-5


def test_skew_log_p_with_one_sample_is_the_unit_variance_importance_weight():
    torch.manual_seed(0)
    model = vae.BetaVAE(3).eval()
    frames = torch.randint(0, 256, (4, 84, 84, 3), dtype=torch.uint8)
    got = vae.skew_log_p(model, frames, K=1, generator=torch.Generator().manual_seed(5))
    x = vae.as_image_tensor(frames)  # (4, 3, 84, 84) in [0, 1]
    mu, logvar = model.encode_dist(x)
    z = vae.reparameterize(mu, logvar, torch.Generator().manual_seed(5))  # the same draw
    D = torch.distributions
    log_px = D.Normal(model.decode_mean(z), 1.0).log_prob(x).flatten(1).sum(1)
    log_pz = D.Normal(torch.zeros_like(z), 1.0).log_prob(z).sum(1)
    log_qz = D.Normal(mu, (0.5 * logvar).exp()).log_prob(z).sum(1)
    torch.testing.assert_close(got, (log_px + log_pz - log_qz).detach(), rtol=1e-5, atol=0.05)


def test_skew_weights_favour_rare_frames():
    torch.manual_seed(0)
    env = envs.make("pusher")
    common = env.render_goal(np.array([0.0, 0.5, 0.1, 0.65]))
    rare = env.render_goal(np.array([0.2, 0.7, -0.15, 0.55]))
    env.close()
    x = np.stack([common] * 90 + [rare] * 10)  # (100, 84, 84, 3)
    model = pirig.vae.BetaVAE(latent_dim=2)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    rng = np.random.default_rng(0)
    for _ in range(60):
        loss, _ = model.loss({"image": torch.as_tensor(x[rng.choice(100, 32)])})
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    log_p = pirig.vae.skew_log_p(model, x[[0, 95]], K=10).numpy()
    w = pirig.skew_weights(log_p, -1.0)
    assert w[1] > w[0]
    np.testing.assert_allclose(pirig.skew_weights(np.array([0.0, -1.0]), -1.0), [1 / (1 + np.e), np.e / (1 + np.e)])


def test_evaluation_goals_identical_across_methods(tmp_path, shared_cache):
    cfg = tiny_config(cache_dir=shared_cache)
    env = envs.make("reacher")
    g1, im1 = pirig.evaluation_goals(env, cfg)
    g2, im2 = pirig.evaluation_goals(env, dataclasses.replace(cfg, n_candidates=3))
    g3, _ = pirig.evaluation_goals(env, dataclasses.replace(cfg, seed=1))
    env.close()
    np.testing.assert_array_equal(g1, g2)
    np.testing.assert_array_equal(im1, im2)
    assert not np.allclose(g1, g3)
    # and the runs of two methods record the same goals
    finals = [pirig.train("pusher", m, cfg, str(tmp_path / m), log=lambda s: None) for m in ("oracle", "rig")]
    assert finals[0]["eval_goals"] == finals[1]["eval_goals"]


def test_same_seed_gives_identical_metrics(tmp_path, shared_cache):
    cols = []
    for k in range(2):
        pirig.train("reacher", "rig", tiny_config(cache_dir=shared_cache), str(tmp_path / str(k)), log=lambda s: None)
        with open(tmp_path / str(k) / "progress.csv") as f:
            cols.append([{m: r[m] for m in METRICS + ("env_steps",)} for r in csv.DictReader(f)])
    assert cols[0] == cols[1]


# ---------------------------------------------------------------------------------------------- run_all


@pytest.fixture
def tiny_budget(monkeypatch):
    td3 = dict(hidden=(32, 32), batch_size=32, start_steps=50, updates_per_step=0.25)
    monkeypatch.setitem(run_all.BUDGETS, "quick", dict(TINY, epochs=1, td3=td3))


def test_run_all_writes_report_and_skips_finished_runs(tmp_path, tiny_budget, capsys):
    out = str(tmp_path / "res")
    argv = ["--quick", "--envs", "pusher", "--methods", "oracle", "rig", "--workers", "1", "--out", out]
    run_all.main(argv)
    for f in ("report.md", "curves_pusher.png"):
        assert os.path.exists(os.path.join(out, f)), f
    report = open(os.path.join(out, "report.md")).read()
    assert "| RIG | 1 |" in report and "| Oracle | 1 |" in report
    assert "## VAE check" in report and "| RIG | 0 of 1 | " in report  # the collapse guard's column
    assert "0.144" in report  # the paper's RIG pusher object distance beside ours
    assert "`--quick`'s smaller judge" in report and "| quick | pusher | rig |" in report  # the stage table
    assert "1 shared preparations" in report  # pusher's prepare.json
    stamp = os.path.getmtime(os.path.join(out, "pusher", "rig", "seed0", "final.json"))
    capsys.readouterr()
    run_all.main(argv)
    assert "skipping 2 finished run(s)" in capsys.readouterr().out
    assert os.path.getmtime(os.path.join(out, "pusher", "rig", "seed0", "final.json")) == stamp


@pytest.mark.parametrize("df", [1, 2, 5, 9, 10, 11, 20, 50])
def test_t_quantile_matches_integrated_student_t_density(df):
    """P(T <= t_975(df)) = 0.975 for Student's t, by integrating torch.distributions' density."""
    t_q = run_all.t_975(df)
    x = torch.linspace(0.0, t_q, 200_001, dtype=torch.float64)
    pdf = torch.distributions.StudentT(torch.tensor(float(df), dtype=torch.float64)).log_prob(x).exp()
    cdf = 0.5 + torch.trapezoid(pdf, x).item()  # symmetric about 0
    assert abs(cdf - 0.975) < 2e-5, (df, t_q, cdf)


def test_shards_cover_every_run_once():
    runs = run_all.plan(envs.ENVS, pirig.METHODS, [0, 1, 2])
    for n in (1, 2, 4, 7, 50):
        parts = [run_all.shard(runs, i, n) for i in range(n)]
        flat = [r for p in parts for r in p]
        assert sorted(flat) == sorted(runs) and len(flat) == len(runs) == 45


@pytest.mark.parametrize("argv, needle", [
    (["--envs", "hopper"], "invalid choice: 'hopper' (choose from 'reacher', 'pusher', 'pickplace')"),
    (["--methods", "her"], "invalid choice: 'her' (choose from 'pirig', 'rig', 'skewfit', 'ccrig', 'oracle', 'pz_goals'"),
    (["--shard", "3/2"], "--shard takes i/n"),
    (["--shard", "x"], "--shard takes i/n"),
])
def test_bad_arguments_exit_with_one_line(argv, needle, capsys):
    with pytest.raises(SystemExit) as e:
        run_all.parse_args(argv)
    assert e.value.code != 0
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err and "Traceback" not in err


def test_every_budget_but_quick_runs_three_seeds_by_default():
    assert [run_all.parse_args(a).seeds for a in ([], ["--budget", "medium"], ["--quick"])] == [[0, 1, 2]] * 2 + [[0]]
    assert run_all.parse_args(["--budget", "medium", "--seeds", "4"]).seeds == [4]


def test_report_only_on_another_folder(tmp_path):
    # a hand-made finished run in a fresh folder: the report reads plain files only
    d = tmp_path / "elsewhere" / "reacher" / "oracle" / "seed3"
    d.mkdir(parents=True)
    rows = [dict(epoch=e, env_steps=100 * e, object_distance=0.1 / e, hand_distance=0.1 / e, vae_distance="nan",
                 image_distance=1.0, success=0.0, steps_per_s=1.0, wall_s=1.0) for e in (1, 2)]
    pirig.write_csv_atomic(str(d / "progress.csv"), rows)
    (d / "final.json").write_text(json.dumps(dict(rows[-1], env="reacher", method="oracle", seed=3, vae_distance=float("nan"),
                                                  goal_validity_rate=None, regressor_error=None, wall_s=5.0)))
    run_all.main(["--report-only", "--out", str(tmp_path / "elsewhere")])
    report = (tmp_path / "elsewhere" / "report.md").read_text()
    assert "| Oracle | 1 |" in report and "0.050" in report
    assert "The job: 1 runs, 5 s of wall time" in report  # the wall time of final.json
    assert "| custom | 5-5 |" in report  # a final.json without its config: no budget's name


def test_report_lists_judges_not_moved_reference_and_paired_ablations(tmp_path):
    # hand-made finished runs: RIG never moves the puck, PI-RIG does, one ablation is 0.02 m worse per seed
    def run(name, method, seed, obj, moved, real_accept=0.95):
        rows = [dict(epoch=1, env_steps=100, object_distance=obj, hand_distance=0.1, vae_distance=1.0,
                     image_distance=1.0, success=0.0, moved=moved, not_moved_distance=0.10 + 0.01 * seed,
                     steps_per_s=1.0, wall_s=1.0)]
        d = tmp_path / "pusher" / name / f"seed{seed}"
        d.mkdir(parents=True)
        pirig.write_csv_atomic(str(d / "progress.csv"), rows)
        (d / "final.json").write_text(json.dumps(dict(
            rows[-1], env="pusher", method=method, seed=seed, goal_validity_rate=0.5, recon_accept=0.8,
            judge_real_accept=real_accept, judge_empty_accept=0.0, judge_tau=2.0, regressor_error=dict(puck_x=0.003))))
    for seed in (0, 1, 2):
        run("rig", "rig", seed, 0.10 + 0.01 * seed, 0.0, real_accept=0.9 + 0.01 * seed)
        run("pirig", "pirig", seed, 0.03 + 0.001 * seed, 1.0)
        run("pz_goals", "pirig", seed, 0.05 + 0.001 * seed, 1.0)
    for d in tmp_path.glob("pusher/*/seed*"):  # every run of one code version but PI-RIG's seed 1
        final = json.loads((d / "final.json").read_text())
        final["code"] = dict(hash="aaaaaaaaaaaa" if "pirig/seed1" not in str(d) else "bbbbbbbbbbbb", commit=None)
        (d / "final.json").write_text(json.dumps(final))
    bad = tmp_path / "pusher" / "rig" / "seed7"  # a run cut off while writing: its final.json truncated
    bad.mkdir()
    shutil.copy(tmp_path / "pusher" / "rig" / "seed0" / "progress.csv", bad)
    (bad / "final.json").write_text('{"env": "pusher", "method": "ri')
    run_all.main(["--report-only", "--out", str(tmp_path)])
    report = (tmp_path / "report.md").read_text()
    assert "| PI-RIG † | 3 |" in report and "| RIG | 3 |" in report  # the truncated run is not in the table
    assert "**Runs of 2 code versions are in this folder**" in report and "| bbbbbbbbbbbb | pusher/pirig/seed1 |" in report
    assert "judge of seed 0: accepts 0.90" in report and "judge of seed 2: accepts 0.92" in report
    assert "| *not moved* (object left at its start) | 3 | | | 0.110 ± 0.025 |" in report
    assert "Never moved the object: RIG " in report
    row = next(line for line in report.splitlines() if line.startswith("| pz_goals | 3 |"))
    assert "| 0.051 ± 0.002 | 0.020 ± 0.000 |" in row  # mean, then the paired difference (exactly 0.02)


def test_report_and_rejudge_name_and_skip_a_broken_run_without_a_traceback(tmp_path, capsys):
    d = tmp_path / "pusher" / "rig" / "seed0"
    d.mkdir(parents=True)
    rows = [dict(epoch=1, env_steps=100, object_distance=0.1, hand_distance=0.1, vae_distance=1.0, image_distance=1.0,
                 success=0.0, steps_per_s=1.0, wall_s=1.0)]
    pirig.write_csv_atomic(str(d / "progress.csv"), rows)
    (d / "final.json").write_text(json.dumps(dict(rows[-1], env="pusher", method="rig", seed=0,
                                                  config=dataclasses.asdict(tiny_config()))))
    torch.save(dict(model=collections.OrderedDict(), hook=PointReach), d / "vae.pt")  # pickles a class: not plain
    run_all.main(["--rejudge", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert f"skipping {d}" in out and "UnpicklingError" in out and "Traceback" not in out
    assert "| RIG | 1 |" in (tmp_path / "report.md").read_text()  # the report still has it


# ------------------------------------------------------------------ coursework
# Each exercise of published/COURSEWORK.md is a patch; for the "write this function" ones the named
# test is the student's check (it passes on this code and must fail once the patch is applied); the
# experiments (None) print a figure instead, so here they only have to apply.
COURSEWORK_CHECKS = {"rk4_euler": "rk4_global", "stop_gradient": "stops_gradient_to_decoder", "sir_top1": "sir_draw",
                     "fk_elbow": "layout_and_keypoints and reacher", "no_energy": "energy_term",
                     "no_reachability": "eq11_P_makes", "her_off": None}


def _pytest_in(folder, select):
    """`pytest -k select` on the test file copied into folder, started -> its process (returncode 1: a test failed)."""
    return subprocess.Popen([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "-k", select,
                             "test_pirig.py"], cwd=folder, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_every_coursework_patch_applies_and_flips_its_check(tmp_path):
    here = os.path.dirname(os.path.abspath(__file__))
    folder = os.path.join(here, "published", "coursework")
    assert sorted(f[:-6] for f in os.listdir(folder) if f.endswith(".patch")) == sorted(COURSEWORK_CHECKS)

    def copy_code(name):
        os.mkdir(tmp_path / name)
        for f in os.listdir(here):
            if f.endswith(".py"):
                shutil.copy(os.path.join(here, f), tmp_path / name)
        return tmp_path / name

    checks = [c for c in COURSEWORK_CHECKS.values() if c]
    runs = {"unpatched": _pytest_in(copy_code("unpatched"), " or ".join(f"({c})" for c in checks))}  # all pass here
    for name, check in COURSEWORK_CHECKS.items():  # all at once: the suite's own process leaves a core idle
        copy, patch = copy_code(name), os.path.join(folder, f"{name}.patch")
        subprocess.run(["git", "apply", "--check", patch], cwd=copy, check=True)
        if check:
            subprocess.run(["git", "apply", patch], cwd=copy, check=True)
            runs[name] = _pytest_in(copy, check)
    assert runs.pop("unpatched").wait() == 0
    for name, run in runs.items():
        assert run.wait() == 1, f"{name}.patch leaves its check ({COURSEWORK_CHECKS[name]}) passing"


def test_prepare_clock_keeps_per_stage_the_job_that_made_it(tmp_path):
    # two shards prepared one (env, seed): one made the data and the judge, the other waited, then fitted the beta-VAE
    path = str(tmp_path / "prepare.json")
    maker = dict(stages=dict(data=dict(wall_s=9.0, cpu_s=8.5), judge=dict(wall_s=60.0, cpu_s=59.0),
                             other=dict(wall_s=0.1)), peak_rss_mb=700.0)
    waiter = dict(stages=dict(data=dict(wall_s=9.5, cpu_s=0.1), vae_fit=dict(wall_s=30.0, cpu_s=29.0),
                              judge=dict(wall_s=40.0, cpu_s=0.2)), peak_rss_mb=900.0)
    for clock in (maker, waiter):
        run_all.record_prepare(path, clock)
    merged = json.loads(open(path).read())
    assert merged["stages"] == dict(data=maker["stages"]["data"], judge=maker["stages"]["judge"],
                                    vae_fit=waiter["stages"]["vae_fit"], other=maker["stages"]["other"])
    assert merged["peak_rss_mb"] == 900.0 and run_all.cpu_seconds(merged) == 8.5 + 59.0 + 29.0


def test_stage_clock_adds_up_per_stage_and_each_run_reports_its_own_peak_memory():
    clock = pirig.StageClock()
    with clock("a"):
        big = np.ones(400_000_000 // 8)  # 400 MB touched
        time.sleep(0.05)
    with clock("a"):
        time.sleep(0.05)  # wall time, no CPU
    del big
    first = clock.summary()
    assert first["stages"]["a"]["wall_s"] >= 0.1 and first["stages"]["a"]["cpu_s"] < first["stages"]["a"]["wall_s"]
    second = pirig.StageClock().summary()  # the next run in this process: its peak, not the first's
    assert first["peak_rss_mb"] - second["peak_rss_mb"] > 300
