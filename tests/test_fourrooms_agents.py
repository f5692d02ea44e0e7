"""Tests for the four-rooms agents: algorithms/dqn.py, dqn_sc.py, dqn_sf.py, dqn_sf_sc.py (SPEC sections 3, 4, 7).

The pixel replay memory (each frame stored once, n-step returns computed at sampling) is checked against an
independent reference built from the episode log, across terminal and truncated episode ends and the circular
wrap; the scripts themselves run as a user runs them (`python algorithms/X.py ...`, no PYTHONPATH) at tiny sizes.
"""
import inspect
import json
import math
import subprocess
import sys

import numpy as np
import pytest
from util import ROOT, load_script, user_env

SCRIPTS = ("dqn", "dqn_sc", "dqn_sf", "dqn_sf_sc")
K = 9  # default number of consolidation variables


@pytest.fixture(scope="module")
def dqn():
    return load_script("dqn")


# ----------------------------------------------------------------------------------------------------------
# Replay memory
# ----------------------------------------------------------------------------------------------------------
def frame(i):
    """A 2-byte observation that names its frame: frame ids stay readable after sampling."""
    return np.array([i // 256, i % 256], dtype=np.uint8)


def frame_id(obs):
    return obs[..., 0].astype(np.int64) * 256 + obs[..., 1]


class Recorder:
    """Feeds a ReplayBuffer and keeps the plain episode log for the reference."""

    def __init__(self, rb):
        self.rb, self.next_id, self.episodes = rb, 0, []  # episodes: dict(frames, rewards, actions, terminated)

    def new_frame(self):
        self.next_id += 1
        return self.next_id - 1

    def start(self):
        i = self.new_frame()
        self.episodes.append(dict(frames=[i], rewards=[], actions=[], terminated=False, ended=False))
        self.rb.start_episode(frame(i))

    def step(self, reward, terminated=False, truncated=False, action=None):
        episode = self.episodes[-1]
        i = self.new_frame()
        action = len(episode["rewards"]) % 4 if action is None else action
        episode["frames"].append(i)
        episode["rewards"].append(reward)
        episode["actions"].append(action)
        episode["terminated"], episode["ended"] = terminated, terminated or truncated
        self.rb.add(action, reward, frame(i), terminated, truncated)

    def reference(self, n, gamma, oldest_frame):
        """frame id of S_t -> (A_t, R_{t+1}, id of S_{t+1}, n-step return, id of S_{t+k}, discount), for every
        transition still in memory whose k-step window is complete."""
        ref = {}
        for episode in self.episodes:
            frames, rewards = episode["frames"], episode["rewards"]
            for t in range(len(rewards)):
                k = min(n, len(rewards) - t)
                if not episode["ended"] and t + n > len(rewards):
                    continue  # the window runs past the newest frame
                if frames[t] < oldest_frame:
                    continue  # overwritten
                g = sum(gamma**j * rewards[t + j] for j in range(k))
                terminal = episode["terminated"] and t + k == len(rewards)
                ref[frames[t]] = (episode["actions"][t], rewards[t], frames[t + 1], g, frames[t + k],
                                  0.0 if terminal else gamma**k)
        return ref


def check_samples(rb, rec, n, gamma, draws=400):
    ref = rec.reference(n, gamma, oldest_frame=rec.next_id - rb.capacity)
    batch = rb.sample(draws)
    ids = frame_id(batch.observations)
    assert set(ids.tolist()) <= set(ref), "sampled a slot that is an episode end, overwritten or incomplete"
    for j, i in enumerate(ids.tolist()):
        action, reward, next_id, g, boot_id, discount = ref[i]
        assert batch.actions[j] == action and batch.rewards[j] == pytest.approx(reward)
        assert frame_id(batch.next_observations[j]) == next_id  # the frame actually observed next
        assert batch.returns[j] == pytest.approx(g, rel=1e-5, abs=1e-6)
        assert frame_id(batch.bootstrap_observations[j]) == boot_id
        assert batch.discounts[j] == pytest.approx(discount, rel=1e-6)
    # the sampleable set is exactly the reference set (valid mask over every slot)
    size = min(rb.frames_written, rb.capacity)
    valid = rb._windows(np.arange(size))[2]
    assert set(frame_id(rb.frames[:size][valid]).tolist()) == set(ref)
    return ref


def test_replay_buffer_is_the_same_code_in_all_four_scripts(dqn):
    source = inspect.getsource(dqn.ReplayBuffer) + inspect.getsource(dqn.Batch)
    for name in SCRIPTS[1:]:
        other = load_script(name)
        assert inspect.getsource(other.ReplayBuffer) + inspect.getsource(other.Batch) == source, name


def test_n_step_return_hand_computed(dqn):
    # gamma 0.9, n 3; episode A: rewards 1, 0, 2, 5 then terminal; episode B: rewards 1, 1 then truncated.
    rb = dqn.ReplayBuffer(64, (2,), n_step=3, gamma=0.9, rng=np.random.default_rng(0))
    rec = Recorder(rb)
    rec.start()  # frame 0
    for r, term in ((1.0, False), (0.0, False), (2.0, False), (5.0, True)):
        rec.step(r, terminated=term)  # frames 1..4, frame 4 the final observation
    rec.start()  # frame 5: the reset observation in its own slot
    rec.step(1.0)
    rec.step(1.0, truncated=True)  # frames 6, 7
    rec.start()  # frame 8, the episode running now
    ref = check_samples(rb, rec, n=3, gamma=0.9)
    assert ref[0][3] == pytest.approx(1 + 0.9 * 0 + 0.81 * 2) and ref[0][4:] == (3, pytest.approx(0.729))
    assert ref[1][3] == pytest.approx(0 + 0.9 * 2 + 0.81 * 5) and ref[1][4:] == (4, 0.0)  # terminal: no bootstrap
    assert ref[3][3] == pytest.approx(5.0) and ref[3][4:] == (4, 0.0)
    assert ref[5][3] == pytest.approx(1.9) and ref[5][4:] == (7, pytest.approx(0.81))  # truncated: bootstrap, 0.9^2
    assert ref[6][3] == pytest.approx(1.0) and ref[6][4:] == (7, pytest.approx(0.9))
    assert set(ref) == {0, 1, 2, 3, 5, 6}  # never 4 or 7 (episode ends) nor 8 (no step yet)
    # the buffer itself, on these exact numbers
    batch = rb.sample(200)
    first = frame_id(batch.observations) == 0
    assert first.any() and np.allclose(batch.returns[first], 2.62) and np.allclose(batch.discounts[first], 0.729)
    assert (frame_id(batch.next_observations[frame_id(batch.observations) == 3]) == 4).all()  # final obs, not 5


def test_window_is_not_sampled_until_written(dqn):
    rb = dqn.ReplayBuffer(32, (2,), n_step=4, gamma=0.99, rng=np.random.default_rng(0))
    rec = Recorder(rb)
    rec.start()
    for _ in range(3):
        rec.step(0.5)
    with pytest.raises(RuntimeError, match="no complete n-step window"):
        rb.sample(4)  # frames 0..3 written, a 4-step window needs frame 4
    rec.step(0.5)
    assert set(frame_id(rb.sample(50).observations).tolist()) == {0}
    rec.step(0.5, truncated=True)  # the end: every step of the episode has a complete (shorter) window
    rec.start()
    assert set(frame_id(rb.sample(300).observations).tolist()) == {0, 1, 2, 3, 4}
    check_samples(rb, rec, n=4, gamma=0.99)


@pytest.mark.parametrize("capacity", [13, 20, 37])
def test_random_episodes_across_circular_wrap(dqn, capacity):
    """Many short episodes (terminal and truncated, some of length 1) through a small memory: after every few
    steps each sample matches the reference, never an invalid slot, also right after the head wrapped."""
    n, gamma = 5, 0.8
    rng = np.random.default_rng(capacity)
    rb = dqn.ReplayBuffer(capacity, (2,), n_step=n, gamma=gamma, rng=np.random.default_rng(1))
    rec = Recorder(rb)
    rec.start()
    for step in range(600):
        end = rng.random()
        rec.step(float(rng.integers(-1, 2)), terminated=end < 0.08, truncated=0.08 <= end < 0.16)
        if rec.episodes[-1]["ended"]:
            rec.start()
        if step > 2 * n and step % 7 == 0:
            try:
                check_samples(rb, rec, n, gamma, draws=64)
            except RuntimeError:  # nothing complete in memory yet is allowed only if the reference agrees
                assert not rec.reference(n, gamma, rec.next_id - capacity)
    assert rb.frames_written > 10 * capacity


def test_capacity_must_exceed_the_window(dqn):
    with pytest.raises(ValueError):
        dqn.ReplayBuffer(5, (2,), n_step=4, gamma=0.9, rng=np.random.default_rng(0))


def test_add_needs_an_open_episode(dqn):
    rb = dqn.ReplayBuffer(16, (2,), n_step=2, gamma=0.9, rng=np.random.default_rng(0))
    with pytest.raises(RuntimeError):
        rb.add(0, 0.0, frame(1), False, False)
    rb.start_episode(frame(0))
    with pytest.raises(RuntimeError):
        rb.start_episode(frame(1))


# ----------------------------------------------------------------------------------------------------------
# Schedules and metrics
# ----------------------------------------------------------------------------------------------------------
def test_epsilon_schedule(dqn):
    values = [dqn.linear_schedule(1.0, 0.1, 1_000_000, t) for t in (0, 250_000, 500_000, 1_000_000, 3_000_000)]
    assert values == pytest.approx([1.0, 0.775, 0.55, 0.1, 0.1])


def test_steps_to_threshold(dqn):
    steps = [100, 200, 300, 400, 500, 600, 700, 800]
    lengths = [3000, 900, 800, 1200, 1500, 999, 500, 4000]
    completed = [1, 1, 1, 1, 1, 0, 2, 1]
    # segments of 200: evals at 200 and 400 open segments 1 and 2; eval 600 (no completed episode) does not count
    assert dqn.steps_to_threshold(steps, lengths, completed, 200, 4, 1000) == [None, 0, None, 100]


# ----------------------------------------------------------------------------------------------------------
# The scripts, run as a user runs them
# ----------------------------------------------------------------------------------------------------------
TINY = ["--total-timesteps", "400", "--steps-per-task", "200", "--learning-starts", "50", "--train-frequency", "2",
        "--batch-size", "8", "--buffer-size", "1000", "--eval-frequency", "200", "--eval-steps", "50",
        "--obs-size", "16", "--no-progress"]  # 175 updates: losses are logged every 100
SUMMARY_KEYS = {"status", "error", "final_eval_return", "auc", "sps", "wall_time_s", "global_step", "physics_errors",
                "args", "eval_steps", "eval_returns", "eval_lengths", "steps_to_threshold"}


def expected_tags(name):
    tags = {"charts/episodic_return", "charts/episodic_length", "charts/SPS", "charts/epsilon", "charts/task",
            "losses/td_loss", "losses/q_values", "drift/value", "eval/episodic_return", "eval/episodic_length",
            "eval/auc"}
    if "sf" in name:
        tags |= {"losses/reward_loss", "sf/w_norm"}
    if name.endswith("sc"):
        tags |= {f"consolidation/u{k}_distance" for k in range(2, K + 1)}
    return tags


def start(name, cwd, *extra):
    cwd.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen([sys.executable, str(ROOT / "algorithms" / f"{name}.py"), *TINY, *extra], cwd=cwd,
                            env=user_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finish(process, timeout=300):
    output, _ = process.communicate(timeout=timeout)
    return process.returncode, output


def read_run(cwd):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (run,) = (cwd / "runs").iterdir()
    summary = json.loads((run / "summary.json").read_text())
    events = EventAccumulator(str(run), size_guidance={"scalars": 0})
    events.Reload()
    scalars = {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}
    return summary, scalars


DRIFTS = ("periodic", "nonperiodic", "ou", "none")
DETERMINISM = "dqn_sf_sc"  # the script run twice with one seed (the most moving parts)
_finished = {}  # (script, run) -> (summary, scalars), shared by the smoke and determinism tests


def run_side_by_side(name, tmp_path, runs):
    """Start every run of `runs` ({run: extra flags}) at once, wait, return {run: (summary, scalars)}."""
    processes = {run: start(name, tmp_path / run, *extra) for run, extra in runs.items()}
    for run, process in processes.items():
        rc, output = finish(process)
        assert rc == 0, f"{name} {' '.join(runs[run])} failed:\n{output[-3000:]}"
        _finished[name, run] = read_run(tmp_path / run)
    return {run: _finished[name, run] for run in runs}


@pytest.mark.parametrize("name", SCRIPTS)
def test_smoke_run_every_drift(name, tmp_path):
    """Each drift kind, the runs side by side: exit 0, every TB scalar and summary key present and finite,
    and the task schedule visible in charts/task (task 1 for steps <= 200, task 2 after)."""
    runs = {drift: ("--drift", drift) for drift in DRIFTS}
    if name == DETERMINISM:
        runs["periodic_again"] = ("--drift", "periodic")  # for test_same_seed_same_numbers
    for drift, (summary, scalars) in run_side_by_side(name, tmp_path, runs).items():
        drift = drift.replace("_again", "")
        assert SUMMARY_KEYS <= set(summary), SUMMARY_KEYS - set(summary)
        assert summary["status"] == "ok" and summary["error"] is None and summary["physics_errors"] == 0
        assert summary["global_step"] == 400 and summary["eval_steps"] == [200, 400]
        assert summary["args"]["drift"] == drift
        for key in ("final_eval_return", "auc", "sps", "wall_time_s"):
            assert math.isfinite(summary[key]), (key, summary[key])
        assert all(map(math.isfinite, summary["eval_returns"] + summary["eval_lengths"]))
        assert len(summary["steps_to_threshold"]) == 4
        missing = expected_tags(name) - set(scalars)
        assert not missing, f"{name} --drift {drift}: missing TB scalars {sorted(missing)}"
        for tag, values in scalars.items():
            assert values and all(math.isfinite(v) for _, v in values), tag
        task = dict(scalars["charts/task"])
        assert {task[s] for s in task if s <= 200} == {1} and {task[s] for s in task if 200 < s <= 400} == {2}
        slip = [v for _, v in scalars["drift/value"]]
        assert all(0 <= p <= 0.45 for p in slip) and (drift != "none" or set(slip) == {0.0})


def test_same_seed_same_numbers(tmp_path):
    """dqn_sf_sc.py twice with one seed: identical summary numbers and identical loss curves (the two runs
    of the smoke test, or two new ones when this test runs alone)."""
    if (DETERMINISM, "periodic_again") not in _finished:
        run_side_by_side(DETERMINISM, tmp_path, {"periodic": ("--drift", "periodic"),
                                                 "periodic_again": ("--drift", "periodic")})
    (s1, t1), (s2, t2) = _finished[DETERMINISM, "periodic"], _finished[DETERMINISM, "periodic_again"]
    for key in ("final_eval_return", "auc", "eval_returns", "eval_lengths", "eval_steps", "steps_to_threshold"):
        assert s1[key] == s2[key], key
    for tag in ("losses/td_loss", "losses/reward_loss", "losses/q_values", "sf/w_norm", "consolidation/u9_distance",
                "charts/episodic_return", "drift/value"):
        assert t1[tag] == t2[tag], tag


def test_invalid_flag_fails_before_any_work(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "algorithms" / "dqn.py"), "--drift", "sideways"],
                            cwd=tmp_path, env=user_env(), capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "valid: periodic, nonperiodic, ou, none" in result.stderr
    assert not (tmp_path / "runs").exists()
