"""How much does synaptic consolidation cost? (docs/consolidation.md; the paper reports SC as the slowest method.)

(a) Consolidation.step of both chains at K = 3, 6, 9 on the paper-size SF side of SF+SC for humanoid (N =
    2,255,902), timed side by side (interleaved reps) with one plain copy of the chain's storage (the float64 rows
    u_2..u_K and the live fp32 u_1, into a second buffer): the paper chain (chain="paper": plain, fused, and
    exact=False, the all-fp32 chain used before) and the authors' chain (chain="authors", the default: the plain
    move-by-move sweep with its clip, and the fused one, whose clip is checked by bounds; independently initialised
    hidden rows, as the scripts). fused = Consolidation(..., fused=True), one compiled in-place pass, the scripts'
    --compile. Target: fused <= 1.5x a copy, both chains. For scale, one Adam update of the same parameters on a
    batch of 256 ("update"). Printed: the statistic over the reps and, for the ratios, their spread over 5 equal
    blocks of the reps.
(b) SPS of sf_sc.py against sf.py at K = 3, 6, 9, both plain or both with --compile (--skip-sps leaves it out).

    python benchmarks/consolidation_overhead.py [--reps 50] [--device cpu|cuda] [--stat median|min] [--threads T]
                                                [--ks 3 6 9] [--skip-sps] [--sps-reps 5] [--compile]
"""
import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

from consolidation import Consolidation  # noqa: E402

OBS_DIM, ACT_DIM, W_DIM, SF_DIM, HIDDEN = 67, 21, 10, 10, 1024  # humanoid, paper table "Simple SF with SC"


def sf_side(device):
    """What SF+SC consolidates: the feature-task net plus the twin SF heads (not the actor, not w)."""
    feature_task = nn.Sequential(nn.Linear(OBS_DIM + W_DIM + ACT_DIM, HIDDEN), nn.LayerNorm(HIDDEN), nn.Tanh(),
                                 nn.Linear(HIDDEN, SF_DIM))
    heads = [nn.Sequential(nn.Linear(SF_DIM, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN), nn.ReLU(),
                           nn.Linear(HIDDEN, SF_DIM)) for _ in range(2)]
    return nn.ModuleList([feature_task, *heads]).to(device)


def timed(fn, device):
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - t0


STEPS = ("paper", "paper fused", "paper fp32", "authors", "authors fused")


def step_vs_copy(K, reps, device):
    """N, and per function (the STEPS, copy, update) the list of its timed seconds."""
    net = sf_side(device)  # on its final device before Consolidation (the params become views of its buffer)
    chains = []
    for name in STEPS:
        params = list((net if not chains else sf_side(device)).parameters())
        kw = dict(chain=name.split()[0], fused="fused" in name, exact="fp32" not in name)
        if kw["chain"] == "authors":  # independently initialised hidden rows, as the scripts
            kw["init"] = [list(sf_side(device).parameters()) for _ in range(K - 1)]
        chains.append(Consolidation(params, num_variables=K, **kw))
    cons = chains[0]
    src = (cons.hidden.clone(), cons.live.clone())
    dst = tuple(torch.empty_like(t) for t in src)

    def copy():
        for d, s in zip(dst, src):
            d.copy_(s)

    opt = torch.optim.Adam(net.parameters(), lr=3e-4)
    x = torch.randn(256, OBS_DIM + W_DIM + ACT_DIM, device=device)

    def update():  # for scale: one Adam step of the SF side on a batch of 256 (forward, backward, step)
        h = net[0](x)
        opt.zero_grad()
        sum(head(h).square().mean() for head in net[1:]).backward()
        opt.step()

    fns = (*(c.step for c in chains), copy, update)
    for _ in range(3):  # warm up allocator / kernels (the fused steps compile at their first call)
        for fn in fns:
            fn()
    times = [[] for _ in fns]
    for _ in range(reps):  # interleaved so all see the same machine load
        for t, fn in zip(times, fns):
            t.append(timed(fn, device))
    assert chains[-1].fallbacks == 0  # the authors' fused step never fell back to the plain sweep here
    return cons.live.numel(), times


def spread(num, den, stat, blocks=5):
    """min and max over `blocks` equal slices of the reps of stat(num) / stat(den): what a shorter rerun moves."""
    n = len(num) // blocks
    if n == 0:
        return float("nan"), float("nan")
    ratios = [stat(num[i * n:(i + 1) * n]) / stat(den[i * n:(i + 1) * n]) for i in range(blocks)]
    return min(ratios), max(ratios)


def sps_ratio(device=torch.device("cpu"), ks=(3, 6, 9), reps=5, steps=6000, compile=False):
    """(b) SPS of sf_sc.py against sf.py at K = 3, 6, 9 (paper: four rooms FPS SF 470, SF+SC 344 at K=9).

    Short cheetah runs of the real scripts in script_sps.py's `bodies` config (hidden 256, batch 256, learning from
    step 1000, the summary's sps excludes evaluation time), interleaved sf, sf_sc K=3, 6, 9, sf, ... so that every
    config sees the same machine load; per round the ratio sf_sc / sf of the runs side by side, median over `reps`
    rounds with min and max. compile: both with --compile (fused chain step). Target at K = 9: >= 0.9 plain,
    >= 0.97 compiled."""
    import tempfile

    from script_sps import family_flags, sps, warmup_steps

    flags = family_flags("bodies", steps, device.type == "cuda") + (["--compile"] if compile else [])
    configs = [("sf", [])] + [(f"sf_sc K={K}", ["--num-consolidation-variables", str(K)]) for K in ks]
    results = {name: [] for name, _ in configs}
    print(f"(b) SPS of sf_sc.py vs sf.py: cheetah, hidden 256, batch 256, {steps} steps, {reps} interleaved rounds, "
          f"device={device}{', both --compile' if compile else ''}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(reps):
            for name, extra in configs:
                results[name].append(sps(name.split()[0], flags + extra, tmp, warmup_steps("bodies")))
                print(f"  round {rep + 1}: {name:10s} {results[name][-1]:7.1f} SPS", flush=True)
    ratios = {K: [m / b for m, b in zip(results[f"sf_sc K={K}"], results["sf"])] for K in ks}
    print(f"{'config':10s} {'median SPS':>10s} {'ratio':>6s} {'min':>6s} {'max':>6s}  (ratio: median over rounds)")
    print(f"{'sf':10s} {statistics.median(results['sf']):10.1f} {1:6.3f}")
    for K in ks:
        r = ratios[K]
        print(f"{f'sf_sc K={K}':10s} {statistics.median(results[f'sf_sc K={K}']):10.1f} {statistics.median(r):6.3f} "
              f"{min(r):6.3f} {max(r):6.3f}")
    target = 0.97 if compile else 0.9
    if 9 in ratios:
        r9 = statistics.median(ratios[9])
        print(f"SPS ratio sf_sc/sf at K=9: {r9:.3f} (target >= {target}: {'met' if r9 >= target else 'MISSED'})")
    return {K: statistics.median(r) for K, r in ratios.items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reps", type=int, default=50, help="timed repetitions per K")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--stat", choices=("median", "min"), default="median",
                        help="statistic over the reps (min: the machine's least disturbed rep, on a shared machine)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's own)")
    parser.add_argument("--ks", type=int, nargs="+", default=[3, 6, 9], help="chain lengths K of part (a)")
    parser.add_argument("--skip-sps", action=argparse.BooleanOptionalAction, default=False,
                        help="skip part (b), the SPS comparison of sf_sc.py against sf.py")
    parser.add_argument("--sps-reps", type=int, default=5, help="interleaved rounds of part (b)")
    parser.add_argument("--compile", action=argparse.BooleanOptionalAction, default=False,
                        help="part (b) with --compile for both scripts")
    args = parser.parse_args()
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    stat = {"median": statistics.median, "min": min}[args.stat]
    print(f"(a) Consolidation.step of both chains (u_2..u_K in float64), plain and fused, vs one copy of the chain's "
          f"storage; device={device}, threads={torch.get_num_threads()}, {args.stat} of {args.reps} reps; "
          f"[min..max] over 5 blocks of the reps")
    names = [*STEPS, "copy", "update"]
    print(f"{'K':>2} {'N':>9} " + " ".join(f"{n + ' ms':>18}" for n in names))
    ratios = {}
    for K in args.ks:
        N, times = step_vs_copy(K, args.reps, device)
        stats = [stat(t) for t in times]
        print(f"{K:>2} {N:>9} " + " ".join(f"{v * 1e3:>18.2f}" for v in stats))
        t_copy = times[len(STEPS)]
        for name, t, v in zip(STEPS, times, stats):
            lo, hi = spread(t, t_copy, stat)
            ratios[K, name] = v / stats[len(STEPS)]
            print(f"     {name + ' / copy':>20s} {ratios[K, name]:6.2f}x [{lo:.2f}..{hi:.2f}]   "
                  f"/ update {v / stats[-1]:6.2f}x")
    for name in ("paper fused", "authors fused"):
        worst = max(ratios[K, name] for K in args.ks)
        print(f"{name} / copy:", ", ".join(f"K={K}: {ratios[K, name]:.2f}x" for K in args.ks),
              "(target <= 1.5x: met)" if worst <= 1.5 else "(ABOVE the 1.5x target)")
    if not args.skip_sps:
        sps_ratio(device=device, reps=args.sps_reps, compile=args.compile)


if __name__ == "__main__":
    main()
