"""envs.py: drift processes, drifting-mass bodies, slippery four rooms (paper Appendices E-F; docs/envs.md)."""

import io
import math
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import envs
from util import ROOT, user_env

KINDS = ("periodic", "nonperiodic", "ou")
FAST = {"periodic": dict(period=5000), "nonperiodic": dict(period=5000), "ou": dict(theta=1e-3, sigma=3e-2)}


def path(drift, steps, every=1):
    return np.array([drift.value(t) for t in range(0, steps, every)])


# ---------------------------------------------------------------------------------------------------------
# drift processes
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_drift_stays_in_bounds(kind):
    values = path(envs.make_drift(kind, 0.2, 1.8, seed=0, **FAST[kind], **({} if kind == "ou" else {"noise_std": 0.3})),
                  60_000)
    assert values.min() >= 0.2 and values.max() <= 1.8
    assert values.max() - values.min() > 0.8  # it does move across the range


def test_periodic_peaks_land_where_the_sine_says():
    period, phase = 40_000, 0.3
    drift = envs.make_drift("periodic", -1.0, 3.0, seed=0, period=period, phase=phase, noise_std=0.0)
    values = path(drift, 3 * period)
    peaks = [int(np.argmax(values[k * period:(k + 1) * period])) + k * period for k in range(3)]
    # 2 pi t / P + phase = pi / 2 (mod 2 pi)  =>  t = (pi / 2 - phase) P / (2 pi) + k P
    expected = [round((math.pi / 2 - phase) * period / (2 * math.pi)) + k * period for k in range(3)]
    assert peaks == expected
    assert values.max() == pytest.approx(3.0) and values.min() == pytest.approx(-1.0)


def test_periodic_noise_has_the_stated_std():
    drift = envs.make_drift("periodic", 0.0, 1.0, seed=3, period=1e12, phase=0.0, noise_std=0.05)  # sine ~ 0.5
    assert np.std(path(drift, 20_000) - 0.5) == pytest.approx(0.05, rel=0.05)


def test_nonperiodic_half_periods_vary_and_match_the_zero_crossings():
    period = 2000
    drift = envs.make_drift("nonperiodic", 0.0, 1.0, seed=1, period=period, noise_std=0.0)
    values = path(drift, 40_000)
    halves = np.array(drift.half_periods[:-1])
    assert halves.std() > 0.2 * halves.mean()  # redrawn, not one period (0.8 z spread)
    assert abs(halves.mean() - period / 2) < 0.3 * period / 2
    # the noiseless sine crosses 0.5 once per half-cycle: crossings are the cumulative half-periods
    # (t = 0 sits exactly on 0.5, so start from t = 1; the carried remainder shifts starts by < 1 step each)
    crossings = np.flatnonzero(np.diff(np.sign(values[1:] - 0.5)) != 0) + 2
    starts = np.cumsum(halves)
    assert len(crossings) >= len(starts) - 1
    np.testing.assert_allclose(crossings[: len(starts) - 1], starts[:-1], atol=len(starts) + 1)


def test_ou_reverts_to_mu_exactly_without_noise():
    theta, mu, u0 = 1e-3, 0.25, 0.9
    drift = envs.make_drift("ou", 0.0, 1.0, seed=0, theta=theta, sigma=0.0, mu=mu, u0=u0)
    for t in (0, 1, 10, 1000, 5000):
        assert drift.value(t) == pytest.approx(mu + (u0 - mu) * (1 - theta) ** t, rel=1e-9)


def test_ou_long_run_mean_and_spread():
    theta, sigma, mu = 1e-3, 5e-3, 0.4  # stationary std 0.11: the clip at 0 and 1 barely matters
    values = path(envs.make_drift("ou", 0.0, 1.0, seed=0, theta=theta, sigma=sigma, mu=mu, u0=0.95), 400_000)
    assert values[:500].mean() > 0.7  # starts far away, then reverts (time constant 1 / theta = 1000 steps)
    assert values[5000:].mean() == pytest.approx(mu, abs=0.03)
    assert values[5000:].std() == pytest.approx(sigma / math.sqrt(2 * theta), rel=0.25)


@pytest.mark.parametrize("kind", KINDS)
def test_value_does_not_depend_on_how_often_it_was_queried(kind):
    params = dict(period=30_000) if kind != "ou" else dict(theta=1e-4, sigma=1e-2)
    dense, sparse = (envs.make_drift(kind, 0.2, 1.8, seed=5, **params) for _ in range(2))
    every_step = path(dense, 100_001)[::10_000]
    every_10k = path(sparse, 100_001, every=10_000)
    np.testing.assert_array_equal(every_step, every_10k)


@pytest.mark.parametrize("kind", KINDS)
def test_same_seed_same_path_other_seed_other_path(kind):
    a, b, c = (path(envs.make_drift(kind, 0.0, 1.0, seed=s, **FAST[kind]), 20_000, 100) for s in (4, 4, 5))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3


def test_drift_refuses_going_back_in_time_and_bad_params():
    drift = envs.make_drift("ou", 0.0, 1.0, seed=0)
    drift.value(10)
    with pytest.raises(ValueError, match="non-decreasing"):
        drift.value(5)
    with pytest.raises(ValueError, match="valid: periodic, nonperiodic, ou, none"):
        envs.make_drift("sine", 0.0, 1.0, seed=0)
    with pytest.raises(ValueError):
        envs.make_drift("periodic", 1.0, 0.0, seed=0, period=10)
    with pytest.raises(ValueError):
        envs.make_drift("periodic", 0.0, 1.0, seed=0, period=-1)
    assert envs.make_drift("none", 0.0, 1.0, seed=0, value=0.0).value(123) == 0.0


# ---------------------------------------------------------------------------------------------------------
# drifting-mass bodies
# ---------------------------------------------------------------------------------------------------------
BODY_IDS = tuple(envs.BODIES)


@pytest.fixture(scope="module", params=BODY_IDS)
def body(request):
    env = envs.make_env(request.param, drift="periodic", severity="severe", seed=0, period=20_000)
    yield env
    env.close()


def test_suite_task_mapping():
    assert envs.BODIES == {"cheetah": "cheetah-run", "walker": "walker-run", "quadruped": "quadruped-run",
                           "humanoid": "humanoid-walk"}
    env = envs.make_env("walker-walk", drift="none")
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == env.observation_space.shape and info["drift"] == 1.0


@pytest.mark.slow
def test_mass_never_compounds_and_changes_only_every_10_episodes(body):
    from dm_control import suite

    fresh = suite.load(body.domain, body.task_name).physics.model  # nominal values from a model nobody touched
    model = body.unwrapped.physics.model
    scales = []
    _, info = body.reset(seed=0)
    for episode in range(30):
        if episode:
            _, info = body.reset()
        for _ in range(100):  # 30 episodes of 100 steps: three blocks of 10 (scales ~1.0, 1.3, 1.5 at 0, 1000, 2000)
            *_, step_info = body.step(body.action_space.sample())
        assert step_info["drift"] == info["drift"] == body.scale
        scales.append(info["drift"])
        np.testing.assert_allclose(model.body_mass[1:], fresh.body_mass[1:] * body.scale, rtol=1e-12)
        np.testing.assert_allclose(model.body_inertia[1:], fresh.body_inertia[1:] * body.scale, rtol=1e-12)
        assert model.body_mass[0] == fresh.body_mass[0]  # the world body keeps its (zero) mass
    blocks = np.array(scales).reshape(3, 10)
    assert (blocks == blocks[:, :1]).all()  # constant inside a block of 10 episodes
    assert len(set(blocks[:, 0])) == 3  # and a new value at each block start
    assert 0.2 <= min(scales) and max(scales) <= 1.8


def test_mass_scale_follows_the_drift_at_the_block_start(body):
    body.reset(seed=7)
    reference = envs.make_drift("periodic", 0.2, 1.8, seed=7, period=20_000)
    for episode in range(1, 21):
        for _ in range(100):
            body.step(body.action_space.sample())
        _, info = body.reset()
        if episode % 10 == 0:
            assert info["drift"] == reference.value(100 * episode)


@pytest.mark.slow
@pytest.mark.parametrize("scale", [0.2, 1.8])
def test_extremes_of_the_severe_range_simulate_a_full_episode(body, scale):
    body.hold(scale)
    rng = np.random.default_rng(0)
    try:
        for actions in ("random", "bang"):
            body.reset(seed=1)
            errors = body.physics_errors
            for t in range(1000):
                shape = body.action_space.shape
                action = rng.uniform(-1, 1, shape) if actions == "random" else rng.choice([-1.0, 1.0], shape)
                obs, reward, terminated, truncated, info = body.step(action.astype(np.float32))
                assert np.isfinite(obs).all() and np.isfinite(reward)
                assert not terminated and truncated == (t == 999)
            assert body.physics_errors == errors and info["drift"] == scale
    finally:
        body.release()


def test_check_env_passes_for_every_body(body):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unbounded Box observations, like every dm_control task
        check_env(body, skip_render_check=True)


def test_actions_in_minus_one_one_reach_each_actuators_limits(body):
    spec = body.dm_env.action_spec()
    low, high = np.broadcast_to(spec.minimum, spec.shape), np.broadcast_to(spec.maximum, spec.shape)
    assert (body.action_space.low == -1).all() and (body.action_space.high == 1).all()
    ctrl = body.unwrapped.physics.data.ctrl
    body.reset(seed=0)
    for action, limit in ((-1.0, low), (1.0, high)):
        body.step(np.full(body.action_space.shape, action, np.float32))
        np.testing.assert_allclose(ctrl, limit, rtol=1e-12, atol=1e-15)
    action = np.random.default_rng(0).uniform(-1, 1, body.action_space.shape).astype(np.float32)
    body.step(action)
    np.testing.assert_allclose(ctrl, low + (action + 1) * (high - low) / 2, rtol=1e-6, atol=1e-7)  # linear
    if body.domain == "quadruped":
        assert (high - low != 2).any()  # the body whose actuators are not [-1, 1]
    else:
        np.testing.assert_array_equal(ctrl, action)  # cheetah, walker, humanoid: passed on unchanged


def test_physics_error_truncates_instead_of_crashing(monkeypatch):
    from dm_control.rl.control import PhysicsError

    env = envs.make_env("cheetah", drift="none")
    obs, _ = env.reset(seed=0)
    monkeypatch.setattr(env.dm_env, "step", lambda action: (_ for _ in ()).throw(PhysicsError("boom")))
    with pytest.warns(UserWarning, match="PhysicsError"):
        next_obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert (truncated, terminated, reward, env.physics_errors) == (True, False, 0.0, 1)
    np.testing.assert_array_equal(next_obs, obs)  # the last valid observation, never NaN
    assert info["physics_error"]


def test_match_drift_evaluates_under_the_training_value_without_advancing_it():
    train = envs.make_env("cheetah", drift="ou", seed=0, ou_sigma=0.05, ou_theta=1e-3, episodes_per_change=1)
    evaluation = envs.make_env("cheetah", drift="ou", seed=100, ou_sigma=0.05, ou_theta=1e-3, episodes_per_change=1)
    train.reset(seed=0)
    for _ in range(3):
        for _ in range(1000):
            train.step(train.action_space.sample())
        train.reset()
    clock = (train.global_step, train.episode, train.drift.t, train.drift.state)
    state = envs.match_drift(evaluation, train)
    assert state == {"drift": train.scale} and train.scale != 1.0
    for _ in range(3):
        _, info = evaluation.reset()
        for _ in range(50):
            *_, step_info = evaluation.step(evaluation.action_space.sample())
        assert info["drift"] == step_info["drift"] == train.scale
    assert evaluation.unwrapped.physics.model.body_mass[1] == pytest.approx(evaluation.nominal_mass[1] * train.scale)
    assert (train.global_step, train.episode, train.drift.t, train.drift.state) == clock
    assert evaluation.global_step == 0  # a held env has no clock of its own either


def test_reset_with_a_seed_restarts_the_drift_clock_plain_reset_keeps_it():
    env = envs.make_env("cheetah", drift="periodic", seed=0, period=3000, episodes_per_change=1)
    first = []
    for seed_again in (True, False):
        env.reset(seed=3)
        values = []
        for _ in range(3):
            for _ in range(1000):
                env.step(env.action_space.sample())
            values.append(env.reset(seed=3 if seed_again else None)[1]["drift"])
        first.append(values)
    assert len(set(first[0])) == 1  # re-seeded: back to t = 0 each time
    assert len(set(first[1])) == 3  # kept running


# ---------------------------------------------------------------------------------------------------------
# slippery four rooms
# ---------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rooms():
    env = envs.make_env("fourrooms", drift="periodic", severity="severe", seed=0)
    yield env
    env.close()


def walk_into(env, box, task, slip=0.0):
    """Put the agent 1.5 units in front of `box`, facing it, then walk forward until the episode ends."""
    env.hold(slip, task=task)
    env.reset(seed=0)
    env.agent.pos = box.pos + np.array([1.5, 0.0, 0.0])
    env.agent.dir = math.pi  # facing -x, towards the box
    for _ in range(20):
        obs, reward, terminated, truncated, info = env.step(2)  # move forward
        if terminated or truncated:
            return reward, terminated, info
    raise AssertionError("never reached the box")


def test_fourrooms_layout_and_observation(rooms):
    obs, info = rooms.reset(seed=0)
    assert obs.shape == (84, 84, 3) and obs.dtype == np.uint8 and rooms.observation_space.contains(obs)
    assert rooms.action_space.n == 4 and info["task"] == 1
    big = [r for r in rooms.rooms if r.max_x - r.min_x == 6]  # the rest are the doorway passages
    assert sorted((r.min_x, r.max_x, r.min_z, r.max_z) for r in big) == [
        (-7, -1, -7, -1), (-7, -1, 1, 7), (1, 7, -7, -1), (1, 7, 1, 7)]
    np.testing.assert_allclose(rooms.green.pos, [1.5, 0, 1.5])
    np.testing.assert_allclose(rooms.yellow.pos, [-1.5, 0, -1.5])
    headings = set()
    for seed in range(12):
        rooms.reset(seed=seed)
        headings.add(round(math.degrees(rooms.agent.dir)) % 360)
    assert headings <= {0, 90, 180, 270} and len(headings) > 1
    assert rooms.params.get_max("forward_step") == 0.27


@pytest.mark.parametrize("task, green, yellow", [(1, 1.0, -1.0), (2, -1.0, 1.0)])
def test_box_rewards_are_reversed_between_tasks(rooms, task, green, yellow):
    try:
        assert walk_into(rooms, rooms.green, task)[:2] == (green, True)
        reward, terminated, info = walk_into(rooms, rooms.yellow, task)
        assert (reward, terminated, info["task"]) == (yellow, True, task)
    finally:
        rooms.release()


@pytest.mark.parametrize("slip", [0.0, 1.0])
def test_slip_probability_one_always_replaces_zero_never(rooms, slip):
    rooms.hold(slip, task=1)
    try:
        rooms.reset(seed=0)
        chosen = np.random.default_rng(0).integers(0, 4, 400)
        executed = []
        for action in chosen:
            *_, terminated, truncated, info = rooms.step(action)
            executed.append(info["executed_action"])
            assert info["drift"] == slip
            if terminated or truncated:
                rooms.reset()
        executed = np.array(executed)
        if slip == 0.0:
            np.testing.assert_array_equal(executed, chosen)
        else:
            assert (executed != chosen).all()
            for action in range(4):  # the replacement is uniform over the three other actions
                counts = np.bincount(executed[chosen == action], minlength=4)
                assert counts[action] == 0 and counts.min(initial=99, where=np.arange(4) != action) > 10
    finally:
        rooms.release()


def test_slip_rate_follows_the_drifting_probability():
    env = envs.make_env("fourrooms", drift="none", seed=0, obs_size=16)
    env.drift = envs.make_drift("none", 0.0, 0.45, seed=0, value=0.3)
    env.reset(seed=None)
    slips = [env.step(0)[4]["executed_action"] != 0 for _ in range(1500)]
    assert np.mean(slips) == pytest.approx(0.3, abs=0.04)
    env.close()


@pytest.mark.slow
def test_truncation_at_4000_steps(rooms):
    rooms.hold(0.0, task=1)
    try:
        rooms.reset(seed=0)
        for t in range(1, 4001):
            *_, terminated, truncated, _ = rooms.step(0)  # turning on the spot never reaches a box
            assert not terminated and truncated == (t == 4000)
    finally:
        rooms.release()


def test_task_schedule_switches_at_segment_boundaries_and_truncates():
    env = envs.make_env("fourrooms", drift="none", seed=0, tasks=(1, 2, 1), steps_per_task=50)
    _, info = env.reset(seed=0)
    tasks, truncations = [info["task"]], []
    for t in range(1, 161):
        *_, terminated, truncated, info = env.step(0)
        if terminated or truncated:
            truncations.append(t)
            _, info = env.reset()
        tasks.append(info["task"])
    assert truncations == [50, 100]  # the episode running at a switch ends there
    assert tasks[:50] == [1] * 50 and tasks[50:100] == [2] * 50 and tasks[100:] == [1] * 61
    for task, reward in ((1, 1.0), (2, -1.0)):  # the rewards follow the scheduled task
        env.tasks = (task,)
        env.reset()
        env.agent.pos, env.agent.dir = env.green.pos + np.array([1.0, 0.0, 0.0]), math.pi  # facing the green box
        *_, step_reward, terminated, _, info = env.step(2)
        assert (step_reward, terminated, info["task"]) == (reward, True, task)
    env.close()


def test_fourrooms_check_env_and_seeded_determinism(rooms):
    check_env(rooms, skip_render_check=True)

    def rollout(env):
        obs, _ = env.reset(seed=11)
        frames, infos = [obs], []
        for action in [2, 2, 0, 2, 1, 3, 2, 2] * 5:
            obs, *_, info = env.step(action)
            frames.append(obs)
            infos.append((info["executed_action"], info["drift"]))
        return np.array(frames), infos

    one, other = (envs.make_env("fourrooms", drift="periodic", seed=seed, period=50) for seed in (0, 1))
    a, b = rollout(one), rollout(other)  # built with other seeds: reset(seed=11) alone decides
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1] and any(p > 0.2 for _, p in a[1])
    one.close()
    other.close()


def place(env, pos, heading):
    env.agent.pos, env.agent.dir = np.array(pos, dtype=float), heading


@pytest.mark.parametrize("slip", [0.0, 1.0])
def test_move_back_turns_around_then_steps_forward(rooms, slip):
    """The authors' move back (also when a slip executes it): one env step that turns 180 degrees and then
    steps forward, not Miniworld's step backwards facing forward; blocked by a wall, it only turns."""
    rooms.hold(slip, task=1)
    try:
        rooms.reset(seed=0)
        for start, blocked in (([4.0, 0.0, 6.0], False), ([1.0 + rooms.agent.radius + 0.05, 0.0, 6.0], True)):
            for _ in range(100):  # with slip 1, step until a slip executes move back
                place(rooms, start, 0.0)  # facing east (+x); the west wall is behind at x = 1
                count = rooms.step_count
                obs, *_, info = rooms.step(3 if slip == 0.0 else 0)
                if info["executed_action"] == 3:
                    break
            assert rooms.step_count == count + 1
            assert math.cos(rooms.agent.dir) == pytest.approx(-1.0) and rooms.agent.dir_vec[0] == pytest.approx(-1.0)
            expected = np.array(start) + (0.0 if blocked else 0.27) * np.array([-1.0, 0.0, 0.0])
            np.testing.assert_allclose(rooms.agent.pos, expected, atol=1e-12)
            np.testing.assert_array_equal(obs, rooms.render_obs())  # the frame seen after the move
    finally:
        rooms.release()


def test_match_drift_holds_fourrooms_at_the_training_slip_and_task_without_touching_its_draws():
    kw = dict(drift="ou", ou_theta=1e-2, ou_sigma=0.02, tasks=(1, 2), steps_per_task=60, max_episode_steps=25,
              obs_size=16)
    train, twin = (envs.make_env("fourrooms", seed=0, **kw) for _ in range(2))
    evaluation = envs.make_env("fourrooms", seed=100, drift="periodic", max_episode_steps=25, obs_size=16)
    actions = np.random.default_rng(0).integers(0, 4, 200)

    def run(env, actions):
        out = []
        for action in actions:
            *_, reward, terminated, truncated, info = env.step(action)
            out.append((info["executed_action"], info["drift"], info["task"], reward))
            if terminated or truncated:
                env.reset()
        return out

    for env in (train, twin):
        env.reset(seed=0)
    assert run(train, actions[:100]) == run(twin, actions[:100])
    clock = (train.global_step, train.task, train.slip_rng.bit_generator.state)
    state = envs.match_drift(evaluation, train)
    assert state["task"] == 2 and evaluation.scheduled_task() == 1  # training is in its second segment
    for _ in range(2):
        _, info = evaluation.reset()
        assert info["task"] == 2
        for _ in range(30):
            *_, terminated, truncated, step_info = evaluation.step(0)
            assert (step_info["drift"], step_info["task"]) == (state["drift"], 2)
            if terminated or truncated:
                break
    assert evaluation.global_step == 0  # a held env has no clock of its own
    assert (train.global_step, train.task, train.slip_rng.bit_generator.state) == clock
    rest_train, rest_twin = run(train, actions[100:]), run(twin, actions[100:])
    assert rest_train == rest_twin  # the training env's draws did not change
    assert rest_train[0][1] == state["drift"] and 0 < state["drift"] < 0.45  # held at the next step's slip p
    for env in (train, twin, evaluation):
        env.close()


# ---------------------------------------------------------------------------------------------------------
# checkpoints: state_dict / load_state_dict at an episode boundary
# ---------------------------------------------------------------------------------------------------------
def roll(env, episodes):
    """Random-action episodes from env.action_space.sample(), then the reset that starts the next one."""
    record = []
    for _ in range(episodes):
        obs, info = env.reset()
        record.append((obs, info["drift"]))
        done = False
        while not done:
            action = env.action_space.sample()
            obs, reward, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            record.append((action, obs, reward, done, info["drift"], info.get("task"), info.get("executed_action")))
    return record


def assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for u, v in zip(x, y):
            np.testing.assert_array_equal(u, v)


def through_torch_save(state):
    buffer = io.BytesIO()
    torch.save(state, buffer)  # the way a checkpoint stores it
    buffer.seek(0)
    return torch.load(buffer, weights_only=False)


def test_body_state_dict_continues_identically():
    make = lambda seed: envs.make_env("cheetah", drift="ou", seed=seed, ou_theta=1e-3, ou_sigma=0.05,
                                      episodes_per_change=2)
    a, b = make(0), make(5)
    a.reset(seed=1)
    a.action_space.seed(2)
    roll(a, 2)  # two 1000-step episodes: a new mass scale at the next reset
    state = through_torch_save(a.state_dict())
    b.reset(seed=9)
    for _ in range(10):
        b.step(b.action_space.sample())  # b has its own history; loading replaces all of it
    b.load_state_dict(state)
    one, other = roll(a, 2), roll(b, 2)
    assert_same(one, other)
    assert len({step[4] for step in one if len(step) == 7}) == 2  # a new mass scale came with the second episode
    np.testing.assert_array_equal(a.physics.model.body_mass, b.physics.model.body_mass)
    assert (a.global_step, a.episode, a.scale) == (b.global_step, b.episode, b.scale)
    with pytest.raises(ValueError, match="cannot be loaded"):
        envs.make_env("walker-walk").load_state_dict(state)


def test_body_state_dict_mid_episode_continues_the_episode_identically():
    """Ctrl-C checkpoints mid-episode: the loaded env continues the running episode with step(), no reset, to the
    same observations, rewards and episode end (step 1000), and the next episode after it."""
    make = lambda seed: envs.make_env("cheetah", drift="periodic", seed=seed, period=3000, episodes_per_change=1)
    a, b = make(0), make(5)
    a.reset(seed=1)
    actions = np.random.default_rng(0).uniform(-1, 1, (1400, 6)).astype(np.float32)
    for action in actions[:437]:
        a.step(action)
    state = through_torch_save(a.state_dict())
    b.reset(seed=9)
    b.step(actions[0])  # b has its own episode; loading replaces it
    b.load_state_dict(state)
    one, other = [], []
    for env, record in ((a, one), (b, other)):
        for action in actions[437:]:
            obs, reward, terminated, truncated, info = env.step(action)
            record.append((obs, reward, terminated, truncated, info["drift"]))
            if terminated or truncated:
                record.append(env.reset())
    assert_same(one, other)
    assert sum(len(x) == 5 and x[3] for x in one) == 1 and len(one) == 1400 - 437 + 1  # the episode ended at 1000
    np.testing.assert_array_equal(a.physics.get_state(), b.physics.get_state())


@pytest.mark.parametrize("when", ["after episodes", "after construction", "mid-episode"])
def test_fourrooms_state_dict_continues_identically(when):
    make = lambda seed: envs.make_env("fourrooms", drift="periodic", seed=seed, period=60, tasks=(1, 2),
                                      steps_per_task=50, max_episode_steps=20, obs_size=16)
    a, b = make(0), make(5)
    if when != "after construction":
        a.reset(seed=1)
        a.action_space.seed(2)
        roll(a, 3)
        b.reset(seed=4)
        b.step(0)
    if when == "mid-episode":  # Ctrl-C's checkpoint: the running episode continues with step(), no reset
        a.reset()
        for action in (2, 2, 0, 2, 2):
            a.step(action)
    state = through_torch_save(a.state_dict())
    b.load_state_dict(state)
    rest = []
    if when == "mid-episode":
        for env in (a, b):
            record, done = [], False
            while not done:
                action = env.action_space.sample()
                obs, reward, terminated, truncated, info = env.step(action)
                done = terminated or truncated
                record.append((action, obs, reward, done, info["drift"], info["executed_action"]))
            rest.append(record)
        assert_same(*rest)
        assert len(rest[0]) == 20 - 5 or rest[0][-1][3]  # the episode's own length: its step count came along
    one, other = roll(a, 5), roll(b, 5)
    assert_same(one, other)
    assert len({step[4] for step in one if len(step) == 7}) > 10  # the slip probability moves
    a.close()
    b.close()


# ---------------------------------------------------------------------------------------------------------
# bad input and headless defaults
# ---------------------------------------------------------------------------------------------------------
def test_bad_input_is_refused_with_the_valid_choices():
    with pytest.raises(ValueError, match="valid: cheetah, walker, quadruped, humanoid, fourrooms, or any dm_control"):
        envs.make_env("halfcheetah")
    with pytest.raises(ValueError, match="valid: periodic, nonperiodic, ou, none"):
        envs.make_env("cheetah", drift="sine")
    with pytest.raises(ValueError, match="valid: mild, moderate, severe"):
        envs.make_env("cheetah", severity="extreme")
    with pytest.raises(ValueError, match="a_max"):
        envs.make_env("cheetah", a_max=1.0)
    with pytest.raises(ValueError, match="max_slip"):
        envs.make_env("fourrooms", max_slip=1.5)
    with pytest.raises(ValueError, match="unknown override"):
        envs.make_env("cheetah", max_slip=0.3)
    with pytest.raises(ValueError, match="task"):
        envs.make_env("fourrooms", task=3)


def test_severity_ranges():
    for severity, fraction in envs.SEVERITIES.items():
        body = envs.make_env("cheetah", drift="ou", severity=severity)
        assert (body.low, body.high) == pytest.approx((1 - 0.8 * fraction, 1 + 0.8 * fraction))


@pytest.mark.parametrize("env_id, suggestion", [("cheetahh", "cheetah"), ("walker-wlak", "walker-walk"),
                                                 ("four-rooms", "fourrooms"), ("zzz", None)])
def test_unknown_env_id_names_the_short_ids_and_a_close_match(env_id, suggestion):
    with pytest.raises(ValueError) as error:
        envs.check_env_id(env_id)
    message = str(error.value)
    assert "cheetah, walker, quadruped, humanoid, fourrooms, or any dm_control domain-task" in message
    assert message.endswith(f"did you mean {suggestion!r}?") if suggestion else "did you mean" not in message
    assert "acrobot-swingup" not in message and len(message) < 200  # not the 60 suite ids


@pytest.mark.parametrize("env_id", [*BODY_IDS, "fourrooms"])
def test_creating_an_env_prints_no_library_noise(env_id, capfd, caplog, recwarn):
    env = envs.make_env(env_id, **({"obs_size": 16} if env_id == "fourrooms" else {}))
    env.reset(seed=0)
    env.close()
    out, err = capfd.readouterr()
    said = out + err + caplog.text + " ".join(str(w.message) for w in recwarn)
    assert "settotalmass" not in said and "Falling back to num_samples" not in said


def test_headless_default_respects_the_user_and_a_display(monkeypatch):
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL"):
        monkeypatch.delenv(name, raising=False)
    envs.headless_default("MUJOCO_GL", "egl")
    assert os.environ["MUJOCO_GL"] == "egl"
    monkeypatch.setenv("MUJOCO_GL", "osmesa")  # the user's own choice wins
    envs.headless_default("MUJOCO_GL", "egl")
    assert os.environ["MUJOCO_GL"] == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setenv("DISPLAY", ":0")  # a real display: leave the backend to the libraries
    envs.headless_default("MUJOCO_GL", "egl")
    assert "MUJOCO_GL" not in os.environ


def run_python(code, **env_vars):
    """stdout words of `python -c code` in a user's shell without a display or rendering settings."""
    env = {k: v for k, v in user_env().items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL",
                                                             "PYGLET_HEADLESS")}
    env.update(env_vars)
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                          check=True).stdout.split()


@pytest.mark.slow
def test_import_changes_nothing_and_headless_defaults_come_with_the_first_env():
    unchanged = ("import os, sys; before = dict(os.environ); import envs; print(dict(os.environ) == before, "
                 "any(m in sys.modules for m in ('dm_control', 'miniworld', 'pyglet')))")
    assert run_python(unchanged) == ["True", "False"]
    show = "import os; print(os.environ.get('MUJOCO_GL', 'unset'), os.environ.get('PYGLET_HEADLESS', 'unset'))"
    body, rooms = f"import envs; envs.make_env('cheetah'); {show}", f"import envs; envs.make_env('fourrooms'); {show}"
    assert run_python(body) == ["egl", "unset"]  # each library gets its own default, right before its import
    assert run_python(rooms) == ["unset", "true"]
    assert run_python(body, MUJOCO_GL="disabled") == ["disabled", "unset"]  # a user's own setting wins
    display = f"import envs; envs.headless_default('MUJOCO_GL', 'egl'); {show}"
    assert run_python(display, DISPLAY=":0") == ["unset", "unset"]  # so does a real display
    assert run_python("import pyglet, envs; envs.make_env('fourrooms', obs_size=16); "
                      "print(pyglet.options['headless'])") == ["True"]  # pyglet imported first still renders headless
