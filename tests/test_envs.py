"""envs.py: drift processes, drifting-mass bodies, slippery four rooms (SPEC sections 1-3)."""

import math
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs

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


def test_mass_never_compounds_and_changes_only_every_10_episodes(body):
    from dm_control import suite

    fresh = suite.load(body.domain, body.task_name).physics.model  # nominal values from a model nobody touched
    model = body.unwrapped.physics.model
    scales = []
    _, info = body.reset(seed=0)
    for episode in range(30):
        if episode:
            _, info = body.reset()
        for _ in range(400):  # 30 episodes of 400 steps: global step 12,000 spans more than half a period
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
    env = envs.make_env("fourrooms", drift="none", seed=0)
    env.drift = envs.make_drift("none", 0.0, 0.45, seed=0, value=0.3)
    env.reset(seed=None)
    slips = [env.step(0)[4]["executed_action"] != 0 for _ in range(1500)]
    assert np.mean(slips) == pytest.approx(0.3, abs=0.04)
    env.close()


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


# ---------------------------------------------------------------------------------------------------------
# bad input and headless defaults
# ---------------------------------------------------------------------------------------------------------
def test_bad_input_is_refused_with_the_valid_choices():
    with pytest.raises(ValueError, match="valid: cheetah, walker, quadruped, humanoid, fourrooms, acrobot-swingup"):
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


def run_python(code, **env_vars):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL",
                                                             "PYGLET_HEADLESS")}
    env.update(env_vars)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True,
                          check=True).stdout.split()


def test_headless_defaults_are_set_unless_the_user_chose():
    show = "import envs, os; print(os.environ['MUJOCO_GL'], os.environ['PYGLET_HEADLESS'])"
    assert run_python(show) == ["egl", "true"]
    assert run_python(show, MUJOCO_GL="osmesa") == ["osmesa", "true"]
    assert run_python("import envs, os; print(os.environ.get('MUJOCO_GL', 'unset'))", DISPLAY=":0") == ["unset"]
    assert run_python("import pyglet, envs; print(pyglet.options['headless'])") == ["True"]
