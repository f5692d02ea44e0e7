"""Tests of the continuous-control scripts: algorithms/td3.py, td3_sc.py, sf.py, sf_sc.py.

Every script runs as a user would run it (`python algorithms/X.py ...`, cwd = repo root, no PYTHONPATH), at tiny
sizes, once per drift kind; the runs are shared by the checks below through a module-level cache.
"""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from util import ROOT, load_script, user_env

SCRIPTS = ("td3", "td3_sc", "sf", "sf_sc")
DRIFTS = ("periodic", "nonperiodic", "ou", "none")
K = 9
TINY = ["--env-id", "cheetah", "--total-timesteps", "2000", "--learning-starts", "500", "--batch-size", "32",
        "--hidden-dim", "32", "--buffer-size", "5000", "--eval-frequency", "1000", "--eval-episodes", "1",
        "--drift-period", "4000", "--episodes-per-change", "1", "--no-progress", "--seed", "3"]
SUMMARY_KEYS = {"status", "error", "final_eval_return", "auc", "sps", "wall_time_s", "global_step", "physics_errors",
                "args", "eval_steps", "eval_returns"}
BASE_TAGS = {"charts/episodic_return", "charts/episodic_length", "charts/SPS", "drift/value", "eval/episodic_return",
             "eval/auc", "losses/qf1_loss", "losses/qf2_loss", "losses/qf_loss", "losses/actor_loss",
             "losses/qf1_values"}
SF_TAGS = {"losses/reward_loss", "sf/w_norm"}
SC_TAGS = {f"consolidation/u{k}_distance" for k in range(2, K + 1)}


def run_script(script, args, runs_dir, cwd=ROOT):
    """Run <script>.py as a user would: `python algorithms/<script>.py` from the repo root, or `python <script>.py`
    from `cwd`, where it was copied; returns (CompletedProcess, list of run folders)."""
    path = f"algorithms/{script}.py" if cwd == ROOT else f"{script}.py"
    proc = subprocess.run([sys.executable, path, *args, "--runs-dir", str(runs_dir)], cwd=cwd, env=user_env(),
                          capture_output=True, text=True, timeout=300)
    return proc, sorted(Path(runs_dir).glob("*")) if Path(runs_dir).exists() else []


_RUNS = {}


def tiny_run(script, drift, tmp_path_factory, extra=()):
    """One tiny run per (script, drift, extra), cached for the module."""
    key = (script, drift, tuple(extra))
    if key not in _RUNS:
        runs_dir = tmp_path_factory.mktemp(f"{script}_{drift}")
        proc, run_dirs = run_script(script, [*TINY, "--drift", drift, *extra], runs_dir)
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert len(run_dirs) == 1, run_dirs
        _RUNS[key] = (proc, run_dirs[0], json.loads((run_dirs[0] / "summary.json").read_text()))
    return _RUNS[key]


def scalars(run_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [e.value for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


# ---------------------------------------------------------------------------------------------------------------
# Smoke runs: every script under every drift kind
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("drift", DRIFTS)
@pytest.mark.parametrize("script", SCRIPTS)
def test_smoke_run(script, drift, tmp_path_factory):
    extra = ["--save-model"] if script.endswith("_sc") and drift == "periodic" else []
    _, run_dir, summary = tiny_run(script, drift, tmp_path_factory, extra)
    assert SUMMARY_KEYS <= set(summary)
    assert summary["status"] == "ok" and summary["error"] is None
    assert summary["global_step"] == 2000 and summary["eval_steps"] == [1000, 2000]
    numbers = [summary[k] for k in ("final_eval_return", "auc", "sps", "wall_time_s")] + summary["eval_returns"]
    assert all(isinstance(x, float) and math.isfinite(x) for x in numbers), numbers
    assert summary["physics_errors"] == 0
    assert summary["args"]["drift"] == drift and summary["args"]["env_id"] == "cheetah"

    tags = scalars(run_dir)
    expected = BASE_TAGS | (SF_TAGS if script.startswith("sf") else set()) | (SC_TAGS if "_sc" in script else set())
    assert expected <= set(tags), expected - set(tags)
    assert not any(tag.startswith("consolidation/") for tag in tags) or "_sc" in script
    assert all(math.isfinite(v) for values in tags.values() for v in values)
    assert tags["eval/episodic_return"] == pytest.approx(summary["eval_returns"])
    assert tags["eval/auc"][-1] == pytest.approx(summary["auc"])
    assert summary["auc"] == pytest.approx(0.5 * 1000 * sum(summary["eval_returns"]))  # trapezoid, two points
    drift_values = tags["drift/value"]
    if drift == "none":
        assert set(drift_values) == {1.0}
    else:
        assert len(set(drift_values)) > 1 and all(0.2 - 1e-6 <= v <= 1.8 + 1e-6 for v in drift_values)
    if "_sc" in script:  # slow variables separate from u_1 once learning starts
        assert tags[f"consolidation/u{K}_distance"][-1] > 0


@pytest.mark.parametrize("script", ["td3", "sf_sc"])
def test_same_seed_same_numbers(script, tmp_path_factory):
    _, _, first = tiny_run(script, "periodic", tmp_path_factory,
                           ["--save-model"] if script.endswith("_sc") else [])
    runs_dir = tmp_path_factory.mktemp(f"{script}_again")
    proc, run_dirs = run_script(script, [*TINY, "--drift", "periodic"], runs_dir)
    assert proc.returncode == 0, proc.stderr[-3000:]
    second = json.loads((run_dirs[0] / "summary.json").read_text())
    for key in ("final_eval_return", "auc", "eval_returns", "eval_steps"):
        assert first[key] == second[key], key


# ---------------------------------------------------------------------------------------------------------------
# Bad input and failures
# ---------------------------------------------------------------------------------------------------------------
def test_unknown_env_id_lists_valid_ids(tmp_path):
    proc, run_dirs = run_script("sf_sc", ["--env-id", "cheetahh", "--total-timesteps", "10"], tmp_path / "runs")
    assert proc.returncode != 0
    assert "unknown env id 'cheetahh'" in proc.stderr
    assert all(name in proc.stderr for name in ("cheetah", "humanoid", "walker-walk", "cheetah-run"))
    assert run_dirs == []  # refused before any work


@pytest.mark.parametrize("script", ["td3", "sf"])
def test_negative_budget_refused_before_any_work(script, tmp_path):
    proc, run_dirs = run_script(script, ["--env-id", "cheetah", "--total-timesteps=-5"], tmp_path / "runs")
    assert proc.returncode != 0
    assert "--total-timesteps must be > 0" in proc.stderr
    assert run_dirs == []


@pytest.mark.parametrize("script", ["td3_sc", "sf_sc"])
def test_one_consolidation_variable_refused(script, tmp_path):
    proc, run_dirs = run_script(script, ["--env-id", "cheetah", "--num-consolidation-variables", "1"], tmp_path / "r")
    assert proc.returncode != 0 and "--num-consolidation-variables must be >= 2" in proc.stderr
    assert run_dirs == []


@pytest.mark.parametrize("script", ["td3", "sf"])
def test_failed_run_still_writes_summary(script, tmp_path):
    """An absurd learning rate makes the losses non-finite: the run stops, exits non-zero, and says why."""
    args = [*TINY, "--total-timesteps", "1500", "--drift", "periodic", "--learning-rate", "1e30"]
    proc, run_dirs = run_script(script, args, tmp_path / "runs")
    assert proc.returncode != 0
    summary = json.loads((run_dirs[0] / "summary.json").read_text())
    assert summary["status"] == "failed" and "non-finite" in summary["error"]
    assert SUMMARY_KEYS <= set(summary) and summary["global_step"] < 1500


# ---------------------------------------------------------------------------------------------------------------
# Pieces: n-step returns, Q = psi . w, what SC consolidates (the sibling diff is in test_siblings.py)
# ---------------------------------------------------------------------------------------------------------------
class _Indices:
    """Stands in for the buffer's generator so that sample() returns chosen indices."""

    def __init__(self, idx):
        self.idx = np.asarray(idx)

    def integers(self, low, high, size):
        assert size == len(self.idx) and self.idx.max() < high
        return self.idx


def nstep(rb, idx):
    rb.rng = _Indices(idx)
    d = rb.sample(len(idx))
    return d["returns"], d["next_obs"][:, 0], d["discounts"]


def test_nstep_returns_by_hand():
    ReplayBuffer = load_script("td3").ReplayBuffer
    g = 0.5
    rb = ReplayBuffer(size=10, obs_dim=1, act_dim=1, n_step=3, gamma=g, seed=0)
    # episode A: entries 0-1, truncated at 1; B: 2-4, terminal at 4; C: 5-6, still running (6 is the newest)
    steps = [(1, False, False), (2, False, True), (4, False, False), (8, False, False), (16, True, False),
             (32, False, False), (64, False, False)]
    for i, (reward, terminated, truncated) in enumerate(steps):
        rb.add([i], [100 + i], [0.0], reward, terminated, truncated)
    returns, next_obs, discounts = nstep(rb, range(7))
    np.testing.assert_allclose(returns, [1 + g * 2, 2, 4 + g * 8 + g**2 * 16, 8 + g * 16, 16, 32 + g * 64, 64])
    np.testing.assert_array_equal(next_obs, [101, 101, 104, 104, 104, 106, 106])  # truncation: its stored next_obs
    np.testing.assert_allclose(discounts, [g**2, g, 0, 0, 0, g**2, g])  # terminal: no bootstrap; gamma^k used
    # one-step fields (sf.py's reward loss): the sampled step's own reward and next observation
    d = rb.sample(7)
    np.testing.assert_array_equal(d["rewards"], [s[0] for s in steps])
    np.testing.assert_array_equal(d["next_obs_1"][:, 0], 100 + np.arange(7))

    # full n-step windows, and the ring: after wrapping, the newest entry (the write head - 1) stops the sum and
    # the oldest entries are never read as if they followed it
    for i in range(7, 13):  # entries 7..9 then 0..2 (overwritten), one long episode
        rb.add([i], [100 + i], [0.0], 1.0, False, False)
    returns, next_obs, discounts = nstep(rb, [7, 8, 9, 1, 2, 3])
    np.testing.assert_allclose(returns, [1 + g + g**2] * 3 + [1 + g, 1, 8 + g * 16])
    np.testing.assert_array_equal(next_obs, [109, 110, 111, 112, 112, 104])  # 8 -> 9 -> 0 wraps; 2 is the newest
    np.testing.assert_allclose(discounts, [g**3, g**3, g**3, g**2, g, 0])
    assert len(rb) == 10


def test_buffer_and_loop_code_shared():
    """td3.py and sf.py share the buffer, the actor, the evaluation and the summary code."""
    import inspect

    td3, sf = load_script("td3"), load_script("sf")
    for name in ("ReplayBuffer", "Actor", "evaluate", "write_summary", "soft_update", "paper_budget"):
        assert inspect.getsource(getattr(td3, name)) == inspect.getsource(getattr(sf, name)), name


def test_q_is_psi_dot_w():
    sf = load_script("sf")
    torch.manual_seed(0)
    net = sf.SFNetwork(obs_dim=5, act_dim=2, sf_dim=10, hidden_dim=16)
    x, a, w = torch.randn(4, 5), torch.rand(4, 2) * 2 - 1, torch.randn(10)
    q1, q2 = net(x, a, w)
    h = net.feature_task(torch.cat([x, (w / w.norm()).expand(4, -1), a], 1))
    torch.testing.assert_close(net.features(x, w / w.norm(), a), h)
    torch.testing.assert_close(q1, net.heads[0](h) @ w)
    torch.testing.assert_close(q2, net.heads[1](h) @ w)
    # h sees only the direction of w, Q uses the raw w: doubling w doubles Q
    torch.testing.assert_close(net(x, a, 2 * w)[0], 2 * q1)
    # target heads on the live feature net's h
    target = [torch.nn.Linear(10, 10), torch.nn.Linear(10, 10)]
    torch.testing.assert_close(net(x, a, w, target)[1], target[1](h) @ w)
    phi = torch.nn.functional.normalize(h, dim=1)
    torch.testing.assert_close(phi.norm(dim=1), torch.ones(4))


@pytest.mark.parametrize("script,side", [("sf_sc", ["sf"]), ("td3_sc", ["qf1", "qf2"])])
def test_sc_consolidates_exactly_the_right_params(script, side, tmp_path_factory):
    """SF+SC: the feature-task net and both SF heads, not the actor, not w; TD3+SC: both critics."""
    _, run_dir, _ = tiny_run(script, "periodic", tmp_path_factory, ["--save-model"])
    model = torch.load(run_dir / f"{script}.pt", weights_only=True)
    u = model["consolidation"]["u"]
    live = torch.cat([p.reshape(-1) for name in side for p in model[name].values()])
    assert u.shape == (K, live.numel())
    torch.testing.assert_close(u[0], live, rtol=0, atol=0)  # row 0 is the live parameters, nothing else
    assert not torch.equal(u[0], u[-1])  # and the chain did move
    if script == "sf_sc":
        assert set(model) == {"actor", "sf", "w", "consolidation"}
        assert {k.split(".")[0] for k in model["sf"]} == {"feature_task", "heads"}


def test_script_runs_when_copied_next_to_the_shared_modules(tmp_path):
    """The design promise: copy one script with envs.py and consolidation.py anywhere and run it there."""
    import shutil

    for path in (ROOT / "algorithms" / "sf_sc.py", ROOT / "envs.py", ROOT / "consolidation.py"):
        shutil.copy(path, tmp_path)
    args = [*TINY, "--total-timesteps", "1000", "--eval-frequency", "1000"]  # later flags win in tyro
    proc, (run_dir,) = run_script("sf_sc", args, tmp_path / "runs", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((run_dir / "summary.json").read_text())["status"] == "ok"
