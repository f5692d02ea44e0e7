"""Where the time of a training step goes: algorithm scripts under cProfile, split by category.

Each script runs as a user runs it, with the config of benchmarks/script_sps.py's family (bodies: cheetah,
hidden / batch 256 unless --hidden-dim / --batch-size say otherwise, learning from step 1000; four rooms: the paper
network at 84x84, batch 32, an update every 16 steps, learning from step 50), as
`python -m cProfile -o out.prof algorithms/<script>.py ...`. The loop's wall
time is the run's own clock (summary.json wall_time_s: from just before the envs are built to the end of the
loop, the final evaluation included) less the setup, split into:

  env step       env.step / env.reset called from the main loop
  action         the policy's forward in the main loop (nn.Module calls made from the script's top-level code),
                 its exploration noise and conversions, and the random actions (before learning; epsilon)
  replay add     ReplayBuffer.add (and start_episode)
  replay sample  ReplayBuffer.sample and the conversion of the batch to tensors
  td_target      the TD target (its forward passes under no_grad)
  critic update  update_critics / update_sf / update_q: forward, loss, backward (the optimizer step apart)
  update_w       the SF scripts' reward-weight update (w's optimizer step apart)
  actor update   update_actor: the actor's forward, the critic's, the backward (the optimizer step apart)
  soft update    soft_update (the target's Polyak step; four rooms: the periodic target copy)
  optimizer      every Adam step (Optimizer.step, called from the update functions)
  consolidation  Consolidation.step (called inside the critic update)
  logging        SummaryWriter calls, the values read for them (.item(), isfinite, distances), episode prints
  evaluation     evaluate() and match_drift
  other          the rest: the loop's own Python, progress, time checks
Setup (what the clock sees before the first step: envs, networks, optimizers, buffer, consolidation chain, and in
four rooms the backward passes of the CPU duration estimate; its 3 forward passes count as action) is printed
apart and left out of the loop.

cProfile adds a fixed cost to every Python function call, so it inflates Python-heavy parts (env wrappers,
nn.Module dispatch, small tensor ops) more than long C++ kernels; --no-baseline skips the unprofiled run that
each script otherwise also gets, whose loop time shows the inflation. One BLAS thread (OMP_NUM_THREADS=1) unless
--threads says otherwise.

    python benchmarks/profile_step.py
    python benchmarks/profile_step.py --scripts td3 sf_sc --bodies-steps 3000 --no-baseline
    python benchmarks/profile_step.py --scripts dqn_sf_sc --fourrooms-steps 1000 --top 15
"""
import argparse
import json
import os
import pstats
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from script_sps import ROOT, family_flags  # noqa: E402

CATEGORIES = ("env step", "action", "replay add", "replay sample", "td_target", "critic update", "update_w",
              "actor update", "soft update", "optimizer", "consolidation", "logging", "evaluation", "setup")
FAMILY = {"td3": "bodies", "td3_sc": "bodies", "sf": "bodies", "sf_sc": "bodies", "dqn": "fourrooms",
          "dqn_sc": "fourrooms", "dqn_sf": "fourrooms", "dqn_sf_sc": "fourrooms"}
UPDATES = {"td_target": "td_target", "update_critics": "critic update", "update_sf": "critic update",
           "update_q": "critic update", "update_w": "update_w", "update_actor": "actor update",
           "soft_update": "soft update"}
ACTION_BUILTINS = ("torch.as_tensor", "torch.normal", "'clamp'", "'cpu'", "'numpy'", "'argmax'", "random.random")
LOGGING_BUILTINS = ("'item'", "torch.isfinite", "'norm'", "'mean'", "builtins.print")


def run(script, flags, prof, runs, threads):
    """Run algorithms/<script>.py once (under cProfile if `prof`); its summary."""
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    path = str(ROOT / "algorithms" / f"{script}.py")
    profiler = ["-m", "cProfile", "-o", str(prof)] if prof else []
    proc = subprocess.run([sys.executable, *profiler, path, *flags, "--runs-dir", str(runs)], cwd=ROOT, env=env,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if proc.returncode != 0:
        sys.exit(f"error: {script} failed:\n{proc.stderr[-3000:]}")
    (summary,) = Path(runs).glob("*/summary.json")
    return json.loads(summary.read_text())


def classify(key, script, source):
    """Category of a function called directly from the script's top-level code (None: other / outside the clock)."""
    filename, line, name = key
    if filename == "~":  # a builtin: {built-in method torch.normal}, {method 'clamp' of ...}
        if any(part in name for part in ACTION_BUILTINS):
            return "action"
        return "logging" if any(part in name for part in LOGGING_BUILTINS) else None
    file = Path(filename).name
    if Path(filename).resolve() == script:
        if name in ("<dictcomp>", "<genexpr>", "<listcomp>"):  # the batch's tensor conversion is one of these
            return "replay sample" if "sample(" in source[line - 1] else None
        if name == "sample":
            return "replay sample"
        if name in ("add", "start_episode"):
            return "replay add"
        if name == "evaluate":
            return "evaluation"
        if name in UPDATES:
            return UPDATES[name]
        if name in ("actor_input", "linear_schedule"):
            return "action"
        return "setup" if name == "__init__" else None
    if file == "envs.py":
        return {"step": "env step", "reset": "env step", "make_env": "setup", "match_drift": "evaluation"}.get(name)
    if name in ("step", "reset") and "gymnasium" in filename:  # a wrapper around the env
        return "env step"
    if "gymnasium" in filename and name == "sample":
        return "action"  # a random action
    if file == "module.py" and "nn" in filename:
        if name in ("_wrapped_call_impl", "_call_impl"):
            return "action"
        return {"load_state_dict": "soft update", "state_dict": "soft update", "to": "setup",
                "parameters": "setup"}.get(name)
    if file == "grad_mode.py":
        return "action"  # the main loop's torch.no_grad() is the action's
    if file == "consolidation.py":
        return {"__init__": "setup", "step": "consolidation", "distances": "logging"}.get(name)
    if file == "writer.py" and "tensorboard" in filename:
        return "logging" if name in ("add_scalar", "add_scalars", "flush") else None
    if (file == "_tensor.py" and name == "backward") or file == "copy.py" or (
            "optim" in filename and name == "__init__"):
        return "setup"
    return None


def breakdown(prof, script):
    """{category: seconds} from a cProfile file of algorithms/<script>.py, and the top uncategorized callees."""
    path = (ROOT / "algorithms" / f"{script}.py").resolve()
    source = path.read_text().splitlines()
    stats = pstats.Stats(str(prof)).stats
    (module,) = [key for key in stats if key[2] == "<module>" and Path(key[0]).resolve() == path]
    seconds, unknown = dict.fromkeys(CATEGORIES, 0.0), []
    for key, (_, _, _, _, callers) in stats.items():
        if module not in callers:
            continue
        category, cumulative = classify(key, path, source), callers[module][3]
        if category is None:
            unknown.append((cumulative, key))
        else:
            seconds[category] += cumulative
    # the optimizer's steps run inside the update functions: moved out of their callers
    for key, (_, _, _, _, callers) in stats.items():
        if "optim" in key[0] and key[2] == "wrapper":
            for caller, timing in callers.items():
                if Path(caller[0]).resolve() == path and caller[2] in UPDATES:
                    seconds[UPDATES[caller[2]]] -= timing[3]
                    seconds["optimizer"] += timing[3]
    # the chain's step (behind torch.compiler.disable, so its caller is not the script) runs in the critic update
    consolidation = sum(value[3] for key, value in stats.items() if key[0].endswith("consolidation.py")
                        and key[2] == "step")
    seconds["critic update"] -= consolidation - seconds["consolidation"]
    seconds["consolidation"] = consolidation
    return seconds, sorted(unknown, reverse=True), stats[module][3]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scripts", nargs="+", default=list(FAMILY), choices=list(FAMILY))
    parser.add_argument("--bodies-steps", type=int, default=3000, help="env steps of a bodies run (1000 random)")
    parser.add_argument("--fourrooms-steps", type=int, default=1000, help="env steps of a four-rooms run")
    parser.add_argument("--threads", type=int, default=1, help="OMP_NUM_THREADS (0: the caller's)")
    parser.add_argument("--hidden-dim", type=int, default=256, help="bodies: hidden width")
    parser.add_argument("--batch-size", type=int, default=256, help="bodies: batch size")
    parser.add_argument("--no-baseline", action="store_true", help="skip the unprofiled run of each script")
    parser.add_argument("--top", type=int, default=0, help="also list the N largest uncategorized callees")
    cli = parser.parse_args()
    with tempfile.TemporaryDirectory() as workdir:
        for script in cli.scripts:
            family = FAMILY[script]
            steps = cli.bodies_steps if family == "bodies" else cli.fourrooms_steps
            flags = family_flags(family, steps, False, cli.hidden_dim, cli.batch_size)
            prof, runs = Path(workdir, f"{script}.prof"), Path(workdir, f"{script}-runs")
            summary = run(script, flags, prof, runs, cli.threads)
            seconds, unknown, module_total = breakdown(prof, script)
            setup, n = seconds.pop("setup"), summary["global_step"]
            loop = summary["wall_time_s"] - setup
            seconds["other"] = loop - sum(seconds.values())
            sizes = f"hidden {cli.hidden_dim}, batch {cli.batch_size}, " if family == "bodies" else ""
            print(f"\n{script} ({family}, {sizes}{n} env steps, {summary['n_updates']} updates, cpu, "
                  f"OMP_NUM_THREADS={cli.threads or os.environ.get('OMP_NUM_THREADS', 'unset')}): loop "
                  f"{loop:.1f} s under cProfile, after {setup:.1f} s of setup in the script's clock "
                  f"(process {module_total:.1f} s, imports included)")
            if not cli.no_baseline:
                plain = run(script, flags, None, Path(workdir, f"{script}-plain"), cli.threads)
                print(f"  without cProfile: clock {plain['wall_time_s']:.1f} s, against {summary['wall_time_s']:.1f}"
                      f" s under cProfile ({summary['wall_time_s'] / plain['wall_time_s']:.2f}x)")
            print(f"  {'category':14s} {'seconds':>8s} {'% of loop':>10s} {'ms / env step':>14s}")
            for category, value in seconds.items():
                print(f"  {category:14s} {value:8.2f} {100 * value / loop:9.1f}% {1000 * value / n:14.3f}")
            for cumulative, key in unknown[:cli.top]:
                print(f"    uncategorized {cumulative:7.2f} s  {Path(key[0]).name}:{key[1]} {key[2]}")


if __name__ == "__main__":
    main()
