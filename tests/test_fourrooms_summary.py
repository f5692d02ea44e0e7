"""The four-rooms scripts' summary numbers on a run whose evaluation returns are not all zero (a real tiny run's
are: the agent never reaches a box), so that the AUC and steps to threshold are checked against hand values.

The evaluation env is scripted (in-process, the script itself unchanged): at the evaluation after training step
t its episodes last LENGTH[t] steps and end with reward RETURN[t], whatever the agent does."""
import gymnasium as gym
import numpy as np
import pytest
from inprocess import Script
from test_roundtrip import FOURROOMS
from util import run_dirs, scalars, summary

import envs

pytestmark = pytest.mark.slow  # in-process runs of the scripts: seconds each, out of `-m "not slow"`

# evaluations every 30 steps, two task segments of 60 steps
ARGS = ["--total-timesteps", "120", "--steps-per-task", "60", "--learning-starts", "20", "--train-frequency", "4",
        "--batch-size", "4", "--buffer-size", "200", "--eval-frequency", "30", "--eval-steps", "40", "--obs-size",
        "16", "--max-episode-steps", "25", "--checkpoint-frequency", "0", "--good-episode-length", "15",
        "--no-progress"]
RETURN = {30: -0.5, 60: 1.0, 90: 2.0, 120: 1.5}
LENGTH = {30: 5, 60: 8, 90: 20, 120: 10}  # 90: longer than --good-episode-length


class ScriptedEvaluation(gym.Wrapper):
    """Episodes of LENGTH[t] steps ending in reward RETURN[t], t = the training env's step count now."""

    def __init__(self, env, train_env):
        super().__init__(env)
        self.train_env, self.t = train_env, 0

    def reset(self, **kwargs):
        self.t = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, _, _, _, info = self.env.step(action)
        self.t += 1
        now = self.train_env.unwrapped.global_step
        end = self.t == LENGTH[now]
        return obs, RETURN[now] if end else 0.0, end, False, info


@pytest.mark.parametrize("name", FOURROOMS)
def test_auc_and_steps_to_threshold_of_nonzero_returns(name, tmp_path, monkeypatch, one_thread):
    made, make_env = [], envs.make_env

    def scripted_make_env(*args, **kwargs):  # the script makes its training env first, then the evaluation env
        env = make_env(*args, **kwargs)
        made.append(env if not made else ScriptedEvaluation(env, made[0]))
        return made[-1]

    monkeypatch.setattr(envs, "make_env", scripted_make_env)
    Script(name, monkeypatch).run([*ARGS, "--runs-dir", tmp_path])
    (run,) = run_dirs(tmp_path)
    s = summary(run)
    assert s["status"] == "ok" and s["eval_steps"] == [30, 60, 90, 120]
    assert s["eval_returns"] == [RETURN[t] for t in s["eval_steps"]]
    assert s["eval_lengths"] == [LENGTH[t] for t in s["eval_steps"]]
    assert s["eval_episodes"] == [40 // LENGTH[t] for t in s["eval_steps"]]
    # trapezoids of width 30 under the returns (step on the x axis): 30 ((-0.5 + 1) + (1 + 2) + (2 + 1.5)) / 2
    assert s["auc"] == pytest.approx(105.0)
    assert s["final_eval_return"] == 1.5
    auc_curve = scalars(run)["eval/auc"]
    assert [step for step, _ in auc_curve] == [30, 60, 90, 120]
    assert [v for _, v in auc_curve] == pytest.approx([0.0, 7.5, 52.5, 105.0])
    assert auc_curve[-1][1] == pytest.approx(s["auc"])
    assert float(np.trapezoid(s["eval_returns"], s["eval_steps"])) == pytest.approx(s["auc"])
    # segment 0 (steps 1-60): the evaluation at 30 reached the wrong box, the one at 60 (its last) is good;
    # segment 1: at 90 the episodes are too long, at 120 good. By length alone 30 and 120 qualify
    assert s["steps_to_threshold"] == [60, 60]
    assert s["steps_to_threshold_length"] == [30, 60]
