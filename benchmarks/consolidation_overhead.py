"""How much does synaptic consolidation cost? (SPEC section 5: "a stacked (K x N) update makes the cost one
small matmul"; the paper reports SC as the slowest method.)

(a) Consolidation.step at K = 3, 6, 9 on the paper-size SF side of SF+SC for humanoid (SPEC section 4), timed
    side by side with one plain copy of the same (K, N) block (interleaved reps, medians). Target: <= 3x a copy.
(b) SPS of sf_sc.py against sf.py: added with the algorithm scripts (see sps_ratio).

    python benchmarks/consolidation_overhead.py [--reps 50] [--device cpu|cuda]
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


def step_vs_copy(K, reps, device):
    net = sf_side(device)  # on its final device before Consolidation (the params become views of u)
    cons = Consolidation(list(net.parameters()), num_variables=K)
    src, dst = cons.u.clone(), torch.empty_like(cons.u)
    for _ in range(3):  # warm up allocator / kernels
        cons.step()
        dst.copy_(src)
    step_t, copy_t = [], []
    for _ in range(reps):  # interleaved so both see the same machine load
        step_t.append(timed(cons.step, device))
        copy_t.append(timed(lambda: dst.copy_(src), device))
    return cons.u.shape[1], statistics.median(step_t), statistics.median(copy_t)


def sps_ratio(*args, **kwargs):
    """(b) SPS of sf_sc.py against sf.py at K = 3, 6, 9 (paper: four rooms FPS SF 470, SF+SC 344 at K=9)."""
    raise NotImplementedError("added with the algorithm scripts")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reps", type=int, default=50, help="timed repetitions per K (median reported)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--skip-sps", action=argparse.BooleanOptionalAction, default=True,
                        help="skip part (b), the SPS comparison of sf_sc.py against sf.py")
    args = parser.parse_args()
    device = torch.device(args.device)
    print(f"(a) Consolidation.step vs one copy of the (K, N) block; device={device}, "
          f"threads={torch.get_num_threads()}, reps={args.reps}")
    print(f"{'K':>2} {'N':>9} {'step ms':>9} {'copy ms':>9} {'ratio':>6}")
    ratios = {}
    for K in (3, 6, 9):
        N, t_step, t_copy = step_vs_copy(K, args.reps, device)
        ratios[K] = t_step / t_copy
        print(f"{K:>2} {N:>9} {t_step * 1e3:>9.3f} {t_copy * 1e3:>9.3f} {ratios[K]:>5.2f}x")
    print("ratios:", ", ".join(f"K={K}: {r:.2f}x" for K, r in ratios.items()),
          "(target <= 3x)" if max(ratios.values()) <= 3 else "(ABOVE the 3x target)")
    if not args.skip_sps:
        sps_ratio(device=device)


if __name__ == "__main__":
    main()
