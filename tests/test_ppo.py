"""Tests of algorithms/ppo.py (docs/ppo.md): GAE with a truncation and a termination by hand, the truncation
bootstrap, the running observation statistics by hand, the run's one drift clock across envs; then tiny runs as a
user runs them (marked slow, shared through a module-level cache), Ctrl-C and resume.
"""
import math
import signal

import numpy as np
import pytest
import torch
from test_continuous import start_and_wait_for_checkpoint, values
from inprocess import Script
from util import assert_same_run, load_script, run_dirs, run_script, scalars, summary

import envs

DRIFTS = ("periodic", "ou")  # each drift process itself: tests/test_envs.py; the other two kinds: test_continuous.py
TINY = ["--env-id", "cheetah", "--num-envs", "2", "--num-steps", "256", "--num-minibatches", "4",
        "--update-epochs", "2", "--hidden-dim", "16", "--total-timesteps", "4608", "--eval-frequency", "3000",
        "--eval-episodes", "1", "--drift-period", "3000", "--episodes-per-change", "1", "--checkpoint-frequency",
        "1000", "--no-progress", "--seed", "3"]
SUMMARY_KEYS = {"status", "error", "final_eval_return", "auc", "sps", "wall_time_s", "eval_time_s", "global_step",
                "env_samples", "n_updates", "device", "losses", "physics_errors", "eval_physics_errors", "args",
                "eval_steps", "eval_returns"}
TAGS = {"charts/episodic_return", "charts/episodic_length", "charts/SPS", "charts/learning_rate", "drift/value",
        "eval/episodic_return", "eval/auc", "losses/value_loss", "losses/policy_loss", "losses/entropy",
        "losses/old_approx_kl", "losses/approx_kl", "losses/clipfrac", "losses/explained_variance"}


@pytest.fixture(scope="module")
def ppo():
    return load_script("ppo")


# ---------------------------------------------------------------------------------------------------------------
# GAE, the truncation bootstrap, the observation statistics, the drift clock: by hand
# ---------------------------------------------------------------------------------------------------------------
def test_gae_by_hand_with_a_truncation_and_a_termination(ppo):
    """Two envs, three steps, gamma 0.5, lambda 0.5. Env 0 truncates at t = 0 (bootstrap from its final obs,
    value F = 10), env 1 terminates at t = 1 (no bootstrap); neither sum crosses its episode end."""
    g, lam = 0.5, 0.5
    r = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    v = torch.tensor([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]])
    last = torch.tensor([0.7, 0.8])  # V(obs after the rollout)
    final = torch.tensor([[10.0, 0.0], [0.0, 99.0], [0.0, 0.0]])  # 99: a termination must not read it
    truncated = torch.tensor([[True, False], [False, False], [False, False]])
    terminated = torch.tensor([[0.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    next_values = ppo.bootstrap_values(v, last, final, truncated)
    adv, ret = ppo.gae(r, v, next_values, terminated, terminated + truncated.float(), g, lam)

    # env 0: t = 2 bootstraps from `last`; t = 1 from V(s_2) = 0.5; t = 0 is truncated: from F, and the sum stops
    d2, d1, d0 = 5 + g * 0.7 - 0.5, 3 + g * 0.5 - 0.3, 1 + g * 10.0 - 0.1
    a2, a1, a0 = d2, d1 + g * lam * d2, d0
    # env 1: t = 2 starts a new episode (from `last`); t = 1 terminates: r - V; t = 0 continues into t = 1
    e2, e1, e0 = 6 + g * 0.8 - 0.6, 4 - 0.4, 2 + g * 0.4 - 0.2
    b2, b1, b0 = e2, e1, e0 + g * lam * e1
    expected = torch.tensor([[a0, b0], [a1, b1], [a2, b2]])
    torch.testing.assert_close(adv, expected)
    torch.testing.assert_close(ret, expected + v)


def test_truncation_bootstraps_from_the_final_observation_not_the_reset_one(ppo):
    """After a truncation the next row holds the value of the next episode's first obs; the bootstrap must take
    the value of the ended episode's final obs instead (CleanRL's script takes neither: it does not bootstrap)."""
    v = torch.tensor([[1.0], [-50.0]])  # row 1: V(reset obs) of the next episode
    truncated = torch.tensor([[True], [False]])
    next_values = ppo.bootstrap_values(v, torch.tensor([2.0]), torch.tensor([[7.0], [0.0]]), truncated)
    assert next_values.tolist() == [[7.0], [2.0]]
    adv, _ = ppo.gae(torch.zeros(2, 1), v, next_values, torch.zeros(2, 1), truncated.float(), 0.9, 0.95)
    assert adv[0, 0].item() == pytest.approx(0.9 * 7.0 - 1.0)  # r + gamma V(final) - V(s), nothing from row 1


class FakeBody:
    """Observation [t] at step t, truncated at t = 2, reset to [100]; records its holds."""

    def __init__(self):
        self.unwrapped, self.t, self.holds = self, 0, []

    def hold(self, drift):
        self.holds.append(drift)

    def state_dict(self):
        return {"t": self.t, "held": self.holds[-1]}

    def reset(self):
        self.t = 100
        return np.array([100.0]), {}

    def step(self, action):
        self.t += 1
        return np.array([float(self.t)]), 1.0, False, self.t == 2, {"drift": 1.0}


def test_env_step_keeps_the_truncated_final_obs_for_the_bootstrap_and_starts_the_next_episode(ppo):
    env = FakeBody()
    out = ppo.env_step(env, np.zeros(1), lambda: 0.7)
    assert out[0].tolist() == [1.0] and out[5] is None and out[6] is None and env.holds == []
    obs, reward, terminated, truncated, _, final, start = ppo.env_step(env, np.zeros(1), lambda: 0.7)
    assert truncated and not terminated and reward == 1.0
    assert final.tolist() == [2.0]  # the ended episode's last obs, not the reset one
    assert obs.tolist() == [100.0]  # the policy goes on from the next episode's first obs
    assert env.holds == [0.7] and start == {"t": 2, "held": 0.7}  # held before the state is taken, then reset


def test_clipped_surrogate_and_clipped_value_loss_by_hand(ppo):
    """Ratios 1.5 and 0.5 with advantages +1 and -2 (clip 0.2): the surrogate takes the pessimistic term of each;
    the value loss the larger of the plain and the clipped error around the rollout's values."""
    torch.manual_seed(0)
    agent = ppo.Agent(3, 2, 8)
    obs, act = torch.randn(2, 3), torch.randn(2, 2)
    with torch.no_grad():
        _, logp, entropy, value = agent.get_action_and_value(obs, act)
    mb = dict(obs=obs, actions=act, logprobs=logp - torch.log(torch.tensor([1.5, 0.5])),
              advantages=torch.tensor([1.0, -2.0]), values=value - torch.tensor([0.5, -0.1]),
              returns=value + torch.tensor([1.0, 1.0]))
    loss, stats = ppo.ppo_loss(agent, mb, 0.2, True, False, 0.01, 0.5)
    pg = 0.5 * (max(-1.0 * 1.5, -1.0 * 1.2) + max(2.0 * 0.5, 2.0 * 0.8))  # = 0.5 (-1.2 + 1.6)
    # sample 0: new value is 0.5 above the old one, clipped to 0.2 above: errors 1.0 and 1.3; sample 1: 0.1 within
    v = 0.5 * 0.5 * (max(1.0**2, 1.3**2) + 1.0**2)
    assert stats["pg_loss"].item() == pytest.approx(pg, abs=1e-5)
    assert stats["v_loss"].item() == pytest.approx(v, abs=1e-5)
    assert stats["clipfrac"].item() == 1.0
    assert loss.item() == pytest.approx(pg - 0.01 * entropy.mean().item() + 0.5 * v, abs=1e-5)
    _, plain = ppo.ppo_loss(agent, mb, 0.2, False, False, 0.01, 0.5)
    assert plain["v_loss"].item() == pytest.approx(0.5 * 0.5 * (1.0 + 1.0), abs=1e-5)


def test_running_observation_statistics_by_hand(ppo):
    """Batches merged exactly into a prior of epsilon samples (mean 0, var 1); normalising clips and freezes."""
    rng = np.random.default_rng(0)
    a, b = rng.normal(3.0, 2.0, (5, 3)), rng.normal(-1.0, 0.5, (2, 3))
    rms = ppo.RunningMeanStd(3, epsilon=0.5)
    rms.update(a)
    rms.update(b)
    data = np.concatenate([a, b])
    n, eps = len(data), 0.5
    mean = data.sum(0) / (eps + n)  # the prior contributes eps samples of mean 0
    m2 = eps * 1.0 + ((data - data.mean(0)) ** 2).sum(0) + data.mean(0) ** 2 * eps * n / (eps + n)
    np.testing.assert_allclose(rms.mean, mean, rtol=1e-12)
    np.testing.assert_allclose(rms.var, m2 / (eps + n), rtol=1e-12)
    assert rms.count == eps + n
    x = np.array([[mean[0], mean[1] + 100.0, mean[2] - 100.0]])
    out = rms.normalize(x, clip=10.0)
    assert out.dtype == np.float32 and abs(out[0, 0]) < 1e-6 and out[0, 1] == 10.0 and out[0, 2] == -10.0
    before = rms.state_dict()
    rms.normalize(x, 10.0)  # evaluation normalises with frozen statistics
    assert all(np.array_equal(before[k], v) for k, v in rms.state_dict().items())
    other = ppo.RunningMeanStd(3)
    other.load_state_dict(before)
    np.testing.assert_array_equal(other.normalize(x, 10.0), out)


def test_every_env_sees_the_mass_a_single_env_run_sees_at_that_sample(ppo):
    """The drift clock counts the samples of all envs. With one env, block_scale is the env's own rule (a new
    scale every 10 episodes, at the reset); with 4 synchronous envs an episode starting at sample t gets the
    scale a single-env run has at sample t."""
    single, one, four = (envs.make_drift("periodic", 0.2, 1.8, 5, period=30_000) for _ in range(3))
    path = {}
    for k in range(60):  # the single env's episode k: samples [1000 k, 1000 (k + 1))
        if k % 10 == 0:  # DriftingBody.reset: a new block of episodes starts here
            scale = single.value(1000 * k)
        path[k] = scale
    for k in range(60):
        assert ppo.block_scale(one, 1000 * k, 10_000) == path[k]
    for k in range(15):  # 4 envs: their k-th episodes start together at sample 4000 k
        assert ppo.block_scale(four, 4000 * k, 10_000) == path[4 * k]


@pytest.mark.parametrize("as_tensor", [False, True])  # --compile keeps the rate a tensor, filled in place
def test_the_learning_rate_is_constant_by_default_and_anneals_with_the_flag(ppo, as_tensor):
    """9 iterations at 3e-4: by default 3e-4 at each; with --anneal-lr 3e-4 (1 - (i - 1) / 9): 3e-4 at the first,
    3e-4 / 9 at the last (CleanRL's schedule)."""
    for anneal, expected in ((False, [3e-4] * 9), (True, [3e-4 * (9 - i) / 9 for i in range(9)])):
        args = ppo.Args(**({"anneal_lr": True} if anneal else {}))
        lr0 = torch.tensor(args.learning_rate) if as_tensor else args.learning_rate
        optimizer = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=lr0, eps=1e-5)
        seen = []
        for iteration in range(1, 10):
            ppo.set_learning_rate(optimizer, args, iteration, 9)
            seen.append(float(optimizer.param_groups[0]["lr"]))
        assert seen == pytest.approx(expected, rel=1e-6), anneal


# ---------------------------------------------------------------------------------------------------------------
# The script, run as a user runs it
# ---------------------------------------------------------------------------------------------------------------
_RUNS = {}


def tiny_run(drift, tmp_path_factory, extra=()):
    """One tiny run per drift kind, cached for the module."""
    key = (drift, tuple(extra))
    if key not in _RUNS:
        proc, dirs = run_script("ppo", [*TINY, "--drift", drift, *extra], tmp_path_factory.mktemp(f"ppo_{drift}"))
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert len(dirs) == 1, dirs
        _RUNS[key] = (proc, dirs[0], summary(dirs[0]))
    return _RUNS[key]


def extra_of(drift):
    return ["--save-model"] if drift == "periodic" else []


@pytest.mark.slow
@pytest.mark.parametrize("drift", DRIFTS)
def test_smoke_run(drift, tmp_path_factory):
    proc, run_dir, s = tiny_run(drift, tmp_path_factory, extra_of(drift))
    assert SUMMARY_KEYS <= set(s)
    assert s["status"] == "ok" and s["error"] is None and s["device"] == "cpu"
    # 9 iterations of 2 x 256 samples; 2 epochs x 4 minibatches each; evaluations at 3000 (mid-rollout), the end
    assert s["global_step"] == s["env_samples"] == 4608 and s["n_updates"] == 72
    assert s["eval_steps"] == [3000, 4608]
    numbers = [s[k] for k in ("final_eval_return", "auc", "sps", "wall_time_s")] + s["eval_returns"]
    assert all(isinstance(x, float) and math.isfinite(x) for x in numbers), numbers
    assert s["physics_errors"] == 0 and s["args"]["drift"] == drift
    assert not (run_dir / "checkpoint.pt").exists()
    assert "Traceback" not in proc.stderr
    first, last = proc.stderr.strip().splitlines()[0], proc.stderr.strip().splitlines()[-1]
    assert first.startswith("ppo: cheetah, drift " + drift + " (severe), seed 3, device cpu, hidden 16, 2 envs x 256")
    assert "4608 samples (9 iterations)" in first and str(run_dir) in first
    assert last.startswith("done: final eval return") and last.endswith(str(run_dir / "summary.json"))

    tags = scalars(run_dir)
    assert TAGS <= set(tags), TAGS - set(tags)
    assert all(math.isfinite(v) for tag in tags for v in values(tags, tag))
    assert set(s["losses"]) == {t for t in TAGS if t.startswith("losses/")}
    assert values(tags, "eval/episodic_return") == pytest.approx(s["eval_returns"])
    assert values(tags, "eval/auc")[-1] == pytest.approx(s["auc"])
    assert [step for step, _ in tags["charts/episodic_length"]] == [2000, 2000, 4000, 4000]  # both envs, together
    assert values(tags, "charts/learning_rate") == pytest.approx([3e-4] * 9)  # constant: --anneal-lr is off

    # the drift clock: episodes start at samples 0, 2000, 4000 (both envs); a block is 1000 samples
    drift_process = envs.make_env("cheetah", drift, "severe", 3, period=3000).unwrapped.drift
    scales = [drift_process.value(t) for t in (0, 2000, 4000)]
    logged = dict(tags["drift/value"])  # at each episode end the ended episode's scale, at each iteration end env 0's
    assert [v for step, v in tags["drift/value"] if step == 2000] == pytest.approx([scales[0]] * 2)
    assert [v for step, v in tags["drift/value"] if step == 4000] == pytest.approx([scales[1]] * 2)
    assert logged[4608] == pytest.approx(scales[2])
    assert len(set(scales)) == 3 and all(0.2 - 1e-6 <= x <= 1.8 + 1e-6 for x in scales)


@pytest.mark.slow
def test_save_model_holds_the_agent_and_the_observation_statistics(tmp_path_factory):
    _, run_dir, _ = tiny_run("periodic", tmp_path_factory, extra_of("periodic"))
    model = torch.load(run_dir / "ppo.pt", weights_only=True)
    assert set(model) == {"agent", "obs_rms"} and "actor_logstd" in model["agent"]
    assert model["obs_rms"]["count"].item() == pytest.approx(1e-4 + 2 * (1 + 4608 // 2))  # every obs the policy acted on


@pytest.mark.slow
def test_ctrl_c_mid_episode_checkpoints_and_resumes_to_the_same_numbers(tmp_path_factory, tmp_path, monkeypatch):
    """Stopped with Ctrl-C at an iteration end in the middle of the envs' episodes, resumed: the same evaluation
    returns, losses and TensorBoard curves as the uninterrupted run (a second same-seed run: determinism too)."""
    _, reference, _ = tiny_run("periodic", tmp_path_factory, extra_of("periodic"))
    import test_continuous
    monkeypatch.setattr(test_continuous, "LONG", [*TINY, "--drift", "periodic", "--save-model"])
    process, run_dir = start_and_wait_for_checkpoint("ppo", tmp_path / "runs")
    process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=120)
    assert process.returncode == 130, output[-3000:]
    assert "Traceback" not in output and "stopping at the end of this iteration" in output
    assert f"resume with: python algorithms/ppo.py --resume {run_dir}" in output
    s = summary(run_dir)
    assert s["status"] == "interrupted" and s["global_step"] % 512 == 0 and s["global_step"] < 4608
    checkpoint = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert 0 < len(checkpoint["episode_actions"][0]) < 1000  # mid-episode: the resume replays it
    assert f"interrupted at step {s['global_step']}; the checkpoint holds step {checkpoint['loop']['global_step']}" \
           in output and checkpoint["loop"]["global_step"] == s["global_step"]
    proc, _ = run_script("ppo", ["--resume", run_dir], tmp_path / "runs")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert_same_run(run_dir, reference)


@pytest.mark.slow
def test_compile_gives_the_plain_numbers(tmp_path_factory):
    """--compile: the update and the rollout's action step under torch.compile. Two iterations (with --anneal-lr,
    the lr annealed once, in place): float rounding differences grow through the on-policy rollouts."""
    short = ["--total-timesteps", "1024", "--anneal-lr"]  # later flags win in tyro
    plain = tiny_run("periodic", tmp_path_factory, short)[2]
    s = tiny_run("periodic", tmp_path_factory, [*short, "--compile"])[2]
    assert s["status"] == "ok" and s["compile_time_s"] > 0 and plain["compile_time_s"] == 0
    assert s["n_updates"] == plain["n_updates"] == 16
    # the policy loss and the KL estimates are small differences of near-equal terms: to 1e-7 absolute
    assert s["losses"] == pytest.approx(plain["losses"], rel=1e-4, abs=1e-7)


def test_bad_input_one_line_exit_2_no_run_folder(tmp_path, monkeypatch, capfd):
    """The script's main block in this process (as test_continuous.py's, whose two process runs check the exit
    status of the process itself)."""
    with pytest.raises(SystemExit) as stopped:
        Script("ppo", monkeypatch).run([*TINY, "--num-minibatches", "3", "--runs-dir", tmp_path / "runs"])
    assert stopped.value.code == 2
    assert capfd.readouterr().err.strip().splitlines() == [
        "error: --num-minibatches (3) must divide --num-envs x --num-steps (512)"]
    assert run_dirs(tmp_path / "runs") == []
