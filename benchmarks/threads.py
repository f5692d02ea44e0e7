"""What more torch threads buy: one TD3 update (target, critic, actor, soft update) at 1 and 2 threads, in process.

The update functions are td3.py's own, on humanoid's sizes (obs 67, actions 21) with fused Adam as the script
builds it, at each --sizes hidden/batch pair. The thread counts take turns over --blocks blocks of updates and
each keeps its fastest block (other load slows a block down, never speeds it up). The scripts' --threads default
(docs/benchmarks.md#threads) comes from this measurement.

    python benchmarks/threads.py
    python benchmarks/threads.py --sizes 1024 256 64 --threads 1 2 --blocks 4
"""
import argparse
import copy
import importlib.util
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # td3.py imports envs


def load_td3():
    spec = importlib.util.spec_from_file_location("td3", ROOT / "algorithms" / "td3.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["td3"] = module
    spec.loader.exec_module(module)
    return module


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1024, 256, 64], help="hidden = batch sizes")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--blocks", type=int, default=4)
    cli = parser.parse_args()
    td3, obs_dim, act_dim = load_td3(), 67, 21
    for size in cli.sizes:
        torch.manual_seed(0)
        actor, qf = td3.Actor(obs_dim, act_dim, size), td3.Critic(obs_dim, act_dim, size)
        qf_target = copy.deepcopy(qf)
        q_opt = torch.optim.Adam(qf.parameters(), 1e-4, fused=True)
        actor_opt = torch.optim.Adam(actor.parameters(), 1e-4, fused=True)
        data = {"obs": torch.randn(size, obs_dim), "actions": torch.rand(size, act_dim) * 2 - 1,
                "next_obs": torch.randn(size, obs_dim), "returns": torch.randn(size), "discounts": torch.rand(size)}

        def update():
            y = td3.td_target(data, actor, qf_target, 0.2, 0.3)
            td3.update_critics(data, y, qf, q_opt)
            td3.update_actor(data, actor, qf, 0.2, 0.3, actor_opt)
            td3.soft_update(qf, qf_target, 0.01)

        n = max(3, int(2e7 // size**2))  # ~0.1-1 s a block
        best = dict.fromkeys(cli.threads, float("inf"))
        for _ in range(cli.blocks):
            for threads in cli.threads:
                torch.set_num_threads(threads)
                update()
                tic = time.perf_counter()
                for _ in range(n):
                    update()
                best[threads] = min(best[threads], (time.perf_counter() - tic) / n * 1e3)
        first = best[cli.threads[0]]
        print(f"hidden / batch {size}: ms an update " + ", ".join(
            f"{t} thread(s) {ms:.2f} ({first / ms:.2f}x)" for t, ms in best.items()), flush=True)


if __name__ == "__main__":
    main()
