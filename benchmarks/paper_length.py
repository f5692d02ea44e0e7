"""The paper's run length on one core: a measured part of a 2M-step run, projected to the whole run.

Each script runs as a user runs it, at a small width (--hidden-dim / --batch-size, default 64) with the paper's
schedule otherwise: cheetah, periodic severe drift (period 250,000, a mass change every 10 episodes), learning
from step 5,000, an update every 2 env steps, replay 1M, an evaluation of 10 episodes every 10,000 steps; cut to
--steps env steps (default 40,000: 3 evaluations inside the measured span). From the run:
  training SPS    env steps a second of the steady training loop (TensorBoard wall times of drift/value, from
                  step 6,000 to the end), the evaluations inside that span taken out
  s / evaluation  summary.json's eval_time_s over its number of evaluations (10 episodes, 10,000 env steps each)
  projection      setup, the random phase and --compile's compile time as measured, (2M - 5,000) / training SPS,
                  and 200 evaluations
--base-root times another checkout's scripts beside this one's (interleaved, one run each a round), so a change
can be read as a ratio measured side by side.

    python benchmarks/paper_length.py --scripts td3 sf_sc
    python benchmarks/paper_length.py --scripts td3 sf_sc --extra=--compile   # this checkout's runs compiled
    git worktree add ../before <commit> && python benchmarks/paper_length.py --scripts td3 sf_sc --base-root ../before
"""
import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

from script_sps import ROOT, scalar_points

TOTAL, START, EVAL_EVERY, EPISODES = 2_000_000, 5_000, 10_000, 10


def flags(steps, hidden, batch):
    return ["--env-id", "cheetah", "--drift", "periodic", "--severity", "severe", "--seed", "1", "--hidden-dim",
            str(hidden), "--batch-size", str(batch), "--total-timesteps", str(steps), "--learning-starts", str(START),
            "--eval-frequency", str(EVAL_EVERY), "--eval-episodes", str(EPISODES), "--checkpoint-frequency", "0",
            "--no-progress", "--no-cuda"]


def measure(root, script, argv, workdir):
    """One run of <root>/algorithms/<script>.py; (training SPS, seconds an evaluation, seconds before learning)."""
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    env["OMP_NUM_THREADS"] = "1"  # one core (this checkout's scripts default to --threads 1 anyway)
    with tempfile.TemporaryDirectory(dir=workdir) as runs:
        subprocess.run([sys.executable, str(Path(root) / "algorithms" / f"{script}.py"), *argv, "--runs-dir", runs],
                       check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        (run_dir,) = Path(runs).iterdir()
        summary = json.loads((run_dir / "summary.json").read_text())
        points = scalar_points(run_dir, "drift/value")
        steady = [e for e in points if e.step >= START + 1000]
        per_eval = summary["eval_time_s"] / len(summary["eval_steps"])
        inside = sum(steady[0].step <= s < steady[-1].step for s in summary["eval_steps"])  # evals in the span
        seconds = steady[-1].wall_time - steady[0].wall_time - inside * per_eval
        before = [e for e in points if e.step <= START]
        # the clock's start (summary wall time less the loop) is not in TensorBoard: setup + random phase from
        # the run's own numbers, the wall time less the loop's measured part and the evaluations
        setup = summary["wall_time_s"] - (points[-1].wall_time - before[0].wall_time) - summary["eval_time_s"]
        random_phase = before[-1].wall_time - before[0].wall_time
        compiling = summary.get("compile_time_s", 0.0)  # at the first updates: outside the steady span
        return (steady[-1].step - steady[0].step) / seconds, per_eval, max(setup, 0.0) + random_phase + compiling


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scripts", nargs="+", default=["td3", "sf_sc"])
    parser.add_argument("--steps", type=int, default=40_000, help="env steps of each measured run (>= 20,000)")
    parser.add_argument("--hidden-dim", type=int, default=64)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--rounds", type=int, default=1, help="interleaved rounds (the median is projected)")
    parser.add_argument("--base-root", default=None, help="also time this checkout's scripts, side by side")
    parser.add_argument("--extra", default="", help="more flags for this checkout's runs: --extra=\"FLAGS\"")
    cli = parser.parse_args()
    if cli.steps < 20_000 or cli.steps % EVAL_EVERY:
        parser.error("--steps must be a multiple of 10,000 and >= 20,000")
    if cli.base_root and not (Path(cli.base_root) / "algorithms").is_dir():
        parser.error(f"--base-root {cli.base_root}: no algorithms/ folder there")
    roots = [("this", ROOT)] + ([("base", Path(cli.base_root).resolve())] if cli.base_root else [])
    argv = flags(cli.steps, cli.hidden_dim, cli.batch_size)
    results = {(name, script): [] for name, _ in roots for script in cli.scripts}
    with tempfile.TemporaryDirectory() as workdir:
        for r in range(cli.rounds):
            for script in cli.scripts:
                for name, root in roots:
                    extra = shlex.split(cli.extra) if name == "this" else []
                    results[name, script].append(measure(root, script, argv + extra, workdir))
                    sps, per_eval, before = results[name, script][-1]
                    print(f"round {r + 1}: {script} ({name}): training {sps:.0f} SPS, {per_eval:.1f} s an "
                          f"evaluation, {before:.0f} s setup, random phase and compiling", flush=True)
    print(f"\n2M steps at hidden {cli.hidden_dim}, batch {cli.batch_size}{(' ' + cli.extra) if cli.extra else ''}, "
          f"projected from {cli.steps} steps "
          f"({cli.rounds} round(s), median), load average {os.getloadavg()[0]:.1f} at the end:")
    print("| script | checkout | training SPS | training min | s / evaluation | evaluations min | total min |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for (name, script), runs in results.items():
        sps, per_eval, before = (sorted(values)[len(values) // 2] for values in zip(*runs))
        train, evals = (TOTAL - START) / sps / 60, TOTAL // EVAL_EVERY * per_eval / 60
        print(f"| {script} | {name} | {sps:.0f} | {train:.1f} | {per_eval:.2f} | {evals:.1f} | "
              f"{train + evals + before / 60:.1f} |")


if __name__ == "__main__":
    main()
