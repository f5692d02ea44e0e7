"""What the consolidation chain costs inside a training loop, against what its step costs alone (docs/benchmarks.md).

td3.py's compiled updates (`one_graph_updates`, the scripts' --compile) on batches sampled from a replay buffer, in
one process, interleaved round by round: without a chain (TD3), and with td3_sc.py's chain over the critic (K = 9,
the authors' chain, independently initialised rows, the fused step) stored in float64 (the default) and in the
critic's float32 (`exact=False`), and, with --base-root, the chain of another checkout's consolidation.py. Each
round times --updates updates of every variant by the thread's CPU time (`time.thread_time`: what other processes
take of the cores is left out, what they do to the caches is not); printed: each variant's median over the rounds,
and the median over rounds of what the chain adds to an update (the variant less TD3 in the same round), beside
the chain's step timed alone on the same chain.

--plain times the scripts' default path instead: td3.py's eager update functions with fused Adam, and the chain's
plain step (the sweep move by move).

    python benchmarks/chain_in_loop.py --hidden-dim 64 --batch-size 64 --rounds 15
    python benchmarks/chain_in_loop.py --plain --rounds 30   # the default path
    python benchmarks/chain_in_loop.py --base-root ../before   # that checkout's chain beside this one's
"""
import argparse
import copy
import importlib.util
import os
import statistics
import sys
import time
import types

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "algorithms")]
import numpy as np  # noqa: E402
import torch  # noqa: E402

import consolidation  # noqa: E402
import td3  # noqa: E402

OBS, ACT, K = 17, 6, 9  # cheetah; td3_sc.py's default K


def chain_module(root):
    spec = importlib.util.spec_from_file_location(f"consolidation_{abs(hash(root))}", os.path.join(root,
                                                                                                 "consolidation.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def variant(hidden, module=None, exact=True, plain=False):
    """(critic step, actor step, chain or None): td3.py's compiled updates (plain: its eager ones, as its default
    path), the chain as td3_sc.py builds it."""
    torch.manual_seed(0)
    actor, qf = td3.Actor(OBS, ACT, hidden), td3.Critic(OBS, ACT, hidden)
    qf_target = copy.deepcopy(qf)
    q_optimizer = torch.optim.Adam(list(qf.parameters()), lr=1e-4, fused=plain)
    actor_optimizer = torch.optim.Adam(list(actor.parameters()), lr=1e-4, fused=plain)
    chain = None
    if module is not None:
        init = [list(td3.Critic(OBS, ACT, hidden).parameters()) for _ in range(K - 1)]
        chain = module.Consolidation(list(qf.parameters()), K, fused=not plain, init=init, exact=exact)
    args = types.SimpleNamespace(stddev=0.2, stddev_clip=0.3, tau=0.01)
    if plain:
        def critic_step(data):
            next_q_value = td3.td_target(data, actor, qf_target, args.stddev, args.stddev_clip)
            td3.update_critics(data, next_q_value, qf, q_optimizer)

        def actor_step(data):
            td3.update_actor(data, actor, qf, args.stddev, args.stddev_clip, actor_optimizer)
            td3.soft_update(qf, qf_target, args.tau)
        return critic_step, actor_step, chain
    steps = [td3.Compiled(fn, fullgraph=True) for fn in td3.one_graph_updates(actor, qf, qf_target, q_optimizer,
                                                                               actor_optimizer, args)]
    return (*steps, chain)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--hidden-dim", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--rounds", type=int, default=15, help="rounds (each variant once a round)")
    p.add_argument("--updates", type=int, default=1000, help="updates of each variant a round")
    p.add_argument("--buffer", type=int, default=200_000, help="replay entries sampled from")
    p.add_argument("--base-root", help="another checkout: its consolidation.py as one more variant")
    p.add_argument("--plain", action="store_true", help="the default path: eager updates, the chain's plain step")
    args = p.parse_args(argv)
    if min(args.hidden_dim, args.batch_size, args.rounds, args.updates, args.buffer) < 1:
        print("error: every size and count must be >= 1", file=sys.stderr)
        return 2
    if args.base_root and not os.path.isfile(os.path.join(args.base_root, "consolidation.py")):
        print(f"error: no consolidation.py in {args.base_root}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    rb = td3.ReplayBuffer(args.buffer, OBS, ACT, 3, 0.99, 0)
    rng = np.random.default_rng(0)
    rb.obs[:] = rng.standard_normal(rb.obs.shape)
    rb.next_obs[:], rb.actions[:], rb.rewards[:] = rb.obs, rng.uniform(-1, 1, rb.actions.shape), rng.random(rb.size)
    rb.full = True
    plain = dict(plain=args.plain)
    variants = {"td3": variant(args.hidden_dim, **plain),
                "chain float64": variant(args.hidden_dim, consolidation, **plain),
                "chain float32": variant(args.hidden_dim, consolidation, exact=False, **plain)}
    if args.base_root:
        variants["base chain float64"] = variant(args.hidden_dim, chain_module(args.base_root), **plain)

    def run(name, n):
        critic_step, actor_step, chain = variants[name]
        for _ in range(n):
            data = {k: torch.as_tensor(v) for k, v in rb.sample(args.batch_size).items()}
            critic_step(data)
            if chain is not None:
                chain.step()
            actor_step(data)

    for name in variants:  # compile, and open every recall mask (the last at update 2,561)
        run(name, 2600)
    times = {name: [] for name in variants}
    for r in range(args.rounds):
        for name in variants:
            tic = time.thread_time()
            run(name, args.updates)
            times[name].append((time.thread_time() - tic) / args.updates * 1e6)
        print(f"round {r + 1}/{args.rounds}: " + ", ".join(f"{n} {t[-1]:.0f}" for n, t in times.items()),
              file=sys.stderr)
    alone = {}
    for name, (_, _, chain) in variants.items():
        if chain is not None:
            tic = time.thread_time()
            for _ in range(args.updates):
                chain.step()
            alone[name] = (time.thread_time() - tic) / args.updates * 1e6
    print(f"{'plain' if args.plain else 'compiled'}, hidden {args.hidden_dim}, batch {args.batch_size}, K = {K}; us an "
          f"update (thread CPU time), median of "
          f"{args.rounds} rounds of {args.updates}:")
    for name, t in times.items():
        added = statistics.median(a - b for a, b in zip(t, times["td3"]))
        extra = "" if name == "td3" else (f"; the chain adds {added:.0f} in the loop (median of the rounds' "
                                          f"differences), its step alone {alone[name]:.0f}")
        print(f"  {name}: {statistics.median(t):.0f} [{min(t):.0f}..{max(t):.0f}]{extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
