"""What the test files share: import an algorithm script, run one as a user would, read its TensorBoard scalars;
the script families whose update functions and networks are checked by hand in every member, and what makes a
member's function its base's."""
import importlib.util
import inspect
import json
import os
import subprocess
import sys
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parent.parent

# every script that has the base's update functions and networks (the base first): a bug made the same way in a
# base and its siblings, as these scripts are edited, must fail in each of them
TD3_FAMILY = ("td3", "td3_sc", "td3_ewc", "td3_cbp", "td3_plast")
SF_FAMILY = ("sf", "sf_sc", "sf_ewc", "sf_sc_xattn")
DQN_FAMILY = ("dqn", "dqn_sc", "dqn_ewc", "dqn_cbp", "dqn_plast")
DQN_SF_FAMILY = ("dqn_sf", "dqn_sf_sc", "dqn_sf_ewc", "dqn_sf_sc_xattn")

# the opening of the stand-in scripts that tests/test_experiments.py and tests/test_slurm.py sweep: the flags that
# experiments/sweep.py passes a script (the rest of each stand-in follows)
FAKE_SCRIPT_ARGS = '''import argparse, json, os, signal, sys, time
from pathlib import Path
p = argparse.ArgumentParser()
for name in ("--env-id", "--drift", "--severity", "--exp-name", "--runs-dir", "--resume"):
    p.add_argument(name)
p.add_argument("--seed", type=int)
p.add_argument("--total-timesteps", type=int, default=100)
'''


def load_script(name):
    """Import algorithms/<name>.py as a module (no side effects: its main loop is under __main__)."""
    spec = importlib.util.spec_from_file_location(f"script_{name}", ROOT / "algorithms" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # inspect.getsource of its classes looks the module up there
    spec.loader.exec_module(module)
    return module


def user_env():
    """A user's shell: no PYTHONPATH; one BLAS thread (the machine is shared, and it keeps runs bit-reproducible)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["OMP_NUM_THREADS"] = "1"
    return env


def command(script, args, runs_dir, cwd=ROOT):
    """The command line of `python algorithms/<script>.py ...` from the repo root, or of `python <script>.py ...`
    from `cwd`, where the script was copied."""
    path = f"algorithms/{script}.py" if Path(cwd) == ROOT else f"{script}.py"
    return [sys.executable, path, *map(str, args), "--runs-dir", str(runs_dir)]


def start_script(script, args, runs_dir, cwd=ROOT):
    """Start a script as a user would (stdout and stderr captured together); returns the Popen."""
    return subprocess.Popen(command(script, args, runs_dir, cwd), cwd=cwd, env=user_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def run_script(script, args, runs_dir, cwd=ROOT, timeout=300):
    """Run a script to its end as a user would; returns (CompletedProcess, sorted list of run folders)."""
    proc = subprocess.run(command(script, args, runs_dir, cwd), cwd=cwd, env=user_env(), capture_output=True,
                          text=True, timeout=timeout)
    return proc, run_dirs(runs_dir)


def run_dirs(runs_dir):
    return sorted(p for p in Path(runs_dir).glob("*") if p.is_dir()) if Path(runs_dir).exists() else []


def summary(run_dir):
    return json.loads((Path(run_dir) / "summary.json").read_text())


def scalars(run_dir):
    """{tag: [(step, value), ...]} of a run's TensorBoard events (a resumed run's purged steps left out)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


# the summary numbers a same-seed (or resumed) run repeats exactly; the timings (sps, wall_time_s) differ
SAME_RUN_KEYS = ("final_eval_return", "auc", "eval_returns", "eval_steps", "losses", "global_step", "n_updates")


def wait_for(path, process, timeout=120):
    """Wait until `path` exists while `process` runs (its output in the message if it ended first)."""
    import time

    deadline = time.time() + timeout
    while not Path(path).exists():
        assert process.poll() is None, f"the run ended before {path} appeared: {process.communicate()[0][-3000:]}"
        assert time.time() < deadline, f"no {path} after {timeout} s"
        time.sleep(0.02)


def assert_same_run(run_dir, reference, keys=SAME_RUN_KEYS, curves=None):
    """`run_dir` (resumed, or repeated with the same seed) ends with `reference`'s summary numbers `keys` and its
    TensorBoard curves (`curves`, default every tag but charts/SPS: TensorBoard holds each step once, what a
    killed run logged after its checkpoint being purged)."""
    a, b = summary(run_dir), summary(reference)
    assert a["status"] == "ok"
    for key in keys:
        assert a[key] == b[key], key
    tags_a, tags_b = scalars(run_dir), scalars(reference)
    if curves is None:
        assert set(tags_a) == set(tags_b)
        curves = [tag for tag in tags_b if tag != "charts/SPS"]
    for tag in curves:
        assert tags_a[tag] == tags_b[tag], tag


def layers_by_hand(seq, layers, x):
    """`x` through the nn.Sequential `seq`, computed from its Linear and LayerNorm parameters in the order `layers`
    names ("linear", "layernorm", "tanh", "relu"): equal to seq(x) only if seq applies them in that order."""
    weighted = iter([m for m in seq if isinstance(m, (nn.Linear, nn.LayerNorm))])
    for layer in layers:
        if layer in ("linear", "layernorm"):
            m = next(weighted)
            assert isinstance(m, nn.Linear if layer == "linear" else nn.LayerNorm), (layer, m)
            x = (F.linear(x, m.weight, m.bias) if layer == "linear"
                 else F.layer_norm(x, m.normalized_shape, m.weight, m.bias, m.eps))
        else:
            x = {"tanh": torch.tanh, "relu": F.relu}[layer](x)
    assert next(weighted, None) is None, f"{seq} has more layers than {layers}"
    return x


def sf_side(net):
    """The parameters of a network without a cross-attention recall's (W_q, W_k, W_v, the gain)."""
    return [p for name, p in net.named_parameters() if not name.startswith("recall.")]


def with_recall(module, net, feature_dim):
    """A cross-attention script's network needs its recall: one with gain 0 (psi_recalled = psi, bit for bit:
    tests/test_xattn.py) on a chain without backflow. Other scripts' networks are returned as they are."""
    if hasattr(module, "Recall"):
        from consolidation import Consolidation

        net.recall = module.Recall(net, Consolidation(sf_side(net), 3, backflow=False), feature_dim, 3, 0.0, 1.0)
    return net


def as_base(module, fn, net):
    """The extra arguments of a sibling's update function `fn` (after its base's) that make it its base's on `net`:
    a chain whose u_1 moves by the gradient step alone (no backflow; the chain step itself:
    tests/test_consolidation.py), an online EWC with no Fisher yet and none due (a zero penalty)."""
    names, extra = inspect.signature(getattr(module, fn)).parameters, []
    if "consolidation" in names:
        from consolidation import Consolidation

        extra.append(net.recall.consolidation if hasattr(net, "recall") else
                     Consolidation(sf_side(net), 3, backflow=False))
    if "ewc" in names:
        extra += [module.EWC(sf_side(net), 1.0, 10**9, 0.5), 1]
    return extra
