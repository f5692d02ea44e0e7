"""Training SPS of every script at the paper's sizes, plain and compiled, as one table (docs/benchmarks.md).

Paper sizes are the scripts' defaults: the bodies on humanoid (hidden 1024, batch 1024, an update every 2 env
steps), four rooms at 84x84 (batch 32, an update every 16 env steps), SC at K = 9 and also K = 3 and 6 for
sf_sc / dqn_sf_sc. Only the start of learning is shortened (`--learning-starts`) and each run is cut to a few
hundred updates; evaluation runs once, at the end. The SPS of a run is that of its steady training phase: env
steps per second from the `charts/SPS` point logged at update 100 (compiling, if any, and the random-action
steps are before it) to the end of training (the last TensorBoard point, less the final evaluation's time).

Modes: plain (the reference code), compile (`--compile`: the update functions under torch.compile, the fused
consolidation step), cudagraphs (`--compile --cudagraphs`, CUDA only). The paper's FPS (four rooms on an A100,
Appendix R) is printed beside the four-rooms rows.

    python benchmarks/paper_scale.py                                 # CPU: every script, plain and compile
    python benchmarks/paper_scale.py --cuda --modes plain compile cudagraphs --json sps.json   # a GPU
    python benchmarks/paper_scale.py --scripts td3 sf_sc --modes plain --updates 150
"""
import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BODIES = ["td3", "td3_sc", "td3_ewc", "td3_cbp", "td3_plast", "sf", "sf_sc", "sf_ewc", "sf_sc_xattn", "ppo"]
FOURROOMS = ["dqn", "dqn_sc", "dqn_ewc", "dqn_cbp", "dqn_plast", "dqn_sf", "dqn_sf_sc", "dqn_sf_ewc",
             "dqn_sf_sc_xattn"]
K_SWEEP = {"sf_sc": (3, 6, 9), "dqn_sf_sc": (3, 6, 9)}  # the paper's K sweep; other SC scripts at K = 9
# four rooms FPS on an A100 (paper Appendix R): DQN, SF, SF+SC at K = 3, 6, 9
PAPER_FPS = {("dqn", 9): 502, ("dqn_sf", 9): 470, ("dqn_sf_sc", 3): 417, ("dqn_sf_sc", 6): 377, ("dqn_sf_sc", 9): 344}
MODES = {"plain": [], "compile": ["--compile"], "cudagraphs": ["--compile", "--cudagraphs"]}


def defaults(script):
    """The script's Args() defaults (importing it runs nothing: its main loop is under __main__)."""
    spec = importlib.util.spec_from_file_location(f"script_{script}", ROOT / "algorithms" / f"{script}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.Args()


def flags(script, K, updates, learning_starts, cuda):
    """Paper-size flags for a short run with about `updates` gradient updates after learning starts."""
    args = defaults(script)
    common = ["--no-progress", "--checkpoint-frequency", "0", "--seed", "1", "--cuda" if cuda else "--no-cuda"]
    if hasattr(args, "num_consolidation_variables"):
        common += ["--num-consolidation-variables", str(K)]
    if script == "ppo":  # on-policy: SPS points once an iteration; updates = iterations here
        steps = args.num_envs * args.num_steps * max(3, updates // 100 + 2)
        return common + ["--env-id", "humanoid", "--total-timesteps", str(steps), "--eval-frequency", str(steps),
                         "--eval-episodes", "1"], steps
    start = max(learning_starts, args.batch_size)
    steps = start + updates * args.train_frequency
    if script in BODIES:
        return common + ["--env-id", "humanoid", "--drift", "periodic", "--learning-starts", str(start),
                         "--total-timesteps", str(steps), "--buffer-size", str(steps),
                         "--eval-frequency", str(steps), "--eval-episodes", "1"], steps
    return common + ["--learning-starts", str(start), "--total-timesteps", str(steps), "--steps-per-task",
                     str(steps), "--start-e", "0.1", "--end-e", "0.1", "--eval-frequency", str(steps),
                     "--eval-steps", "1"], steps


def steady_sps(run_dir, skip):
    """Env steps per second from charts/SPS point number `skip` (the first is at update 100; PPO's first, after
    its first iteration, is skipped: compiling is in it) to the end of training, from the TensorBoard events'
    wall times (the final evaluation's time taken out)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    points = events.Scalars("charts/SPS")
    summary = json.loads((Path(run_dir) / "summary.json").read_text())
    first = points[skip]
    end = max(e.wall_time for tag in events.Tags()["scalars"] for e in events.Scalars(tag))
    return (summary["global_step"] - first.step) / (end - summary["eval_time_s"] - first.wall_time), summary


def run(script, extra, workdir):
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    with tempfile.TemporaryDirectory(dir=workdir) as runs:
        tic = time.time()
        result = subprocess.run([sys.executable, str(ROOT / "algorithms" / f"{script}.py"), *extra,
                                 "--runs-dir", runs], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True)
        if result.returncode:
            return None, None, f"exit {result.returncode}: {result.stderr.strip().splitlines()[-1:]}"
        (run_dir,) = Path(runs).iterdir()
        sps, summary = steady_sps(run_dir, skip=1 if script == "ppo" else 0)
        return sps, summary, f"{time.time() - tic:.0f} s"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scripts", nargs="+", default=BODIES + FOURROOMS, help="script names (default: all)")
    parser.add_argument("--modes", nargs="+", choices=tuple(MODES), default=["plain", "compile"])
    parser.add_argument("--updates", type=int, default=200, help="gradient updates a run (>= 150)")
    parser.add_argument("--learning-starts", type=int, default=1024, help="random-action steps (>= batch size)")
    parser.add_argument("--cuda", action="store_true", help="run on the GPU (default: the CPU)")
    parser.add_argument("--json", default=None, help="also write the rows to this JSON file")
    cli = parser.parse_args()
    unknown = [s for s in cli.scripts if s not in BODIES + FOURROOMS]
    if unknown or cli.updates < 150 or ("cudagraphs" in cli.modes and not cli.cuda):
        parser.error(f"unknown scripts {unknown}" if unknown else "--updates must be >= 150" if cli.updates < 150
                     else "cudagraphs needs --cuda")
    rows = []
    print("| script | K | mode | SPS | compile s | paper FPS (A100) |\n| --- | ---: | --- | ---: | ---: | ---: |",
          flush=True)
    with tempfile.TemporaryDirectory() as workdir:
        for script in cli.scripts:
            for K in K_SWEEP.get(script, (9,)):
                for mode in cli.modes:
                    extra, steps = flags(script, K, cli.updates, cli.learning_starts, cli.cuda)
                    sps, summary, note = run(script, extra + MODES[mode], workdir)
                    paper = PAPER_FPS.get((script, K), "")
                    compile_s = summary.get("compile_time_s", 0.0) if summary else None
                    sc = "--num-consolidation-variables" in extra
                    rows.append(dict(script=script, K=K if sc else None, mode=mode, sps=sps,
                                     compile_time_s=compile_s, steps=steps, paper_fps=paper or None, note=note,
                                     device=summary["device"] if summary else None))
                    shown = "failed: " + note if sps is None else f"{sps:.1f}"
                    print(f"| {script} | {K if sc else '-'} | {mode} | {shown} | "
                          f"{'' if compile_s is None else f'{compile_s:.0f}'} | {paper} |", flush=True)
    if cli.json:
        Path(cli.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
