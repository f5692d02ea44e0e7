"""Training SPS of every script at the paper's sizes, plain and compiled, as one table (docs/benchmarks.md).

Paper sizes are the scripts' defaults: the bodies on humanoid (hidden 1024, batch 1024, an update every 2 env
steps), four rooms at 84x84 (batch 32, an update every 16 env steps), SC at K = 9 and also K = 3 and 6 for
sf_sc / dqn_sf_sc. Only the start of learning is shortened (`--learning-starts`) and each run is cut to a few
hundred updates; evaluation runs once, at the end. The SPS of a run is that of its steady training phase
(script_sps.training_sps, from TensorBoard wall times): from update 50 (compiling, if any, and the random-action
steps are before it; PPO: from its second iteration) to the end of training, the final evaluation left out.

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

from script_sps import training_sps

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
        iteration = args.num_envs * args.num_steps
        steps = iteration * max(3, updates // 100 + 2)
        return common + ["--env-id", "humanoid", "--total-timesteps", str(steps), "--eval-frequency", str(steps),
                         "--eval-episodes", "1"], steps, iteration  # the first iteration compiles
    start = max(learning_starts, args.batch_size)
    steps = start + updates * args.train_frequency
    after = start + 50 * args.train_frequency  # the first 50 updates: compiling, if any
    if script in BODIES:
        return common + ["--env-id", "humanoid", "--drift", "periodic", "--learning-starts", str(start),
                         "--total-timesteps", str(steps), "--buffer-size", str(steps),
                         "--eval-frequency", str(steps), "--eval-episodes", "1"], steps, after
    return common + ["--learning-starts", str(start), "--total-timesteps", str(steps), "--steps-per-task",
                     str(steps), "--start-e", "0.1", "--end-e", "0.1", "--eval-frequency", str(steps),
                     "--eval-steps", "1"], steps, after


def run(script, extra, workdir, after):
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    with tempfile.TemporaryDirectory(dir=workdir) as runs:
        tic = time.time()
        result = subprocess.run([sys.executable, str(ROOT / "algorithms" / f"{script}.py"), *extra,
                                 "--runs-dir", runs], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True)
        if result.returncode:
            return None, None, f"exit {result.returncode}: {result.stderr.strip().splitlines()[-1:]}"
        (run_dir,) = Path(runs).iterdir()
        summary = json.loads((run_dir / "summary.json").read_text())
        sps = training_sps(run_dir, after)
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
                    extra, steps, after = flags(script, K, cli.updates, cli.learning_starts, cli.cuda)
                    sps, summary, note = run(script, extra + MODES[mode], workdir, after)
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
