"""Training throughput of algorithm scripts side by side: SPS of each method against its base, in one run.

Each script runs as a user runs it, one at a time, interleaved (base, method, base, method, ... per round) so that
a change of machine load hits all of them; SPS is that of each run's training loop once it runs steadily
(training_sps: from TensorBoard wall times, start-up, the first updates, where --compile compiles, and the final
evaluation left out; a short four-rooms run spends a large part of its wall time starting up). Each round gives
a ratio method / base of two runs side by side; printed: the median over rounds, its min and max, every
round's ratio, and the ratio of each config's fastest run (best of the rounds: what other load disturbs least).

Families (the config every run of a family shares):
  bodies     cheetah, hidden 256, batch 256 (--hidden-dim, --batch-size), learning from step 1000, one evaluation
             episode at the end
  fourrooms  the paper network (84x84, batch 32, an update every 16 steps), epsilon fixed at 0.1 (most of a
             paper run), learning from step 50, a one-step evaluation at the end

    python benchmarks/script_sps.py --family bodies --pairs td3:td3_sc sf:sf_sc [--reps 2] [--steps 6000]
    python benchmarks/script_sps.py --family fourrooms --pairs dqn_sf:dqn_sf_sc --steps 2000
    python benchmarks/script_sps.py --family bodies --pairs sf:sf_sc --extra="--num-consolidation-variables 3"
    python benchmarks/script_sps.py --family bodies --pairs td3:td3 sf:sf --extra=--compile  # compiled / plain
    python benchmarks/script_sps.py --family bodies --pairs sf:sf_sc --base-extra=--compile --extra=--compile
    git worktree add ../before <commit>   # then: this checkout's scripts against that commit's, side by side
    python benchmarks/script_sps.py --family bodies --pairs td3:td3 sf_sc:sf_sc --base-root ../before \
        --hidden-dim 64 --batch-size 64 --threads 1

--base-root runs every base of a pair from another checkout's algorithms/ (a pair td3:td3 then times this
checkout's td3.py against that one's). --threads sets OMP_NUM_THREADS for every run, so scripts from before the
--threads flag run with the same thread count (this checkout's scripts also take --threads, default 1).
"""
import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def family_flags(family, steps, cuda, hidden=256, batch=256):
    device = ["--cuda" if cuda else "--no-cuda"]
    common = ["--total-timesteps", str(steps), "--no-progress", "--seed", "1", "--checkpoint-frequency", "0", *device]
    if family == "bodies":
        return common + ["--env-id", "cheetah", "--drift", "periodic", "--hidden-dim", str(hidden), "--batch-size", str(batch),
                         "--learning-starts", "1000", "--buffer-size", str(steps), "--eval-frequency", str(steps),
                         "--eval-episodes", "1"]
    return common + ["--steps-per-task", str(steps), "--learning-starts", "50", "--start-e", "0.1", "--end-e", "0.1",
                     "--eval-frequency", str(steps), "--eval-steps", "1"]


def scalar_points(run_dir, tag):
    """A run's TensorBoard points of `tag` (step, value, wall_time), in step order."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    return sorted(events.Scalars(tag), key=lambda event: event.step)


def sps_between(points):
    """Env steps per second from the first to the last of `points`, by their wall times."""
    first, last = points[0], points[-1]
    return (last.step - first.step) / (last.wall_time - first.wall_time)


def training_sps(run_dir, after):
    """Env steps per second of a finished run's training loop, from the TensorBoard wall times of its drift/value
    points (logged every 100 env steps and at episode ends): from the first point at or after env step `after`
    to the last. Start-up (imports, env and network building), the first updates (where --compile compiles)
    and the final evaluation (after the last point) are left out, unlike the summary's `sps`."""
    points = [e for e in scalar_points(run_dir, "drift/value") if e.step >= after]
    if len(points) < 2 or points[-1].step == points[0].step:
        raise RuntimeError(f"{run_dir}: fewer than two drift/value points after step {after}; run longer")
    return sps_between(points)


def warmup_steps(family):
    """Env steps before training_sps starts counting: learning starts, then ~10 updates (compiling, if any)."""
    return 1000 + 200 if family == "bodies" else 50 + 400


def sps(script, flags, workdir, after, root=ROOT, threads=0):
    """Run <root>/algorithms/<script>.py once with `flags` (OMP_NUM_THREADS=threads if threads); the training SPS
    of its loop after env step `after`."""
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    with tempfile.TemporaryDirectory(dir=workdir) as runs:
        subprocess.run([sys.executable, str(Path(root) / "algorithms" / f"{script}.py"), *flags, "--runs-dir", runs],
                       check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        (summary,) = Path(runs).glob("*/summary.json")
        if json.loads(summary.read_text())["status"] != "ok":
            raise RuntimeError(f"{script} {' '.join(flags)}: status {json.loads(summary.read_text())['status']}")
        return training_sps(summary.parent, after)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--family", choices=("bodies", "fourrooms"), required=True)
    parser.add_argument("--pairs", nargs="+", required=True, help="base:method pairs of script names")
    parser.add_argument("--reps", type=int, default=5, help="interleaved rounds")
    parser.add_argument("--steps", type=int, default=None, help="env steps a run (bodies 6000, fourrooms 2000)")
    parser.add_argument("--extra", default="", help="more flags for the method runs: --extra=\"FLAGS\"")
    parser.add_argument("--base-extra", default="", help="more flags for the base runs: --base-extra=\"FLAGS\"")
    parser.add_argument("--base-root", default=None, help="run the bases from this checkout's algorithms/")
    parser.add_argument("--hidden-dim", type=int, default=256, help="bodies: hidden width of every run")
    parser.add_argument("--batch-size", type=int, default=256, help="bodies: batch size of every run")
    parser.add_argument("--threads", type=int, default=0, help="OMP_NUM_THREADS of every run (0: the caller's)")
    parser.add_argument("--cuda", action="store_true")
    cli = parser.parse_args()
    if cli.base_root and not (Path(cli.base_root) / "algorithms").is_dir():
        parser.error(f"--base-root {cli.base_root}: no algorithms/ folder there")
    pairs = [tuple(pair.split(":")) for pair in cli.pairs]
    if any(len(pair) != 2 for pair in pairs):
        parser.error("--pairs takes base:method, e.g. td3:td3_sc")
    steps = cli.steps or (6000 if cli.family == "bodies" else 2000)
    flags = family_flags(cli.family, steps, cli.cuda, cli.hidden_dim, cli.batch_size)
    # a config is a checkout, a script and its extra flags: td3:td3 --extra=--compile compares a script with itself
    # compiled, td3:td3 --base-root ../before this checkout's td3.py with that one's
    base_root = Path(cli.base_root).resolve() if cli.base_root else ROOT
    pairs = [((base_root, base, cli.base_extra), (ROOT, method, cli.extra)) for base, method in pairs]
    configs = list(dict.fromkeys(config for pair in pairs for config in pair))
    label = {config: " ".join(part for part in config[1:] if part) + (" (base root)" if config[0] != ROOT else "")
             for config in configs}
    results = {config: [] for config in configs}
    with tempfile.TemporaryDirectory() as workdir:
        for rep in range(cli.reps):
            for config in configs:
                root, script, extra = config
                results[config].append(sps(script, flags + shlex.split(extra), workdir, warmup_steps(cli.family),
                                           root, cli.threads))
                print(f"round {rep + 1}/{cli.reps} {label[config]:28s} {results[config][-1]:8.1f} SPS", flush=True)
    sizes = f"hidden {cli.hidden_dim}, batch {cli.batch_size}, " if cli.family == "bodies" else ""
    threads = cli.threads or os.environ.get("OMP_NUM_THREADS", "unset")
    print(f"\n{cli.family}, {sizes}{steps} env steps a run, {cli.reps} interleaved rounds, "
          f"{'cuda' if cli.cuda else 'cpu'}, OMP_NUM_THREADS={threads}"
          + (f", bases from {base_root}" if cli.base_root else ""))
    for base, method in pairs:  # each round's ratio is of two runs side by side; its spread says what a rerun moves
        ratios = [m / b for m, b in zip(results[method], results[base])]
        print(f"  {label[method]:28s} / {label[base]:16s} = {statistics.median(ratios):.3f} median of rounds "
              f"(min {min(ratios):.3f}, max {max(ratios):.3f}; rounds {' '.join(f'{r:.3f}' for r in ratios)}); "
              f"median SPS {statistics.median(results[method]):.1f} / {statistics.median(results[base]):.1f}; best "
              f"{max(results[method]):.1f} / {max(results[base]):.1f} = {max(results[method]) / max(results[base]):.3f}")


if __name__ == "__main__":
    main()
