"""Every script's checkpoint, round-tripped in-process (seconds, not the minutes of the SIGKILL tests).

Run A runs the script as `python algorithms/X.py ...` would (runpy with run_name "__main__" and a patched
sys.argv) to its first checkpoint and stops at the first line of the next pass through its main loop. Run B
resumes from that checkpoint and stops at the first line of its first pass. At both stops the script's whole
namespace is fingerprinted: every object in `stateful` (networks, optimizers, replay memory, chain, Fisher, ...),
every other object with a state_dict, the envs (their state and every RNG they own), the evaluation RNG, the
global RNGs (python, numpy, torch), the loop counters, the evaluation history and whatever else the loop keeps.
Resumed == uninterrupted means the two fingerprints are equal, name by name; an entry the checkpoint forgets (or
the resume does not restore) shows up as the first differing name.
"""
import copy
import dataclasses
import json
import random
import signal
import types

import gymnasium as gym
import numpy as np
import pytest
import torch
from inprocess import Script, Stop, main_loop_first_line
from util import ROOT

import envs

pytestmark = pytest.mark.slow  # in-process runs of the scripts: seconds each, out of `-m "not slow"`

FOURROOMS = ("dqn", "dqn_sc", "dqn_sf", "dqn_sf_sc", "dqn_ewc", "dqn_sf_ewc", "dqn_cbp", "dqn_plast",
             "dqn_sf_sc_xattn")
CONTINUOUS = ("td3", "td3_sc", "td3_ewc", "td3_cbp", "td3_plast", "sf", "sf_sc", "sf_ewc", "sf_sc_xattn")
SCRIPTS = (*FOURROOMS, *CONTINUOUS, "ppo")

# 25-step episodes, so that a checkpoint (at the first episode end after step 50) comes soon, after evaluations
FOURROOMS_ARGS = ["--total-timesteps", "200", "--steps-per-task", "100", "--learning-starts", "20",
                  "--train-frequency", "2", "--batch-size", "8", "--buffer-size", "1000", "--eval-frequency", "25",
                  "--eval-steps", "30", "--obs-size", "16", "--max-episode-steps", "25", "--checkpoint-frequency",
                  "50", "--feature-dim", "16", "--hidden-dim", "32"]
# the first checkpoint at the first episode end (step 1000), after the evaluation at that step
CONTINUOUS_ARGS = ["--env-id", "cheetah", "--total-timesteps", "3000", "--learning-starts", "700", "--batch-size",
                   "16", "--hidden-dim", "16", "--buffer-size", "3000", "--eval-frequency", "1000",
                   "--eval-episodes", "1", "--drift-period", "4000", "--episodes-per-change", "1",
                   "--checkpoint-frequency", "1", "--seed", "3"]
# the first checkpoint after iteration 3 (768 samples), after the evaluation at 512, mid-episode
PPO_ARGS = ["--env-id", "cheetah", "--num-envs", "2", "--num-steps", "128", "--num-minibatches", "2",
            "--update-epochs", "1", "--hidden-dim", "8", "--total-timesteps", "2048", "--eval-frequency", "512",
            "--eval-episodes", "1", "--drift-period", "3000", "--episodes-per-change", "1",
            "--checkpoint-frequency", "600", "--seed", "3"]

# names whose values legitimately differ between a resumed run and the uninterrupted one: wall-clock timings,
# the loaded checkpoint and where the loop started, the TensorBoard writer and the progress line
NOT_STATE = {"checkpoint", "start_step", "start_iteration", "start_time", "elapsed", "rng", "eval_time", "eval_start",
             "compile_time", "not_training", "sps", "tic", "writer", "progress", "wall_time", "compiling", "estimate",
             "eval_copies"}  # scratch envs: each evaluation loads them from eval_env (envs.start_episodes)
# PPO's rollout storage, overwritten before it is read in each iteration, and names set at the top of each
# iteration (lr) or left over from the resume's replay of the running episodes (action, _): not state
ROLLOUT = {"obs", "actions", "logprobs", "rewards", "terminated", "truncated", "values", "final_values", "lr",
           "action", "_"}


# each method's own state made non-trivial before the first checkpoint (the defaults come far later): Fisher updates
# (EWC), replaced units (CBP), the injected heads (P-last), so that a resume that forgot them differs
METHOD_ARGS = {
    "td3_ewc": ["--ewc-interval", "200"], "sf_ewc": ["--ewc-interval", "200"],  # F at 800 (learning from 700)
    "dqn_ewc": ["--ewc-interval", "30"], "dqn_sf_ewc": ["--ewc-interval", "30"],  # F at 30 (learning from 20)
    "td3_cbp": ["--cbp-maturity", "50", "--cbp-replacement-rate", "0.01"],  # replacements from update 51
    "dqn_cbp": ["--cbp-maturity", "5", "--cbp-replacement-rate", "0.01"],
    "td3_plast": ["--injection-fraction", "0.3"], "dqn_plast": ["--injection-fraction", "0.2"],  # steps 900, 40
}
METHOD_STATE = {  # what shows it in the checkpoint
    "ewc": lambda checkpoint: checkpoint["ewc"]["fisher"].abs().sum() > 0,
    "cbp": lambda checkpoint: checkpoint["cbp"]["units_replaced"] > 0,
    "plast": lambda checkpoint: checkpoint["loop"]["injected"] is True,
}


def numel(checkpoint, *nets):
    return sum(t.numel() for net in nets for t in checkpoint[net].values())


RECALL = {"recall.query.weight", "recall.key.weight", "recall.value.weight", "recall.gain"}
CHECKPOINT_HOLDS = {  # what else a script's checkpoint must hold for its resume (the SIGKILL tests' checks)
    "td3_ewc": lambda c: c["ewc"]["fisher"].numel() == c["ewc"]["anchor"].numel() == numel(c, "qf"),
    "sf_ewc": lambda c: c["ewc"]["fisher"].numel() == c["ewc"]["anchor"].numel() == numel(c, "sf"),
    "dqn_ewc": lambda c: c["ewc"]["fisher"].numel() == c["ewc"]["anchor"].numel() == numel(c, "q_network"),
    "dqn_sf_ewc": lambda c: c["ewc"]["fisher"].numel() == c["ewc"]["anchor"].numel() == numel(c, "sf_network"),
    "td3_cbp": lambda c: len(c["cbp"]["utility"]) == 3,  # the ReLU layer of each Q head and of the actor
    "td3_plast": lambda c: ({f"heads.{i}.2.theta{j}.weight" for i in (0, 1) for j in ("", "1", "2")}
                            <= set(c["qf_target"]) and not any("theta" in k for k in c["actor"])  # critics only
                            and len(c["q_optimizer"]["param_groups"]) == 3),  # theta1' of each head: a group
    "dqn_sf_sc_xattn": lambda c: (RECALL <= set(c["sf_network"]) and RECALL <= set(c["target_network"])
                                  and len(c["optimizer"]["param_groups"]) == 2),  # the attention's group
}

# the networks whose parameters, in order, the SC scripts' chains consolidate (row u_1 is them exactly)
CHAIN_OF = {"td3_sc": ("qf",), "sf_sc": ("sf",), "sf_sc_xattn": ("sf",), "dqn_sc": ("q_network",),
            "dqn_sf_sc": ("sf_network",), "dqn_sf_sc_xattn": ("sf_network",)}
K = 9  # the scripts' default number of consolidation variables
LOAD = torch.load  # run() patches torch.load for the run's duration (and the test's)

DRIFT_AHEAD = (10_000, 10_001, 10_077, 12_500)  # steps at which a drift process's path ahead is compared


def script_args(name):
    base = FOURROOMS_ARGS if name in FOURROOMS else PPO_ARGS if name == "ppo" else CONTINUOUS_ARGS
    return [*base, *METHOD_ARGS.get(name, [])]


def rng_state(generator):
    return generator.bit_generator.state


def fingerprint(obj, depth=0):
    """A comparable copy of `obj`'s state: tensors and arrays copied, RNGs as their states, objects with a
    state_dict as it, gymnasium envs as their state, RNGs and observation; the project's own objects as their
    attributes. Anything else (callables, modules, the writer...) as its type name only."""
    if depth > 12:
        return "<deep>"
    if isinstance(obj, torch.Tensor):
        return ("tensor", obj.detach().clone())
    if isinstance(obj, np.ndarray):
        return ("array", obj.copy())
    if isinstance(obj, (bool, int, float, str, bytes, type(None), np.generic)):
        return obj
    if isinstance(obj, np.random.Generator):
        return ("generator", rng_state(obj))
    if isinstance(obj, np.random.RandomState):
        return ("randomstate", obj.get_state(legacy=False))
    if isinstance(obj, envs.Drift):  # its path ahead (its fields cache where it was last queried)
        ahead = copy.deepcopy(obj)
        assert obj.t <= DRIFT_AHEAD[0], "a run too long for the drift fingerprint"
        return ("drift", type(obj).__name__, [ahead.value(t) for t in DRIFT_AHEAD])
    if isinstance(obj, gym.Env):
        base = obj.unwrapped
        state = {"np_random": rng_state(base.np_random), "action_space": rng_state(base.action_space.np_random)}
        if hasattr(base, "state_dict"):
            state["state_dict"] = fingerprint(base.state_dict(), depth + 1)
        if hasattr(base, "physics"):  # a dm_control body mid-episode: the simulator state too
            state["physics"] = base.physics.get_state().copy()
        for name in ("slip_rng", "drift"):
            if hasattr(base, name):
                state[name] = fingerprint(getattr(base, name), depth + 1)
        return ("env", state)
    if isinstance(obj, (list, tuple)):
        return (type(obj).__name__, [fingerprint(x, depth + 1) for x in obj])
    if isinstance(obj, dict):
        return ("dict", {k: fingerprint(v, depth + 1) for k, v in obj.items()})
    if isinstance(obj, (types.FunctionType, types.MethodType, types.ModuleType, type, types.BuiltinFunctionType)):
        return ("callable", getattr(obj, "__name__", ""))
    if dataclasses.is_dataclass(obj):
        return ("dataclass", {k: fingerprint(v, depth + 1) for k, v in dataclasses.asdict(obj).items()
                              if k != "resume"})
    if callable(getattr(obj, "state_dict", None)):
        return ("state_dict", fingerprint(obj.state_dict(), depth + 1))
    module = type(obj).__module__
    if module in ("__main__", "envs", "consolidation") or module.startswith("script_"):
        return (type(obj).__name__, {k: fingerprint(v, depth + 1) for k, v in vars(obj).items()})
    return ("object", type(obj).__name__)


def snapshot(namespace):
    names = {k: v for k, v in namespace.items() if not k.startswith("__") and k not in NOT_STATE}
    state = {k: fingerprint(v) for k, v in names.items()}
    state["<global rngs>"] = ("rngs", [random.getstate(), np.random.get_state(legacy=False),
                                       torch.get_rng_state()])
    return state


def run(name, argv, monkeypatch, stop_after_checkpoint):
    """Run the script in-process; returns the fingerprint of its namespace at the first line of the main loop's
    body that runs after its first checkpoint was written (run A) or after its resume (run B)."""
    script, line, captured, real_save, real_load = Script(name, monkeypatch), main_loop_first_line(name), {}, \
        torch.save, torch.load

    def watcher(namespace, lineno):
        if lineno == line:
            captured["state"] = snapshot(namespace)
            raise Stop

    def save(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        if isinstance(obj, dict) and "loop" in obj and stop_after_checkpoint and not captured:
            captured["checkpoint"] = True
            script.watch(watcher)

    def load(f, *args, **kwargs):
        out = real_load(f, *args, **kwargs)
        if str(f).endswith("checkpoint.pt") and not stop_after_checkpoint:
            script.watch(watcher)
        return out

    monkeypatch.setattr(torch, "save", save)
    monkeypatch.setattr(torch, "load", load)
    script.run(argv)
    assert "state" in captured, f"{name} ended without {'a checkpoint' if stop_after_checkpoint else 'resuming'}"
    return captured["state"]


def differences(a, b, where=""):
    """Paths at which two fingerprints differ (the first few)."""
    if type(a) is not type(b):
        return [f"{where}: {type(a).__name__} != {type(b).__name__}"]
    if isinstance(a, torch.Tensor):
        same = a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
        return [] if same else [f"{where}: tensors differ"]
    if isinstance(a, np.ndarray):
        same = a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
        return [] if same else [f"{where}: arrays differ"]
    if isinstance(a, dict):
        if set(a) != set(b):
            return [f"{where}: keys {sorted(map(str, set(a) ^ set(b)))}"]
        return [d for k in a for d in differences(a[k], b[k], f"{where}.{k}")][:10]
    if isinstance(a, (list, tuple)):
        if len(a) != len(b):
            return [f"{where}: lengths {len(a)} != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{where}[{i}]")][:10]
    if isinstance(a, float) and a != a and b != b:
        return []
    return [] if a == b else [f"{where}: {a!r} != {b!r}"]


def round_trip(name, tmp_path, monkeypatch):
    """(fingerprint at the uninterrupted run's resume point, fingerprint of the resumed run there, the run folder)."""
    runs = tmp_path / "runs"
    uninterrupted = run(name, [*script_args(name), "--no-progress", "--runs-dir", str(runs)], monkeypatch, True)
    (run_dir,) = [p for p in runs.iterdir() if p.is_dir()]
    resumed = run(name, ["--resume", str(run_dir), "--no-progress"], monkeypatch, False)
    return uninterrupted, resumed, run_dir


def check_chain(checkpoint, nets):
    """Row 0 of the checkpointed chain is exactly the live parameters of `nets` (not the actor, not w, not the
    recall's attention), in float64, and the slow rows have moved away from it."""
    u = checkpoint["consolidation"]["u"]
    live = torch.cat([p.reshape(-1) for net in nets for k, p in checkpoint[net].items() if not k.startswith("recall.")])
    assert u.shape == (K, live.numel()) and u.dtype == torch.float64
    torch.testing.assert_close(u[0], live.double(), rtol=0, atol=0)
    assert not torch.equal(u[0], u[-1])  # the chain did move


@pytest.mark.parametrize("name", SCRIPTS)
def test_resume_restores_everything_the_loop_keeps(name, tmp_path, monkeypatch, one_thread, capsys):
    a, b, run_dir = round_trip(name, tmp_path, monkeypatch)
    checkpoint = LOAD(run_dir / "checkpoint.pt", weights_only=False)  # what run A wrote and B resumed from
    method = name.rsplit("_", 1)[-1]
    assert method not in METHOD_STATE or METHOD_STATE[method](checkpoint), f"no {method} state to resume"
    assert name not in CHECKPOINT_HOLDS or CHECKPOINT_HOLDS[name](checkpoint), f"{name}'s checkpoint"
    if name in CHAIN_OF:
        check_chain(checkpoint, CHAIN_OF[name])
    if name in ("sf_sc", "sf_sc_xattn"):  # the SF side: the feature-task net and both SF heads
        assert {k.split(".")[0] for k in checkpoint["sf"]} - {"recall"} == {"feature_task", "heads"}
    for state in (a, b):  # an evaluation episode always starts with a reset: the simulator's last state is stale
        state["eval_env"][1].pop("physics", None)
    if name == "ppo":
        a, b = ({k: v for k, v in x.items() if k not in ROLLOUT} for x in (a, b))
    shared = set(a) & set(b)
    # what was set before the loop is in both; what only A has is from inside its last pass through the loop
    for must in ("stateful", "<global rngs>", "eval_env"):
        assert must in shared, must
    assert {"eval_rng", "history", "n_updates"} <= shared if name in FOURROOMS else {"eval_returns"} <= shared
    diffs = [d for k in sorted(shared) for d in differences(a[k], b[k], k)]
    assert not diffs, "resumed != uninterrupted at the checkpoint:\n" + "\n".join(diffs[:20])
    history = a["history"][1]["eval_steps"] if name in FOURROOMS else a["eval_steps"]
    assert len(history[1]) >= 1, "no evaluation before the checkpoint: the test would not see its RNG"


# --- Ctrl-C: a real SIGINT (signal.raise_signal) just before the env step of a chosen global step -------------
def env_step_line(name):
    """Line number of the main loop's env step (the last `... = env.step(action)` of the script)."""
    lines = (ROOT / "algorithms" / f"{name}.py").read_text().splitlines()
    return [i + 1 for i, line in enumerate(lines) if line.strip().startswith("next_obs, reward") and
            "= env.step(action)" in line][-1]


def press_ctrl_c(name, argv, monkeypatch, step, presses):
    """Run the script with `presses` Ctrl-Cs during env step `step`; it must exit 130."""
    script, line = Script(name, monkeypatch), env_step_line(name)

    def watcher(namespace, lineno):
        if lineno == line and namespace["global_step"] == step:
            for _ in range(presses):  # the handler runs inside raise_signal: the second press meets the first's
                signal.raise_signal(signal.SIGINT)

    script.watch(watcher)
    with pytest.raises(SystemExit) as stopped:
        script.run(argv)
    assert stopped.value.code == 130


def state_after(name, argv, monkeypatch, step):
    """The fingerprint of the script's namespace at the end of env step `step` (the next pass's first line)."""
    script, line, captured = Script(name, monkeypatch), main_loop_first_line(name), {}

    def watcher(namespace, lineno):
        if lineno == line and namespace["global_step"] == step + 1:
            captured["state"] = snapshot(namespace)
            raise Stop

    script.watch(watcher)
    script.run(argv)
    return captured["state"]


# mid-episode steps: 150 steps into a body's 1000-step episode (after learning starts), 13 into a 25-step one
MID_EPISODE = {"td3": 850, "sf": 850, "dqn_sf_sc": 63}


@pytest.mark.parametrize("name", MID_EPISODE)
def test_ctrl_c_checkpoints_the_running_episode_and_the_resumed_run_continues_it(name, tmp_path, monkeypatch,
                                                                                 one_thread, capsys):
    """One Ctrl-C mid-episode: the run ends that step with a checkpoint of it (the message says which step it
    holds), and the resumed run, at the end of that step, equals the uninterrupted run there, name by name
    (the env's simulator state and the running episode's observation, return and length included)."""
    step, argv = MID_EPISODE[name], [*script_args(name), "--no-progress"]
    a = state_after(name, [*argv, "--runs-dir", tmp_path / "a"], monkeypatch, step)
    press_ctrl_c(name, [*argv, "--runs-dir", tmp_path / "b"], monkeypatch, step, presses=1)
    (run_dir,) = (tmp_path / "b").iterdir()
    err = capsys.readouterr().err
    assert "stopping at the end of this step, with a checkpoint of it (Ctrl-C again to stop now)" in err
    assert err.rstrip().splitlines()[-1] == (f"interrupted at step {step}; the checkpoint holds step {step}; "
                                             f"resume with: python {ROOT / 'algorithms' / name}.py --resume {run_dir}")
    loop = torch.load(run_dir / "checkpoint.pt", weights_only=False)["loop"]
    assert loop["global_step"] == step and loop["episode_length"] > 0  # mid-episode
    b = state_after(name, ["--resume", run_dir, "--no-progress"], monkeypatch, step)
    for state in (a, b):  # stale: the simulator's last state (an evaluation starts with a reset), and the eval
        evaluation = state["eval_env"][1]  # env's action space, unseeded and never drawn from, differs by run
        evaluation.pop("physics", None)
        evaluation.pop("action_space")
        evaluation["state_dict"][1].pop("action_space")
        state["args"][1].pop("runs_dir")
    shared = set(a) & set(b) - {"saved_step", "run_name", "run_dir"}
    assert {"stateful", "env", "obs", "episode_return", "episode_length", "<global rngs>"} <= shared
    diffs = [d for k in sorted(shared) for d in differences(a[k], b[k], k)]
    assert not diffs, "resumed != uninterrupted after a Ctrl-C mid-episode:\n" + "\n".join(diffs[:20])


def test_a_second_ctrl_c_stops_at_once_without_a_checkpoint(tmp_path, monkeypatch, one_thread, capsys):
    """Two Ctrl-Cs within one step, before any checkpoint: "interrupted" at once (that step unfinished), exit
    130, no traceback, and the last line says there is no checkpoint to resume from."""
    press_ctrl_c("dqn", [*FOURROOMS_ARGS, "--no-progress", "--runs-dir", tmp_path], monkeypatch, 20, presses=2)
    (run_dir,) = tmp_path.iterdir()
    result = json.loads((run_dir / "summary.json").read_text())
    assert result["status"] == "interrupted" and result["global_step"] == 20
    assert not (run_dir / "checkpoint.pt").exists()
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.rstrip().splitlines()[-1] == "interrupted at step 20; no checkpoint was written yet"
