"""How the two consolidation chains respond: the numbers and the figure of docs/consolidation.md.

For chain="authors" (the default) and chain="paper", at K = 3, 6, 9 (one scalar parameter, no clip: the
response of a linear chain does not depend on the network):
  - the timescales of u_1..u_K (Consolidation.timescales, updates);
  - the steady push: u_1's displacement after 47,500 updates of a push of 1e-4 per update (the gradient moving
    u_1 the same way every update), as a fraction of the unchained displacement 4.75; from a chain at rest, the
    authors' recall masks opening on their schedule;
  - the leak's half-life: with nothing driving u_1, updates for the chain's slowest mode to halve (every mask
    open);
  - the steady state with u_1 held (K = 3, 5, 6, 9): the fixed point of u_2..u_K, as 1 - u_k / u_1, the decay
    the chain then applies to u_1 each update (u_1 <- (1 - decay) u_1, toward the leak's 0), and the half-life in
    which u_2..u_K settle there (their start, an independent draw included, fading);
and a figure, docs/consolidation/chain_response.png: u_1..u_K at K = 9 after a step change (u_1 held at 1 from
update 0, the rest starting at 0) and under the steady push, both chains.

    python benchmarks/chain_response.py [--out docs/consolidation/chain_response.png] [--no-figure]
"""
import argparse
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import torch  # noqa: E402

from consolidation import Consolidation  # noqa: E402

CHAINS, KS, PUSH, PUSH_UPDATES = ("authors", "paper"), (3, 6, 9), 1e-4, 47_500


def chain(name, K):
    return Consolidation([torch.zeros(1, dtype=torch.float64)], K, chain=name, clip=None)


def simulate(cons, updates, drive, record=None):
    """(updates + 1, K) rows over time of the linear chain: before each update, drive(u) sets u_1^{t+1/2}; the
    step matrix follows the recall mask of each update count. record: the update counts to keep (default all)."""
    K = cons.num_variables
    timescales = cons.timescales.tolist()
    u, out, keep = np.zeros(K), [], set(range(updates + 1)) if record is None else set(record)
    matrices = {}
    for n in range(updates + 1):
        if n in keep:
            out.append(u.copy())
        if n == updates:
            break
        mask = (1,) + tuple(int(cons.chain == "paper" or t < n) for t in timescales[:-1])
        if mask not in matrices:
            matrices[mask] = cons.step_matrix(mask).numpy()
        drive(u)
        u = matrices[mask] @ u
    return np.array(out)


def push(u):
    u[0] += PUSH


def hold(u):
    u[0] = 1.0


def half_life(cons):
    """Updates for the slowest mode of the undriven chain (every mask open) to halve."""
    lam = max(abs(np.linalg.eigvals(cons.step_matrix().numpy())))
    return math.log(0.5) / math.log(lam)


def steady_state(cons):
    """(profile [1 - u_k / u_1, k = 2..K], decay) of the chain's fixed point with u_1 held at 1 before each step:
    rows u_2..u_K of one step without clip (every mask open) map to themselves, and u_1 goes to 1 - decay."""
    m = cons.step_matrix()
    u = torch.linalg.solve(m[1:, 1:] - torch.eye(len(m) - 1, dtype=m.dtype), -m[1:, 0])
    return [float(1 - v) for v in u], float(1 - m[0, 0] - m[0, 1:] @ u)


def settle_half_life(cons):
    """Updates for u_2..u_K to halve their distance to the steady state with u_1 held (every mask open): the slowest
    mode of the step matrix without u_1's row and column."""
    lam = max(abs(np.linalg.eigvals(cons.step_matrix().numpy()[1:, 1:])))
    return math.log(0.5) / math.log(lam)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                                      "docs", "consolidation", "chain_response.png"))
    parser.add_argument("--no-figure", action="store_true", help="print the numbers only")
    args = parser.parse_args()

    for name in CHAINS:
        for K in KS:
            c = chain(name, K)
            ts = ", ".join(f"{t:,.0f}" for t in c.timescales.tolist())
            u = simulate(c, PUSH_UPDATES, push, record=[PUSH_UPDATES])[-1]
            print(f"{name:7s} K={K}: timescales {ts}; steady push u_1 {u[0] / (PUSH * PUSH_UPDATES):.4f} of unchained; "
                  f"leak half-life {half_life(c):,.0f} updates")
    for name in CHAINS:
        for K in (3, 5, 6, 9):
            profile, decay = steady_state(chain(name, K))
            print(f"{name:7s} K={K}: steady state with u_1 held, 1 - u_k / u_1: "
                  + ", ".join(f"{v:.4f}" for v in profile) + f"; decays u_1 by {decay:.3e} an update "
                  f"(1 / decay = {1 / decay:,.0f} updates); settles with a half-life of "
                  f"{settle_half_life(chain(name, K)):,.0f} updates")
    # cross-check of the matrix simulation against Consolidation.step itself (masks included), K = 9
    for name in CHAINS:
        c = chain(name, 9)
        for _ in range(PUSH_UPDATES):
            c.live.add_(PUSH)
            c.step()
        print(f"check {name} K=9 with Consolidation.step: u_1 {c.live.item() / (PUSH * PUSH_UPDATES):.4f}")
    if args.no_figure:
        return

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    K = 9
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), sharey="row")  # the same scale for both chains
    times = np.unique(np.geomspace(1, 2e6, 400).astype(int))
    for col, name in enumerate(CHAINS):
        c = chain(name, K)
        step = simulate(c, int(times[-1]), hold, record=times)
        steady = simulate(c, PUSH_UPDATES, push)
        colors = plt.cm.viridis(np.linspace(0, 0.9, K))
        for k in range(K):
            axes[0, col].semilogx(times, step[:, k], color=colors[k], label=f"u_{k + 1}")
            axes[1, col].plot(np.arange(PUSH_UPDATES + 1), steady[:, k], color=colors[k], label=f"u_{k + 1}")
        axes[1, col].plot(PUSH * np.arange(PUSH_UPDATES + 1), "k--", lw=1, label="unchained")
        axes[0, col].set_title(f"{name} chain, K = 9: u_1 held at 1 from update 0")
        axes[1, col].set_title(f"{name} chain, K = 9: u_1 pushed by 1e-4 per update")
        axes[1, col].set_xlabel("updates")
        axes[1, col].set_yscale("log")
        axes[1, col].set_ylim(1e-6, 10)
    axes[0, 0].set_ylabel("u_k")
    axes[1, 0].set_ylabel("u_k (log)")
    axes[0, 1].legend(fontsize=7, ncol=3)
    axes[1, 1].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"figure: {args.out}")


if __name__ == "__main__":
    main()
