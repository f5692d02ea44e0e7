"""The speed paths of docs/benchmarks.md#small-widths, wired in every script (in process, up to the main loop): one
torch thread unless --threads says otherwise (0: torch's own count), and fused Adam on the plain path only (a
compiled update traces its own Adam). Their numbers are checked where the maths is: tests/test_soft_update.py,
tests/test_consolidation.py and the hand-computed updates."""
import numpy as np
import pytest
import torch

import envs

from inprocess import until_the_loop
from test_continuous import TINY as BODIES
from test_fourrooms_agents import TINY as FOURROOMS
from test_ppo import TINY as PPO
from util import ROOT, load_script

SCRIPTS = sorted(p.stem for p in (ROOT / "algorithms").glob("*.py"))


@pytest.mark.slow  # builds each script's envs and networks
@pytest.mark.parametrize("name", SCRIPTS)
def test_threads_and_fused_adam_reach_every_script(name, monkeypatch, tmp_path):
    tiny = PPO if name == "ppo" else FOURROOMS if name.startswith("dqn") else BODIES
    threads = torch.get_num_threads()
    try:
        for extra, want_threads, fused in (([], 1, True), (["--threads", "2", "--compile"], 2, False)):
            torch.set_num_threads(3)  # neither: the script must set it
            namespace = until_the_loop(name, [*tiny, "--runs-dir", tmp_path, *extra], monkeypatch)
            assert torch.get_num_threads() == want_threads, extra
            optimizers = [v for v in namespace.values() if isinstance(v, torch.optim.Optimizer)]
            assert optimizers and all(o.defaults["fused"] is fused for o in optimizers), (extra, optimizers)
        if name == "td3":  # 0: torch's own count, untouched (the same line in every script)
            torch.set_num_threads(3)
            until_the_loop(name, [*tiny, "--runs-dir", tmp_path, "--threads", "0"], monkeypatch)
            assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(threads)


EVALUATING = [s for s in SCRIPTS if "def evaluate(policy, eval_env, copies):" in (ROOT / "algorithms" /
                                                                                   f"{s}.py").read_text()]


def test_every_body_script_evaluates_side_by_side():
    assert EVALUATING == sorted(["ppo", "sf", "sf_ewc", "sf_sc", "sf_sc_xattn", "td3", "td3_cbp", "td3_ewc",
                                 "td3_plast", "td3_sc"])


@pytest.mark.parametrize("name", EVALUATING)
def test_evaluation_steps_eval_envs_own_episodes_side_by_side(name):
    """evaluate(policy, eval_env, copies): the episodes eval_env would run one after another (same starts, same
    held mass scale), stepped together with one policy call on the whole batch a step; twice in a row, as a run
    evaluates, against eval_env's own episodes played one by one."""
    module = load_script(name)
    make = lambda: envs.make_env("cheetah", "periodic", "severe", 107)  # noqa: E731
    eval_env, reference, copies = make(), make(), [make(), make()]
    policy = lambda obs: np.tanh(0.5 * obs[:, :6] - 0.1)  # noqa: E731  row by row: no batch effect
    calls = []
    for env in (eval_env, reference):
        env.reset(seed=107)
        env.get_wrapper_attr("hold")(1.4)
    for _ in range(2):
        got = module.evaluate(lambda obs: calls.append(obs.shape) or policy(obs), eval_env, copies)
        returns = []
        for _ in copies:
            obs, _ = reference.reset()
            done, episode_return = False, 0.0
            while not done:
                obs, reward, terminated, truncated, _ = reference.step(policy(obs[None])[0])
                done, episode_return = terminated or truncated, episode_return + reward
            returns.append(episode_return)
        assert got == float(np.mean(returns)) and returns[0] != returns[1]  # two different starts
    assert set(calls) == {(2, 17)} and len(calls) == 2 * 1000  # one batched call a step
    assert all(c.unwrapped.scale == 1.4 for c in copies)
    assert eval_env.unwrapped.physics_errors == 0 and eval_env.unwrapped.episode == 1 + 4  # its seeded reset, 4
    states = [env.unwrapped.dm_env.task._random.get_state()[1] for env in (eval_env, reference)]
    assert np.array_equal(*states)  # the next evaluation starts where eval_env's own would
