"""Training throughput of algorithms/td3.py against CleanRL's own td3_continuous_action.py, same config, in one run.

Both scripts run as a user runs them, one at a time, interleaved (ours, cleanrl, ours, ... per round), on the
same env: a drifting DeepMind Control body from envs.make_env (cheetah, periodic drift by default). CleanRL's
script is not part of this project: pass a clone of https://github.com/vwxyzjn/cleanrl with --cleanrl-repo. It is
run unmodified through a small launcher (this file, called with --launch-cleanrl) that registers a gymnasium id
for our env, puts the clone on sys.path (for cleanrl_utils) and runs the script with runpy; CleanRL wraps the env
in its own SyncVectorEnv + RecordEpisodeStatistics. CleanRL pins gymnasium 0.29: under gymnasium >= 1.0 the
launcher's SyncVectorEnv keeps 0.29's episode ends (a reset in the same step, infos["final_observation"] and
["final_info"]), without which the script stops at the first truncation. If td3.py has --compile, ours with
--compile is measured as a third config (--no-compile-config skips it).

Matched config: hidden 256 (CleanRL's fixed size), batch 256, 1-step returns, an update every env step,
CleanRL's step sizes (learning rate 3e-4, tau 0.005), the same learning_starts, buffer = steps, CPU. td3.py is
the paper's TD3 (Yarats et al.'s DDPG with twin Q heads: the actor and the target critic at every update, no
target actor), CleanRL's is Fujimoto's (the actor and targets every 2nd step, exploration noise 0.1, policy noise
0.2, clip 0.5): the update rules differ, so the ratio is one of two algorithms' costs, not of one implementation.
Two SPS of each run:
  learning   env steps per second while learning, the same measure for both: from the TensorBoard timestamps
             of the first and last charts/SPS scalars (both scripts log one every 100 learning steps), so that
             imports, env and network building, the random-action phase and evaluation are all left out
  own        what each script reports: ours summary.json `sps` (all steps over the clock from just before the envs
             are built, evaluation excluded), CleanRL its last charts/SPS (all steps over the time since just
             before its first reset: env and network building not counted, so this one favours CleanRL a little)
Ratios are ours / cleanrl of the medians over the rounds.
Both get the same OMP_NUM_THREADS (--threads, default 1; 0 keeps the caller's, unset = torch's default): with
more threads than free cores, torch's OpenMP threads wait on each other (td3.py at 2 threads on a loaded 2-core
machine ran 9x slower than at 1 thread), which would measure the machine's load rather than the scripts.

    python benchmarks/vs_cleanrl.py --cleanrl-repo ../cleanrl
    python benchmarks/vs_cleanrl.py --cleanrl-repo ../cleanrl --steps 3000 --rounds 2 --learning-starts 500
    python benchmarks/vs_cleanrl.py --cleanrl-repo ../cleanrl --ours-extra "--compile"
"""
import argparse
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from script_sps import scalar_points, sps_between

ROOT = Path(__file__).resolve().parent.parent
CLEANRL_SCRIPT = Path("cleanrl") / "td3_continuous_action.py"
SHARED = dict(learning_rate=3e-4, tau=0.005, gamma=0.99)
CLEANRL_ONLY = dict(policy_frequency=2, exploration_noise=0.1, policy_noise=0.2, noise_clip=0.5)  # Fujimoto's TD3


def launch_cleanrl(repo, env_id, drift, seed, argv):
    """Run CleanRL's td3_continuous_action.py unmodified on our env (in this process; argv are its flags)."""
    import runpy

    import gymnasium as gym
    import numpy as np

    sys.path[:0] = [str(ROOT), str(repo)]  # envs.py; cleanrl_utils
    import envs

    gym.register(f"Drifting-{env_id}-v0", entry_point=lambda: envs.make_env(env_id, drift, seed=int(seed)))

    class SyncVectorEnv(gym.vector.SyncVectorEnv):
        """gymnasium >= 1.0 resets an ended env on the next step and reports its end as final_obs / final_info
        (a dict of arrays); CleanRL's script expects gymnasium 0.29 (its pinned version): a reset in the same
        step, infos["final_observation"] and infos["final_info"] as per-env arrays. Only episode ends differ."""

        def __init__(self, env_fns, **kwargs):
            super().__init__(env_fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP, **kwargs)

        def step(self, actions):
            obs, rewards, terminations, truncations, infos = super().step(actions)
            if "final_obs" in infos:
                ended, final_info = infos.pop("_final_obs"), infos.pop("final_info")
                infos.pop("_final_info", None)
                infos["final_observation"], infos["_final_observation"] = infos.pop("final_obs"), ended
                infos["final_info"] = np.array([unbatch(final_info, i) if end else None
                                                for i, end in enumerate(ended)], dtype=object)
            return obs, rewards, terminations, truncations, infos

    def unbatch(info, i):
        return {k: unbatch(v, i) if isinstance(v, dict) else v[i] for k, v in info.items() if not k.startswith("_")}

    gym.vector.SyncVectorEnv = SyncVectorEnv
    script = Path(repo) / CLEANRL_SCRIPT
    sys.argv = [str(script), *argv]
    runpy.run_path(str(script), run_name="__main__")


def matched(cli):
    """(our flags, CleanRL's flags) of the matched config."""
    shared = ["--seed", "1", "--total-timesteps", str(cli.steps), "--learning-starts", str(cli.learning_starts),
              "--batch-size", "256", "--buffer-size", str(cli.steps), "--no-cuda"]
    for name, value in SHARED.items():
        shared += [f"--{name.replace('_', '-')}", str(value)]
    cleanrl_only = [flag for name, value in CLEANRL_ONLY.items()
                    for flag in (f"--{name.replace('_', '-')}", str(value))]
    ours = shared + ["--env-id", cli.env_id, "--drift", cli.drift, "--hidden-dim", "256", "--n-step", "1",
                     "--train-frequency", "1", "--checkpoint-frequency", "0", "--no-progress",
                     "--eval-frequency", str(cli.steps), "--eval-episodes", "1"]
    return ours, shared + cleanrl_only + ["--env-id", f"Drifting-{cli.env_id}-v0"]


def run(command, cwd, threads):
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    tic = time.time()
    proc = subprocess.run(command, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if proc.returncode != 0:
        sys.exit(f"error: {' '.join(command[:3])} ... failed:\n{proc.stderr[-3000:]}")
    return time.time() - tic


def ours_sps(flags, workdir, threads):
    """Run algorithms/td3.py once; (learning SPS, its summary's SPS, process wall seconds)."""
    import json

    with tempfile.TemporaryDirectory(dir=workdir) as runs:
        wall = run([sys.executable, str(ROOT / "algorithms" / "td3.py"), *flags, "--runs-dir", runs], ROOT, threads)
        (summary,) = Path(runs).glob("*/summary.json")
        return sps_between(scalar_points(summary.parent, "charts/SPS")), json.loads(summary.read_text())["sps"], wall


def cleanrl_sps(cli, flags, workdir):
    """Run CleanRL's script once through the launcher; (learning SPS, its last charts/SPS, process wall seconds)."""
    with tempfile.TemporaryDirectory(dir=workdir) as cwd:  # CleanRL writes runs/<run name>/ under its cwd
        launcher = [sys.executable, str(Path(__file__).resolve()), "--launch-cleanrl", str(cli.cleanrl_repo),
                    cli.env_id, cli.drift, "1"]
        wall = run(launcher + flags, cwd, cli.threads)
        (run_dir,) = Path(cwd, "runs").glob("*")
        events = scalar_points(run_dir, "charts/SPS")
        return sps_between(events), events[-1].value, wall


def has_compile():
    help_text = subprocess.run([sys.executable, str(ROOT / "algorithms" / "td3.py"), "--help"], capture_output=True,
                               text=True).stdout
    return "--compile" in help_text


def spread(values):
    return f"median {statistics.median(values):7.1f}  (min {min(values):.1f} .. max {max(values):.1f})"


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--launch-cleanrl":  # the launcher, started by cleanrl_sps()
        launch_cleanrl(*sys.argv[2:6], sys.argv[6:])
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cleanrl-repo", type=Path, required=True, help="a clone of github.com/vwxyzjn/cleanrl")
    parser.add_argument("--env-id", default="cheetah", help="a body of envs.make_env")
    parser.add_argument("--drift", default="periodic")
    parser.add_argument("--steps", type=int, default=5000, help="env steps a run")
    parser.add_argument("--learning-starts", type=int, default=1000, help="env steps of random actions first")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds")
    parser.add_argument("--threads", type=int, default=1, help="OMP_NUM_THREADS of both (0: the caller's)")
    parser.add_argument("--ours-extra", default="", help="more flags for our runs, one quoted string")
    parser.add_argument("--no-compile-config", action="store_true",
                        help="skip the third config (ours with --compile, measured when td3.py has that flag)")
    cli = parser.parse_args()
    if not (cli.cleanrl_repo / CLEANRL_SCRIPT).is_file():
        parser.error(f"--cleanrl-repo: no {CLEANRL_SCRIPT} in {cli.cleanrl_repo}")
    if not 0 <= cli.learning_starts < cli.steps - 100:
        parser.error("need 0 <= --learning-starts < --steps - 100 (CleanRL logs SPS every 100 learning steps)")
    cli.cleanrl_repo = cli.cleanrl_repo.resolve()
    ours, cleanrl = matched(cli)
    extra = shlex.split(cli.ours_extra)
    threads = cli.threads
    configs = {"ours": lambda workdir: ours_sps(ours + extra, workdir, threads),
               "cleanrl": lambda workdir: cleanrl_sps(cli, cleanrl, workdir)}
    if not cli.no_compile_config and "--compile" not in extra and has_compile():
        configs["ours --compile"] = lambda workdir: ours_sps(ours + extra + ["--compile"], workdir, threads)
    results = {kind: {name: [] for name in configs} for kind in ("learning", "own")}
    with tempfile.TemporaryDirectory() as workdir:
        for rnd in range(cli.rounds):
            for name, measure in configs.items():
                learning, own, wall = measure(workdir)
                results["learning"][name].append(learning)
                results["own"][name].append(own)
                print(f"round {rnd + 1}/{cli.rounds} {name:16s} learning {learning:7.1f} SPS, own {own:7.1f} SPS "
                      f"(process {wall:5.1f} s)", flush=True)
    threads = threads or os.environ.get("OMP_NUM_THREADS", "unset")
    print(f"\n{cli.env_id} ({cli.drift}), hidden 256, batch 256, {cli.steps} env steps a run of which "
          f"{cli.learning_starts} random, {cli.rounds} interleaved rounds, cpu, OMP_NUM_THREADS={threads}, "
          f"ours extra: {cli.ours_extra or '-'}")
    for kind, table in results.items():
        print(f"{kind} SPS")
        for name, values in table.items():
            print(f"  {name:16s} {spread(values)}  rounds: {', '.join(f'{v:.1f}' for v in values)}")
        base = statistics.median(table["cleanrl"])
        for name, values in table.items():
            if name != "cleanrl":
                per_round = [v / c for v, c in zip(values, table["cleanrl"])]
                print(f"  {name} / cleanrl = {statistics.median(values) / base:.3f} (of medians; per round "
                      f"{', '.join(f'{r:.3f}' for r in per_round)})")


if __name__ == "__main__":
    main()
