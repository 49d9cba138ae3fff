"""The 16 URLB tasks: the interface contract, and each custom reward against its formula.

Truths are computed here from physics quantities (masses, positions, inertias, the state we
set), never by calling the reward code under test.
"""

from __future__ import annotations

import itertools
import json
import math

import dm_env
import numpy as np
import pytest

import selfref.envs as envs
from selfref.errors import ConfigError

# --- closed forms of dm_control's `rewards.tolerance` for the sigmoids used here -------------


def gaussian_tol(x: float, lower: float, upper: float, margin: float) -> float:
    """Gaussian sigmoid with value 0.1 at the margin: 0.1 ** (distance / margin) ** 2."""
    if lower <= x <= upper:
        return 1.0
    d = (lower - x if x < lower else x - upper) / margin
    return 0.1 ** (d * d)


def linear_tol(x: float, lower: float, margin: float, value_at_margin: float) -> float:
    """Linear sigmoid for bounds (lower, inf)."""
    if x >= lower:
        return 1.0
    return max(0.0, 1.0 - (lower - x) / margin * (1.0 - value_at_margin))


def run_zero_episode(env: envs.Env) -> int:
    ts, steps = env.reset(), 0
    zero = np.zeros(env.action_dim)
    while not ts.last():
        ts = env.step(zero)
        steps += 1
    return steps


# --- registry ---------------------------------------------------------------------------------


def test_registry() -> None:
    assert envs.DOMAINS == ("walker", "quadruped", "jaco", "point_mass_maze")
    assert len(envs.ALL_TASKS) == len(set(envs.ALL_TASKS)) == 16
    for domain in envs.DOMAINS:
        assert len(envs.TASKS[domain]) == 4
        assert envs.PRIMAL_TASK[domain] in envs.TASKS[domain]
        for task in envs.TASKS[domain]:
            assert envs.domain_of(task) == domain
    assert envs.domain_of("walker_run") == "walker"
    assert envs.domain_of("point_mass_maze_reach_top_left") == "point_mass_maze"
    assert envs.PRIMAL_TASK == {
        "walker": "walker_stand",
        "quadruped": "quadruped_walk",
        "jaco": "jaco_reach_top_left",
        "point_mass_maze": "point_mass_maze_reach_top_left",
    }


@pytest.mark.parametrize("bad", ["walker_fly", "walker", "point_mass_reach_top_left", ""])
def test_unknown_task_is_a_one_line_config_error(bad: str) -> None:
    for call in (lambda: envs.make(bad, 0), lambda: envs.domain_of(bad)):
        with pytest.raises(ConfigError) as info:
            call()
        message = str(info.value)
        assert "\n" not in message
        assert repr(bad) in message
        assert all(task in message for task in envs.ALL_TASKS)


def test_bad_action_repeat() -> None:
    with pytest.raises(ConfigError, match="action_repeat"):
        envs.make("walker_stand", 0, action_repeat=0)


# --- the contract, for every task --------------------------------------------------------------

DIMS = {"walker": (24, 6), "quadruped": (78, 12), "jaco": (55, 9), "point_mass_maze": (4, 2)}


@pytest.mark.parametrize("task", envs.ALL_TASKS)
def test_task_contract(task: str) -> None:
    obs_dim, action_dim = DIMS[envs.domain_of(task)]
    env = envs.make(task, seed=1)
    assert (env.obs_dim, env.action_dim, env.task_name, env.action_repeat) == (
        obs_dim,
        action_dim,
        task,
        1,
    )
    obs_spec, act_spec = env.observation_spec(), env.action_spec()
    assert obs_spec.shape == (obs_dim,) and obs_spec.dtype == np.float32
    assert isinstance(act_spec, dm_env.specs.BoundedArray)
    assert act_spec.shape == (action_dim,) and act_spec.dtype == np.float32
    np.testing.assert_array_equal(act_spec.minimum, -1.0)
    np.testing.assert_array_equal(act_spec.maximum, 1.0)

    ts = env.reset()
    assert isinstance(ts, envs.TimeStep) and ts.first() and not ts.last()
    assert (ts.reward, ts.discount) == (0.0, 1.0)
    first_obs = ts.observation
    rng = np.random.default_rng(0)
    # float32 and float64 actions are both accepted
    actions = [rng.uniform(-1, 1, action_dim).astype(dtype) for dtype in [np.float32, float] * 3]
    trajectory = [first_obs]
    for action in actions:
        ts = env.step(action)
        assert ts.step_type == dm_env.StepType.MID
        assert isinstance(ts.reward, float) and 0.0 <= ts.reward <= 1.0
        assert ts.discount == 1.0
        trajectory.append(ts.observation)
    for obs in trajectory:
        assert obs.shape == (obs_dim,) and obs.dtype == np.float32
        assert np.all(np.isfinite(obs))

    same = envs.make(task, seed=1)
    replay = [same.reset().observation] + [same.step(a).observation for a in actions]
    for a, b in zip(trajectory, replay, strict=True):
        np.testing.assert_array_equal(a, b)
    other = envs.make(task, seed=2).reset().observation
    assert not np.array_equal(first_obs, other), "all 16 tasks randomise their initial state"


def test_timestep_is_immutable() -> None:
    ts = envs.make("point_mass_maze_reach_top_left", 0).reset()
    with pytest.raises(AttributeError):
        ts.reward = 1.0  # type: ignore[misc]


def test_wrong_action_shape_is_rejected() -> None:
    env = envs.make("walker_stand", 0)
    env.reset()
    with pytest.raises(ValueError, match="action shape"):
        env.step(np.zeros(5))


def test_actions_are_rescaled_to_the_actuator_ranges() -> None:
    env = envs.make("quadruped_walk", 0)  # asymmetric ranges: lift -1..1.1, extend -0.8..0.8
    env.reset()
    low, high = env.physics.model.actuator_ctrlrange.T
    for action, expected in ((-1.0, low), (1.0, high), (0.0, (low + high) / 2), (3.0, high)):
        env.step(np.full(env.action_dim, action))
        np.testing.assert_allclose(env.physics.data.ctrl, expected, atol=1e-12)


@pytest.mark.parametrize(
    ("task", "length"),
    [
        ("walker_flip", 1000),
        ("quadruped_jump", 1000),
        ("jaco_reach_top_left", 250),
        ("point_mass_maze_reach_bottom_right", 1000),
    ],
)
def test_episode_length(task: str, length: int) -> None:
    assert run_zero_episode(envs.make(task, 0)) == length


def test_action_repeat_sums_rewards_and_halves_the_episode() -> None:
    single = envs.make("walker_walk", 3)
    double = envs.make("walker_walk", 3, action_repeat=2)
    single.reset()
    double.reset()
    rng = np.random.default_rng(1)
    for _ in range(10):
        action = rng.uniform(-1, 1, single.action_dim)
        first, second = single.step(action), single.step(action)
        ts = double.step(action)
        assert ts.reward == pytest.approx(first.reward + second.reward, abs=1e-9)
        assert ts.discount == 1.0
        np.testing.assert_array_equal(ts.observation, second.observation)
    assert run_zero_episode(double) == 500
    assert run_zero_episode(envs.make("jaco_reach_top_right", 0, action_repeat=2)) == 125


@pytest.mark.parametrize(
    "task", ["walker_flip", "jaco_reach_bottom_left", "point_mass_maze_reach_top_left"]
)
def test_rng_state_round_trip_resets_identically(task: str) -> None:
    env = envs.make(task, 7)
    env.reset()
    state = json.loads(json.dumps(env.get_rng_state()))  # plain primitives only
    first = env.reset().observation
    second = env.reset().observation
    assert not np.array_equal(first, second)
    env.set_rng_state(state)
    np.testing.assert_array_equal(env.reset().observation, first)
    resumed = envs.make(task, 123)  # a fresh env restored from the state resets the same way
    resumed.set_rng_state(state)
    np.testing.assert_array_equal(resumed.reset().observation, first)


@pytest.mark.parametrize(
    "task",
    ["walker_run", "quadruped_walk", "jaco_reach_top_left", "point_mass_maze_reach_top_left"],
)
def test_mid_episode_state_continues_the_episode_bit_for_bit(task: str) -> None:
    """A stop signal's checkpoint: a fresh env (another seed) given the physics state and the
    RNG state mid-episode steps exactly as the original, to the episode's end and the next
    reset."""
    actions = np.random.default_rng(0).uniform(-1, 1, (1000, envs.make(task, 0).action_dim))
    env = envs.make(task, 3, action_repeat=2)
    env.reset()
    for action in actions[:37]:
        env.step(action)
    state, rng = env.get_state(), env.get_rng_state()
    resumed = envs.make(task, 99, action_repeat=2)
    resumed.set_state(state)
    resumed.set_rng_state(rng)
    t = 37
    while True:
        a, b = env.step(actions[t]), resumed.step(actions[t])
        assert a.step_type == b.step_type and a.reward == b.reward, t
        np.testing.assert_array_equal(a.observation, b.observation, err_msg=f"step {t}")
        t += 1
        if a.last():
            break
    np.testing.assert_array_equal(env.reset().observation, resumed.reset().observation)


# --- walker_flip --------------------------------------------------------------------------------


def subtree_angular_momentum_y(physics, omega_y: float) -> float:
    """L_y about the walker's centre of mass when every body rotates rigidly at (0, ω, 0) about
    the torso origin (plus any common translation, which carries no momentum about the COM)."""
    model, data = physics.model, physics.data
    bodies = range(1, model.nbody)
    masses = np.array([model.body_mass[i] for i in bodies])
    coms = np.array([data.xipos[i] for i in bodies])
    com = masses @ coms / masses.sum()
    omega = np.array([0.0, omega_y, 0.0])
    pivot = data.xpos[1]
    total = np.zeros(3)
    for m, c, i in zip(masses, coms, bodies, strict=True):
        velocity = np.cross(omega, c - pivot)
        rot = data.ximat[i].reshape(3, 3)
        inertia = rot @ np.diag(model.body_inertia[i]) @ rot.T
        total += m * np.cross(c - com, velocity) + inertia @ omega
    return float(total[1])


@pytest.mark.parametrize(
    ("rootz", "tilt", "omega", "vx"),
    [
        # The walker's moment of inertia about y is ~7.2, so L = 5 near omega = 0.7.
        (0.0, 0.0, 0.0, 0.0),  # standing still: 1/6
        (0.0, 0.0, 0.3, 0.5),  # partial spin, with a translation that adds no momentum
        (0.0, 0.3, 0.6, 0.0),  # tilted torso
        (-0.4, 0.0, 0.4, 1.0),  # crouched: standing term below 1
        (0.0, 0.0, -0.5, 0.0),  # backward spin earns nothing
        (0.0, 0.0, 4.0, 0.0),  # saturated
    ],
)
def test_walker_flip_reward_formula(rootz: float, tilt: float, omega: float, vx: float) -> None:
    env = envs.make("walker_flip", 0)
    env.reset()
    physics = env.physics
    with physics.reset_context():
        physics.named.data.qpos["rootz"] = rootz
        physics.named.data.qpos["rooty"] = tilt
        physics.named.data.qvel["rooty"] = omega
        physics.named.data.qvel["rootx"] = vx
    spin = subtree_angular_momentum_y(physics, omega)
    assert spin == pytest.approx(7.2 * omega, rel=0.05) or omega == 0
    height = physics.named.data.xpos["torso", "z"]
    assert height == pytest.approx(1.3 + rootz, abs=1e-9)  # the torso pivots about its origin
    standing = gaussian_tol(height, 1.2, math.inf, 0.6)
    upright = (1 + math.cos(tilt)) / 2
    move = linear_tol(spin, 5.0, 5.0, 0.0)
    expected = (3 * standing + upright) / 4 * (5 * move + 1) / 6
    assert env.task.get_reward(physics) == pytest.approx(expected, rel=1e-6, abs=1e-9)


# --- quadruped stand / jump ---------------------------------------------------------------------


@pytest.mark.parametrize(("height", "roll"), [(0.6, 0.0), (1.6, 0.0), (0.9, 2.0), (2.5, math.pi)])
def test_quadruped_stand_and_jump_reward_formulas(height: float, roll: float) -> None:
    stand, jump = envs.make("quadruped_stand", 0), envs.make("quadruped_jump", 0)
    for env in (stand, jump):
        env.reset()
        physics = env.physics
        with physics.reset_context():
            physics.data.qpos[:] = 0.0
            physics.named.data.qpos["root"][:3] = (0.0, 0.0, height)
            physics.named.data.qpos["root"][3:] = (math.cos(roll / 2), math.sin(roll / 2), 0, 0)
        bodies = range(1, physics.model.nbody)
        masses = np.array([physics.model.body_mass[i] for i in bodies])
        com_z = masses @ np.array([physics.data.xipos[i][2] for i in bodies]) / masses.sum()
        upright = (1 + math.cos(roll)) / 2  # torso z axis · world z = cos(roll)
        expected = upright if env is stand else upright * linear_tol(com_z, 1.0, 1.0, 0.5)
        assert env.task.get_reward(physics) == pytest.approx(expected, abs=1e-9)


# --- jaco reach ---------------------------------------------------------------------------------

JACO_TARGETS = {
    "jaco_reach_top_left": (-0.09, 0.09),
    "jaco_reach_top_right": (0.09, 0.09),
    "jaco_reach_bottom_left": (-0.09, -0.09),
    "jaco_reach_bottom_right": (0.09, -0.09),
}


@pytest.mark.parametrize("task", list(JACO_TARGETS))
def test_jaco_target_is_placed_on_its_corner(task: str) -> None:
    env = envs.make(task, 0)
    for _ in range(2):
        env.reset()
        site = env.physics.bind(env.task.target_site).xpos
        np.testing.assert_allclose(site[:2], JACO_TARGETS[task], atol=5e-3)
        assert abs(site[2]) < 0.01  # on the table


def test_jaco_reward_is_one_at_the_target_and_falls_with_distance() -> None:
    env = envs.make("jaco_reach_top_left", 0)
    env.reset()
    physics, task = env.physics, env.task
    hand = physics.bind(task.hand.tool_center_point).xpos.copy()
    direction = np.array([1.0, 2.0, -2.0]) / 3.0
    rewards = []
    for distance in (0.0, 0.03, 0.05, 0.06, 0.08, 0.1, 0.15, 0.3):
        task.prop.set_pose(physics, position=hand + distance * direction)
        physics.forward()
        reward = task.get_reward(physics)
        assert reward == pytest.approx(gaussian_tol(distance, 0.0, 0.05, 0.05), abs=1e-7)
        rewards.append(reward)
    assert rewards[0] == pytest.approx(1.0)
    assert all(a >= b for a, b in itertools.pairwise(rewards))
    assert rewards[-1] < 1e-6


# --- point_mass_maze ----------------------------------------------------------------------------

MAZE_TARGETS = {
    "point_mass_maze_reach_top_left": (-0.15, 0.15),
    "point_mass_maze_reach_top_right": (0.15, 0.15),
    "point_mass_maze_reach_bottom_left": (-0.15, -0.15),
    "point_mass_maze_reach_bottom_right": (0.15, -0.15),
}


def place_mass(env: envs.Env, xy: tuple[float, float]) -> None:
    with env.physics.reset_context():
        env.physics.named.data.qpos[["root_x", "root_y"]] = xy
        env.physics.named.data.qvel[["root_x", "root_y"]] = 0.0


@pytest.mark.parametrize("task", list(MAZE_TARGETS))
def test_maze_reward_formula(task: str) -> None:
    env = envs.make(task, 0)
    env.reset()
    target = np.array(MAZE_TARGETS[task])
    place_mass(env, tuple(target))
    assert env.step(np.zeros(2)).reward == pytest.approx(1.0, abs=1e-9)
    place_mass(env, tuple(target))
    action = np.array([0.5, -0.5])
    control = np.mean(1 - action**2)  # quadratic tolerance, margin 1, 0 at the margin
    assert env.step(action).reward == pytest.approx((control + 4) / 5, abs=1e-4)
    place_mass(env, tuple(target + np.array([0.0225, 0.0])))  # half a radius outside the target
    assert env.step(np.zeros(2)).reward == pytest.approx(0.1**0.25, abs=1e-6)
    place_mass(env, tuple(-target))  # the opposite room
    assert env.step(np.zeros(2)).reward < 1e-12


def test_maze_walls_block_and_gaps_let_through() -> None:
    env = envs.make("point_mass_maze_reach_bottom_left", 0)
    env.reset()

    def push(start: tuple[float, float], action: tuple[float, float], steps: int) -> np.ndarray:
        place_mass(env, start)
        return np.array([env.step(np.array(action)).observation[:2] for _ in range(steps)])

    # Against the bar along x (y = 0, |x| <= 0.18): the mass stays above its top face.
    path = push((-0.1, 0.1), (0.0, -1.0), 300)
    assert path[:, 1].min() > 0.02 and path[-1, 1] < 0.04  # reached the bar, never crossed
    # Against the bar along y (x = 0, |y| <= 0.18): the mass stays left of its face.
    path = push((-0.1, 0.1), (1.0, 0.0), 300)
    assert path[:, 0].max() < -0.02 and path[-1, 0] > -0.04
    # Through the 0.12-wide gaps at the arena's edges the same pushes go into the next room.
    assert push((-0.25, 0.1), (0.0, -1.0), 300)[-1, 1] < -0.15
    assert push((-0.1, 0.25), (1.0, 0.0), 300)[-1, 0] > 0.15


def test_maze_start_is_uniform_in_the_top_left_box() -> None:
    starts = []
    for seed in range(10):
        env = envs.make("point_mass_maze_reach_top_left", seed)
        for _ in range(20):
            obs = env.reset().observation
            np.testing.assert_array_equal(obs[2:], 0.0)
            starts.append(obs[:2])
    starts = np.array(starts)
    assert np.all(starts[:, 0] >= -0.29) and np.all(starts[:, 0] <= -0.15)
    assert np.all(starts[:, 1] >= 0.15) and np.all(starts[:, 1] <= 0.29)
    assert len(np.unique(starts, axis=0)) == len(starts)
    assert np.ptp(starts[:, 0]) > 0.1 and np.ptp(starts[:, 1]) > 0.1  # covers the box
