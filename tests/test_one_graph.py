"""--compile's one graph an update (docs/benchmarks.md#one-graph-an-update-under---compile): each body script's
one_graph_updates, the same losses written for torch.func with Adam's step as foreach ops on the optimizer's own
state, gives the eager update functions' numbers (those are checked by hand in tests/test_continuous.py) over many
updates: every parameter, the target's, Adam's moments and step, and the mechanism's own state (the chain's slow
variables, EWC's Fisher and anchor, a plasticity injection half-way). Run as plain torch.func here, so the maths is
checked in seconds; compiled, in the slow test below and in the --compile runs of tests/test_continuous.py and
tests/test_compile_sf.py. td3_cbp and sf_sc_xattn compile their update functions one by one instead (CBP's hooks
and Recall's sync read what torch.func keeps inside its transform)."""
import copy
import types

import pytest
import torch

from test_continuous import batch
from util import load_script

ARGS = types.SimpleNamespace(stddev=0.2, stddev_clip=0.3, tau=0.05)
ONE_GRAPH = ("td3", "td3_sc", "td3_ewc", "td3_plast", "sf", "sf_sc", "sf_ewc")
UPDATES, INJECT_AT, LR = 12, 6, 1e-2  # a large lr: a step taken wrong (or twice, or not at all) shows at once


def build(name, module):
    """The script's networks and optimizers (Adam as --compile builds it: not fused) and its mechanism."""
    torch.manual_seed(0)
    adam = dict(lr=LR, fused=False)
    if name.startswith("td3"):
        actor, qf = module.Actor(3, 2, 8), module.Critic(3, 2, 8)
        nets = dict(actor=actor, qf=qf, qf_target=copy.deepcopy(qf))
        nets.update(q_optimizer=torch.optim.Adam(qf.parameters(), **adam),
                    actor_optimizer=torch.optim.Adam(actor.parameters(), **adam))
    else:
        actor, sf = module.Actor(3 + 4, 2, 8), module.SFNetwork(3, 2, 4, 8)
        w = torch.nn.Parameter(torch.randn(4))
        nets = dict(actor=actor, sf=sf, w=w, target_heads=copy.deepcopy(sf.heads))
        nets.update(q_optimizer=torch.optim.Adam(sf.parameters(), **adam),
                    actor_optimizer=torch.optim.Adam(actor.parameters(), **adam),
                    w_optimizer=torch.optim.Adam([w], lr=LR, fused=False))
    critic = nets.get("qf", nets.get("sf"))
    with torch.no_grad():  # the heads apart, as training makes them
        for p in critic.parameters():
            p.add_(0.3 * torch.randn_like(p))
    if name.endswith("_sc"):
        nets["consolidation"] = module.Consolidation(list(critic.parameters()), 4, init=[
            [p.detach() + 0.1 * torch.randn_like(p) for p in critic.parameters()] for _ in range(3)])
    if name.endswith("_ewc"):
        nets["ewc"] = module.EWC(list(critic.parameters()), 25.0, 4, 0.9)  # due at every other update below
    return nets


def eager_update(name, module, n, step):
    data = batch(seed=step)
    extra = ((n["consolidation"],) if "consolidation" in n else (n["ewc"], step) if "ewc" in n else ())
    if name.startswith("td3"):
        y = module.td_target(data, n["actor"], n["qf_target"], ARGS.stddev, ARGS.stddev_clip)
        module.update_critics(data, y, n["qf"], n["q_optimizer"], *extra)
        module.update_actor(data, n["actor"], n["qf"], ARGS.stddev, ARGS.stddev_clip, n["actor_optimizer"])
        module.soft_update(n["qf"], n["qf_target"], ARGS.tau)
        return
    y = module.td_target(data, n["actor"], n["sf"], n["target_heads"], n["w"].detach(), ARGS.stddev,
                         ARGS.stddev_clip)
    module.update_sf(data, y, n["sf"], n["w"], n["q_optimizer"], *extra)
    module.update_w(data, n["sf"], n["actor"], n["w"], n["w_optimizer"])
    module.update_actor(data, n["actor"], n["sf"], n["w"], ARGS.stddev, ARGS.stddev_clip, n["actor_optimizer"])
    module.soft_update(n["sf"].heads, n["target_heads"], ARGS.tau)


def one_graph(name, module, n, compile=False):
    """The script's one-graph functions, built as the script builds them (before any update; td3_plast again after
    its injection), as one update of the batch a call."""
    ewc = (n["ewc"],) if "ewc" in n else ()
    if name.startswith("td3"):
        steps = module.one_graph_updates(n["actor"], n["qf"], n["qf_target"], n["q_optimizer"],
                                         n["actor_optimizer"], ARGS, *ewc)
    else:
        steps = module.one_graph_updates(n["actor"], n["sf"], n["target_heads"], n["w"], n["q_optimizer"],
                                         n["actor_optimizer"], n["w_optimizer"], ARGS, *ewc)
    if compile:
        torch._inductor.config.fallback_random = True
        steps = [torch.compile(fn, fullgraph=True) for fn in steps]

    def update(step):
        data = batch(seed=step)
        due = (n["ewc"].due(step),) if ewc else ()
        steps[0](data, *due)
        if "consolidation" in n:
            n["consolidation"].step()
        for fn in steps[1:]:  # SF: w's step, then the actor's; TD3: the actor's
            fn(data)
    return update


def state(n):
    """Every tensor an update may change, by name."""
    out = {}
    for key, obj in n.items():
        if isinstance(obj, torch.nn.Module):
            out.update({f"{key}.{k}": v for k, v in obj.state_dict().items()})
        elif isinstance(obj, torch.Tensor):
            out[key] = obj.detach()
        elif isinstance(obj, torch.optim.Optimizer):
            for i, s in obj.state_dict()["state"].items():
                out.update({f"{key}.{i}.{k}": v for k, v in s.items()})
        elif key == "consolidation":
            out["hidden"] = obj.hidden
        elif key == "ewc":
            out.update(fisher=obj.fisher, anchor=obj.anchor)
    return {k: v.clone() for k, v in out.items()}


def run(name, compile=False, functional=True):
    module = load_script(name)
    n = build(name, module)
    update = one_graph(name, module, n, compile) if functional else None
    torch.manual_seed(1)  # the policy noise: the same draws in the same order on both paths
    for step in range(UPDATES):
        if name == "td3_plast" and step == INJECT_AT:
            module.inject([(n["qf"], n["qf_target"], n["q_optimizer"]),
                           (n["actor"], copy.deepcopy(n["actor"]), n["actor_optimizer"])], "orthogonal")
            update = one_graph(name, module, n, compile) if functional else None
        update(step) if functional else eager_update(name, module, n, step)
    return state(n)


@pytest.mark.parametrize("name", ONE_GRAPH)
def test_one_graph_updates_give_the_eager_updates_numbers(name):
    eager, functional = run(name, functional=False), run(name)
    assert eager.keys() == functional.keys()
    start = state(build(name, load_script(name)))
    for key in eager:
        torch.testing.assert_close(functional[key], eager[key], rtol=1e-5, atol=1e-6, msg=key)
    moved = [k for k in start if k in eager and not torch.equal(start[k], eager[k])]
    assert any(k.startswith("actor.") for k in moved) and any(k.startswith(("qf.", "sf.")) for k in moved)
    assert any(k.startswith(("qf_target.", "target_heads.")) for k in moved)
    if name.endswith("_sc"):
        assert "hidden" in moved
    if name.endswith("_ewc"):
        assert {"fisher", "anchor"} <= set(moved)
    if name == "td3_plast":  # after the injection theta1' trains away from theta2' (its copy at the injection)
        trained = [k for k in eager if "theta1" in k]
        assert trained and all(not torch.equal(eager[k], eager[k.replace("theta1", "theta2")]) for k in trained)


@pytest.mark.slow  # compiles (tens of seconds)
@pytest.mark.parametrize("name", ["td3_sc", "sf"])
def test_compiled_one_graph_gives_the_plain_torch_func_numbers(name):
    functional, compiled = run(name), run(name, compile=True)
    for key in functional:
        torch.testing.assert_close(compiled[key], functional[key], rtol=1e-5, atol=1e-6, msg=key)
