"""Capacity of every continuous-control script at paper scale (paper Fig. 9, "Larger Network Results"): trainable
parameters and stored floats, and the --hidden-dim at which each baseline has at least SF + SC's count.

Each algorithms/td3*.py and sf*.py script is imported (its main loop is under __main__) and its networks are built
with its own classes (Actor and Critic, or Actor and SFNetwork plus w) on the meta device (shapes only, no
memory), at the humanoid's observation and action sizes and the paper's hidden width 1024 (docs/capacity.md):

  trainable      the parameters a gradient step changes: actor + critic (TD3 family), actor + feature-task
                 net + both SF heads + w (SF family); P-last counts after its injection (theta1' instead of theta)
  stored floats  the live parameters, plus K - 1 consolidation copies of the consolidated networks (SC: the
                 critic or the SF side), plus EWC's Fisher F and anchor theta* (two copies of the penalised
                 networks), plus P-last's frozen theta and theta2'. Target networks and Adam's two moments are
                 left out (every script has them, in proportion to its trainable networks).

A script whose networks cannot be built this way is listed as skipped; modules the count does not know (e.g. an
attention recall) are named in a note. Mechanism state that is not a network copy (CBP's per-unit utilities and
ages, a few floats a hidden unit) is not counted.

    python benchmarks/param_counts.py             # the table of docs/capacity.md
    python benchmarks/param_counts.py --hidden-dim 256 --reference sf_sc
"""
import argparse
import copy
import importlib.util
import inspect
import sys
from pathlib import Path

import torch
import torch.nn as nn

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import envs  # noqa: E402

KNOWN = {"Actor", "Critic", "SFNetwork", "InjectedHead"}


def load_script(name):
    """Import algorithms/<name>.py as a module (no side effects: its main loop is under __main__)."""
    spec = importlib.util.spec_from_file_location(f"script_{name}", ROOT / "algorithms" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def numel(params):
    return sum(p.numel() for p in params)


def count(module, obs_dim, act_dim, hidden):
    """(trainable parameters, stored floats) of a script's networks at `hidden`, built on the meta device."""
    args = module.Args()
    with torch.device("meta"):
        if hasattr(module, "SFNetwork"):
            feature_dim = args.feature_dim
            actor = module.Actor(obs_dim + feature_dim, act_dim, hidden)
            side = [module.SFNetwork(obs_dim, act_dim, feature_dim, hidden)]  # what SC / EWC act on
            extra = feature_dim  # w
        else:
            actor = module.Actor(obs_dim, act_dim, hidden)
            side = [module.Critic(obs_dim, act_dim, hidden)]  # one trunk, two Q heads
            extra = 0
        nets = [actor, *side]
        if hasattr(module, "inject"):  # P-last: count after the injection of the critics' (and actor's) last layers
            injected = [*side[0].heads] + ([actor.policy] if getattr(args, "inject_actor", True) else [])
            module.inject([(net, copy.deepcopy(net), torch.optim.Adam(net.parameters())) for net in injected])
    params = [p for net in nets for p in net.parameters()]
    trainable = numel(p for p in params if p.requires_grad) + extra
    stored = numel(params) + extra
    side_params = numel(p for net in side for p in net.parameters())
    if hasattr(module, "Consolidation"):
        stored += (args.num_consolidation_variables - 1) * side_params
    if hasattr(module, "EWC"):
        stored += 2 * side_params
    return trainable, stored


def smallest_hidden(module, obs_dim, act_dim, target, which):
    """The smallest hidden width whose count (0: trainable, 1: stored) is >= target (counts grow with width)."""
    low, high = 1, 1
    while count(module, obs_dim, act_dim, high)[which] < target:
        low, high = high + 1, high * 2
    while low < high:
        mid = (low + high) // 2
        if count(module, obs_dim, act_dim, mid)[which] >= target:
            high = mid
        else:
            low = mid + 1
    return low


def unknown_modules(module):
    return sorted(name for name, obj in vars(module).items() if inspect.isclass(obj) and issubclass(obj, nn.Module)
                  and obj.__module__ == module.__name__ and name not in KNOWN)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="humanoid", help="the body whose observation and action sizes are used")
    parser.add_argument("--hidden-dim", type=int, default=1024, help="the hidden width of every script (paper: 1024)")
    parser.add_argument("--reference", default="sf_sc", help="the script whose counts the baselines are matched to")
    cli = parser.parse_args()
    env = envs.make_env(cli.env_id, "none", "severe", 0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()

    names = sorted(p.stem for pattern in ("td3*.py", "sf*.py") for p in (ROOT / "algorithms").glob(pattern))
    rows, notes = {}, []
    for name in names:
        try:
            module = load_script(name)
            rows[name] = module, count(module, obs_dim, act_dim, cli.hidden_dim)
        except Exception as e:  # a script without the usual classes or signatures
            notes.append(f"skipped {name}: {type(e).__name__}: {e}")
            continue
        if unknown_modules(module):
            notes.append(f"{name}: not counted: {', '.join(unknown_modules(module))}")
    if cli.reference not in rows:
        parser.error(f"--reference {cli.reference}: no such script could be built")
    target_trainable, target_stored = rows[cli.reference][1]

    print(f"{cli.env_id} (obs {obs_dim}, act {act_dim}), hidden {cli.hidden_dim}; reference {cli.reference}\n")
    print(f"| script | trainable parameters | stored floats | width for {cli.reference}'s trainable "
          f"| width for {cli.reference}'s stored |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, (module, (trainable, stored)) in rows.items():
        if name == cli.reference:
            match = ["(reference)", "(reference)"]
        else:
            match = [str(smallest_hidden(module, obs_dim, act_dim, target, which))
                     for which, target in ((0, target_trainable), (1, target_stored))]
        print(f"| `{name}.py` | {trainable:,} | {stored:,} | {match[0]} | {match[1]} |")
    for note in notes:
        print(f"\nnote: {note}")


if __name__ == "__main__":
    main()
