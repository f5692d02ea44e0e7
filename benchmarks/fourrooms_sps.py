"""Training throughput of the four-rooms agents: SPS of dqn_sf_sc.py (K = 9) against dqn_sf.py, and dqn.py's.

The paper measured 344 FPS for SF+SC (K = 9) against 470 for SF (ratio 0.73, Appendix "Computational
Complexity", four-rooms FPS table); this project's target for the stacked (K x N) consolidation step is a ratio
>= 0.9 (docs/consolidation.md). The scripts run as a user runs them, one
at a time, interleaved (dqn_sf, dqn_sf_sc, dqn, dqn_sf, ...) so that a change of machine load hits all of them,
with one config: paper network and batch (84x84, batch 32, an update every 16 steps), epsilon fixed at 0.1 (the
regime of 95 % of a paper run: a forward pass on most steps), learning from step 50 on. SPS is each run's
summary.json `sps`: env steps / training-loop seconds, evaluation excluded. Ratios are of medians.

    python benchmarks/fourrooms_sps.py [--reps 2] [--total-timesteps 500] [--obs-size 84] [--cuda]
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = ("dqn_sf", "dqn_sf_sc", "dqn")


def run(script, cli, workdir):
    flags = ["--total-timesteps", str(cli.total_timesteps), "--steps-per-task", str(cli.total_timesteps),
             "--learning-starts", "50", "--start-e", "0.1", "--end-e", "0.1", "--eval-frequency",
             str(cli.total_timesteps), "--eval-steps", "1", "--obs-size", str(cli.obs_size), "--no-progress",
             "--runs-dir", str(workdir), "--seed", "1", "--checkpoint-frequency", "0",
             "--cuda" if cli.cuda else "--no-cuda"]
    if script.endswith("_sc"):
        flags += ["--num-consolidation-variables", "9"]
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    subprocess.run([sys.executable, str(ROOT / "algorithms" / f"{script}.py"), *flags], check=True, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    (summary,) = Path(workdir).glob(f"*__{script}__*/summary.json")
    result = json.loads(summary.read_text())
    summary.unlink()
    return result["sps"]


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--total-timesteps", type=int, default=500)
    parser.add_argument("--obs-size", type=int, default=84)
    parser.add_argument("--cuda", action="store_true")
    cli = parser.parse_args()

    sps = {script: [] for script in SCRIPTS}
    with tempfile.TemporaryDirectory() as workdir:
        for rep in range(cli.reps):
            for script in SCRIPTS:
                sps[script].append(run(script, cli, workdir))
                print(f"rep {rep + 1}/{cli.reps} {script:10s} {sps[script][-1]:7.1f} SPS", flush=True)
    median = {script: statistics.median(values) for script, values in sps.items()}
    updates = (cli.total_timesteps - 50) // 16
    print(f"\n{cli.total_timesteps} env steps a run ({updates} updates), obs {cli.obs_size}x{cli.obs_size}, "
          f"{'cuda' if cli.cuda else 'cpu'}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}")
    for script in SCRIPTS:
        print(f"  {script:10s} median {median[script]:7.1f} SPS  ({', '.join(f'{v:.1f}' for v in sps[script])})")
    ratio = median["dqn_sf_sc"] / median["dqn_sf"]
    print(f"SF+SC / SF SPS ratio: {ratio:.3f} (target >= 0.9; paper 344 / 470 = {344 / 470:.3f})")
    print(f"SF / DQN SPS ratio:   {median['dqn_sf'] / median['dqn']:.3f}")
