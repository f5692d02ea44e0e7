"""What one compiled graph per update would buy at small widths: td3.py's critic and actor updates three ways.

  - eager: the script's functions as they run by default (fused Adam);
  - --compile: the same functions under torch.compile, as the script's --compile runs them (the backward and the
    optimizer step are graph breaks: three compiled pieces and the autograd engine between them);
  - one graph: the same maths written with torch.func (functional_call, grad_and_value) and Adam's update as foreach
    ops, the whole update (target, forward, backward, Adam) one torch.compile(fullgraph=True) graph.

The scripts do not use the third form (docs/benchmarks.md#one-compiled-graph-an-update says why); this measures
the floor it would reach. Each form runs the same batch from the same weights; the printout is ms an update,
fastest of --reps blocks, and the ratios side by side, with the largest difference of the weights after --check
updates against the eager ones (rounding: the forms sum in other orders).

    python benchmarks/one_graph.py --hidden-dim 64 128 256
"""
import argparse
import copy
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "algorithms")]
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch.func import functional_call, grad_and_value  # noqa: E402

import td3  # noqa: E402

OBS, ACT, LR, BETAS, EPS, STDDEV, CLIP = 17, 6, 1e-4, (0.9, 0.999), 1e-8, 0.2, 0.3  # cheetah; td3.py's defaults


def adam_(params, grads, m, v, step):
    """torch.optim.Adam's update (no weight decay, no amsgrad) on lists of tensors, in place; step: a 0-d tensor."""
    step.add_(1)
    torch._foreach_lerp_(m, grads, 1 - BETAS[0])
    torch._foreach_mul_(v, BETAS[1])
    torch._foreach_addcmul_(v, grads, grads, 1 - BETAS[1])
    denom = torch._foreach_div(torch._foreach_sqrt(v), torch.sqrt(1 - BETAS[1] ** step))
    torch._foreach_add_(denom, EPS)
    update = torch._foreach_div(m, denom)
    torch._foreach_mul_(update, LR / (1 - BETAS[0] ** step))
    torch._foreach_sub_(params, update)


class Functional:
    """A module's parameters as plain tensors with Adam's moments; `update(loss_of_params)` one compiled graph."""

    def __init__(self, module):
        self.module, self.names = module, [n for n, _ in module.named_parameters()]
        self.params = {n: p.detach().clone() for n, p in module.named_parameters()}
        self.m = [torch.zeros_like(p) for p in self.params.values()]
        self.v = [torch.zeros_like(p) for p in self.params.values()]
        self.step = torch.zeros(())

    def call(self, params, *inputs):
        return functional_call(self.module, params, inputs)

    def apply(self, loss_fn, *inputs):
        grads, loss = grad_and_value(loss_fn)(self.params, *inputs)
        adam_(list(self.params.values()), [grads[n] for n in self.names], self.m, self.v, self.step)
        return loss


def setup(hidden, batch, seed=0):
    torch.manual_seed(seed)
    qf, actor = td3.Critic(OBS, ACT, hidden), td3.Actor(OBS, ACT, hidden)
    td3.weight_init(qf, "orthogonal"), td3.weight_init(actor, "orthogonal")
    g = torch.Generator().manual_seed(seed + 1)
    data = dict(obs=torch.randn(batch, OBS, generator=g), actions=torch.rand(batch, ACT, generator=g) * 2 - 1,
                next_obs=torch.randn(batch, OBS, generator=g), returns=torch.randn(batch, generator=g),
                discounts=torch.full((batch,), 0.99 ** 3))
    return qf, actor, copy.deepcopy(qf), data


def forms(hidden, batch):
    """{form: (critic step, actor step, the critic's weights now)}, each form its own copies of the networks."""
    out = {}
    for form in ("eager", "--compile", "one graph"):
        qf, actor, qf_target, data = setup(hidden, batch)
        if form == "one graph":
            fq, fa = Functional(qf), Functional(actor)

            def q_loss(params, y):
                q1, q2 = fq.call(params, data["obs"], data["actions"])
                return F.mse_loss(q1, y) + F.mse_loss(q2, y)

            def a_loss(params):
                actions = td3.TruncatedNormal(fa.call(params, data["obs"]), STDDEV).sample(clip=CLIP)
                return -torch.min(*fq.call(fq.params, data["obs"], actions)).mean()

            def critic():
                with torch.no_grad():
                    next_a = td3.TruncatedNormal(fa.call(fa.params, data["next_obs"]), STDDEV).sample(clip=CLIP)
                    y = data["returns"] + data["discounts"] * torch.min(*qf_target(data["next_obs"], next_a))
                return fq.apply(q_loss, y)

            critic_step = torch.compile(critic, fullgraph=True)
            actor_step = torch.compile(lambda: fa.apply(a_loss), fullgraph=True)
            out[form] = (critic_step, actor_step, lambda fq=fq: list(fq.params.values()))
            continue
        fused = form == "eager"
        q_opt = torch.optim.Adam(qf.parameters(), lr=LR, fused=fused)
        a_opt = torch.optim.Adam(actor.parameters(), lr=LR, fused=fused)
        target, critic_update, actor_update = td3.td_target, td3.update_critics, td3.update_actor
        if form == "--compile":
            target, critic_update, actor_update = map(torch.compile, (target, critic_update, actor_update))

        def critic_step(target=target, critic_update=critic_update, qf=qf, actor=actor, qf_target=qf_target,
                        data=data, q_opt=q_opt):
            critic_update(data, target(data, actor, qf_target, STDDEV, CLIP), qf, q_opt)

        def actor_step(actor_update=actor_update, data=data, actor=actor, qf=qf, a_opt=a_opt):
            actor_update(data, actor, qf, STDDEV, CLIP, a_opt)

        out[form] = (critic_step, actor_step, lambda qf=qf: [p.detach() for p in qf.parameters()])
    return out


def ms(fn, n, reps):
    best = float("inf")
    for _ in range(reps):
        tic = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - tic) / n)
    return best * 1e3


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--hidden-dim", type=int, nargs="+", default=[64, 128, 256], help="widths (batch = width)")
    p.add_argument("--updates", type=int, default=200, help="updates a timed block")
    p.add_argument("--reps", type=int, default=5, help="timed blocks per form (the fastest counts)")
    p.add_argument("--check", type=int, default=50, help="updates before the weights are compared")
    args = p.parse_args()
    torch.set_num_threads(1)
    torch._inductor.config.fallback_random = True  # the eager path's random numbers
    for hidden in args.hidden_dim:
        steps = forms(hidden, hidden)
        after = {}
        for form, (critic_step, actor_step, weights) in steps.items():  # compile and warm up, same RNG state
            torch.manual_seed(1)
            for _ in range(args.check):
                critic_step(), actor_step()
            after[form] = [w.clone() for w in weights()]
        times = {}
        for form, (critic_step, actor_step, _) in steps.items():
            times[form] = (ms(critic_step, args.updates, args.reps), ms(actor_step, args.updates, args.reps))
            times[form] += (max((a - b).abs().max().item() for a, b in zip(after[form], after["eager"])),)
        e = times["eager"]
        for form, (c, a, diff) in times.items():
            print(f"hidden/batch {hidden}: {form:9s} critic {c:.3f} ms, actor {a:.3f} ms, both {c + a:.3f} ms; "
                  f"eager / this {(e[0] + e[1]) / (c + a):.2f}x; weights after {args.check} updates differ from "
                  f"eager's by at most {diff:.1e}", flush=True)


if __name__ == "__main__":
    main()
