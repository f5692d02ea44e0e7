"""Tests of continual backprop: algorithms/td3_cbp.py and dqn_cbp.py (docs/cbp.md).

The ContinualBackprop class (the same code in both scripts) is checked in-process on tiny networks against hand
computations: the running contribution utility, which units may be replaced (only mature ones, by bias-corrected
utility), the fractional accumulator, and what a replacement does (output unchanged, the unit's Adam moments
reset, nothing else touched). The `slow` tests run both scripts as a user runs them at tiny sizes, with a small
maturity and a large replacement rate so that units are replaced within a few hundred updates. A resume from a
checkpoint taken after replacements: tests/test_roundtrip.py (both scripts, in-process).
"""
import copy
import dataclasses
import inspect
import math

import pytest
import torch
import torch.nn as nn
from test_continuous import BASE_TAGS, TINY
from test_continuous import SUMMARY_KEYS as BODIES_SUMMARY_KEYS
from test_fourrooms_agents import SUMMARY_KEYS as FOURROOMS_SUMMARY_KEYS
from test_fourrooms_agents import expected_tags, flags, side_by_side
from util import load_script, scalars, summary

CBP_TAGS = {"cbp/units_replaced", "cbp/utility_mean"}


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def td3_cbp():
    return load_script("td3_cbp")


@pytest.fixture(scope="module")
def dqn_cbp():
    return load_script("dqn_cbp")


def test_the_class_is_the_same_code_in_both_scripts(td3_cbp, dqn_cbp):
    assert inspect.getsource(td3_cbp.ContinualBackprop) == inspect.getsource(dqn_cbp.ContinualBackprop)


def mlp(*widths, seed=0):
    torch.manual_seed(seed)
    layers = [m for a, b in zip(widths, widths[1:]) for m in (nn.Linear(a, b), nn.ReLU())]
    return nn.Sequential(*layers[:-1])  # no ReLU after the output layer


def adam_state(net, seed=1, steps=3):
    """A few Adam steps on a random regression, so that the moments are non-zero; returns the optimizer."""
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    g = torch.Generator().manual_seed(seed)
    shape = (net[0].in_features,) if isinstance(net[0], nn.Linear) else (net[0].in_channels, 5, 5)
    for _ in range(steps):
        x = torch.randn(16, *shape, generator=g)
        opt.zero_grad()
        net(x).pow(2).mean().backward()
        opt.step()
    return opt


@pytest.mark.parametrize("name", ["td3_cbp", "dqn_cbp"])
def test_validate_refuses_cbp_values_that_cannot_work(name, td3_cbp, dqn_cbp):
    module = td3_cbp if name == "td3_cbp" else dqn_cbp
    args = module.Args(total_timesteps=10_000)
    module.validate(args)  # the paper's values pass
    for changes in (dict(cbp_replacement_rate=0.0), dict(cbp_replacement_rate=1.5), dict(cbp_maturity=-1),
                    dict(cbp_decay=1.0), dict(cbp_decay=-0.1)):
        with pytest.raises(ValueError, match="cbp"):
            module.validate(dataclasses.replace(args, **changes))


# ---------------------------------------------------------------------------------------------------------------
# Which units, and the utility by hand
# ---------------------------------------------------------------------------------------------------------------
def test_units_of_the_scripts_networks(td3_cbp, dqn_cbp):
    """TD3: the ReLU layers, i.e. each Q head's hidden layer and the actor's (the LayerNorm + Tanh trunks are not
    replaced: docs/cbp.md); DQN: the four conv layers (the last one read by the encoder's Linear through Flatten),
    the encoder's rep layer and the head's hidden layers."""
    actor, qf = td3_cbp.Actor(3, 2, 8), td3_cbp.Critic(3, 2, 8)
    opt = torch.optim.Adam(qf.parameters())
    nets = [(list(qf.heads[0]), opt), (list(qf.heads[1]), opt), (list(actor.policy), opt)]  # as td3_cbp.py builds it
    cbp = td3_cbp.ContinualBackprop(nets, 1e-4, 1000, 0.99)
    assert [(a, r) for a, _, r, _ in cbp.layers] == [(qf.heads[0][0], qf.heads[0][2]), (qf.heads[1][0], qf.heads[1][2]),
                                                     (actor.policy[0], actor.policy[2])]
    source = inspect.getsource(td3_cbp).replace(" ", "")
    assert "[(list(qf.heads[0]),q_optimizer),(list(qf.heads[1]),q_optimizer),(list(actor.policy),actor_optimizer)]" \
        in source
    q = dqn_cbp.QNetwork((16, 16, 3), 3, 8, 16, 2)
    modules = [*q.encoder.conv, *q.encoder.fc, *q.head]
    cbp = dqn_cbp.ContinualBackprop([(modules, opt)], 1e-4, 1000, 0.99)
    conv, fc, head = q.encoder.conv, q.encoder.fc, q.head
    assert [(a, r) for a, _, r, _ in cbp.layers] == [(conv[0], conv[2]), (conv[2], conv[4]), (conv[4], conv[6]),
                                                     (conv[6], fc[0]), (fc[0], head[0]), (head[0], head[2]),
                                                     (head[2], head[4])]
    assert [len(u) for u in cbp.utility] == [32, 32, 32, 32, 8, 16, 16]


def test_utility_is_the_running_contribution_by_hand(td3_cbp):
    """Three updates of Linear(2, 3) -> ReLU -> Linear(3, 2), eta = 0.9, computed by hand:
    u <- eta u + (1 - eta) mean_batch |h_i| sum_k |w_out[k, i]|, with the outgoing weights of that update."""
    net = mlp(2, 3, 2)
    target = copy.deepcopy(net)  # made before the class: no hook, as the scripts' target networks
    with torch.no_grad():
        net[0].weight[:] = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]])
        net[0].bias[:] = torch.tensor([0.0, 0.0, 0.5])
        net[2].weight[:] = torch.tensor([[1.0, -2.0, 0.5], [0.5, 1.0, -1.0]])  # column sums of |w|: 1.5, 3, 1.5
    opt, other = torch.optim.Adam(net.parameters()), torch.optim.Adam(target.parameters())
    cbp = td3_cbp.ContinualBackprop([(list(net), opt)], 1e-4, 1000, 0.9)
    assert len(cbp.layers) == 1  # the output layer has no ReLU: not a hidden layer

    net(torch.tensor([[1.0, 2.0], [3.0, -1.0]]))  # h = [[1, 2, 0], [3, 0, 0]]: mean |h| = [2, 1, 0]
    cbp.step(opt)  # c = [3, 3, 0]
    torch.testing.assert_close(cbp.utility[0], torch.tensor([0.3, 0.3, 0.0]))

    with torch.no_grad():
        net[2].weight[:] = torch.tensor([[2.0, 0.0, 1.0], [0.0, 1.0, 1.0]])  # column sums: 2, 1, 2
    net(torch.tensor([[-1.0, -1.0], [0.0, 4.0]]))  # h = [[0, 0, 2.5], [0, 4, 0]]: mean |h| = [0, 2, 1.25]
    with torch.no_grad():
        net(torch.tensor([[5.0, 5.0]]))  # acting, targets, evaluation: under no_grad, not the update's h
    target(torch.tensor([[7.0, 7.0]]))  # another network's forward
    cbp.step(other)  # another optimizer's step: not these units
    torch.testing.assert_close(cbp.utility[0], torch.tensor([0.3, 0.3, 0.0]))
    cbp.step(opt)  # c = [0, 2, 2.5]
    torch.testing.assert_close(cbp.utility[0], torch.tensor([0.27, 0.47, 0.25]))

    net(torch.tensor([[2.0, 0.0], [0.0, 0.0]]))  # h = [[2, 0, 0], [0, 0, 0.5]]: mean |h| = [1, 0, 0.25]
    cbp.step(opt)  # c = [2, 0, 0.5]
    torch.testing.assert_close(cbp.utility[0], torch.tensor([0.443, 0.423, 0.275]))
    assert cbp.age[0].tolist() == [3.0, 3.0, 3.0] and cbp.units_replaced == 0 and cbp.accumulated == [0.0]


def test_a_conv_channels_utility_reads_its_pixels_and_its_block_of_the_next_linear(dqn_cbp):
    """Conv2d(1, 2, 2) -> ReLU -> Flatten -> Linear(8, 3): channel c's h is averaged over the batch and its 2x2
    pixels; its outgoing weights are the columns 4c .. 4c + 3 of the Linear (Flatten is channel-major)."""
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(1, 2, 2), nn.ReLU(), nn.Flatten(), nn.Linear(8, 3))
    opt = torch.optim.Adam(net.parameters())
    cbp = dqn_cbp.ContinualBackprop([(list(net), opt)], 1e-4, 1000, 0.5)
    x = torch.randn(4, 1, 3, 3)
    h = net[1](net[0](x)).detach()
    net(x)
    cbp.step(opt)
    w = net[3].weight.detach()
    for c in range(2):
        mean_h = sum(abs(h[b, c, i, j].item()) for b in range(4) for i in range(2) for j in range(2)) / 16
        out = sum(abs(w[k, 4 * c + p].item()) for k in range(3) for p in range(4))
        assert cbp.utility[0][c].item() == pytest.approx(0.5 * mean_h * out, rel=1e-6)


# ---------------------------------------------------------------------------------------------------------------
# Which units are replaced, and how many
# ---------------------------------------------------------------------------------------------------------------
def test_only_mature_units_are_replaced_the_least_useful_by_bias_corrected_utility(td3_cbp):
    """4 units, maturity 1, eta 0.5, h = 0 (so u only decays): ages 1, 9, 0, 0 become 2, 10, 1, 1, so units 0 and 1
    are mature. Units 2 and 3 have the lowest utility (0) but are too young. Raw u: 0.1 < 0.125 would pick unit 0;
    bias-corrected, 0.1 / (1 - 0.5^2) = 0.133 > 0.125 / (1 - 0.5^10), so unit 1 goes. Rate 0.5 of 2 mature: 1."""
    net = mlp(2, 4, 2)
    opt = adam_state(net)
    cbp = td3_cbp.ContinualBackprop([(list(net), opt)], 0.5, 1, 0.5)
    with torch.no_grad():
        net[0].bias.zero_()
    cbp.utility[0][:] = torch.tensor([0.2, 0.25, 0.0, 0.0])
    cbp.age[0][:] = torch.tensor([1.0, 9.0, 0.0, 0.0])
    before = [p.detach().clone() for p in net.parameters()]
    net(torch.zeros(5, 2))
    cbp.step(opt)
    assert cbp.units_replaced == 1 and cbp.accumulated == [0.0]
    assert cbp.age[0].tolist() == [2.0, 0.0, 1.0, 1.0]
    torch.testing.assert_close(cbp.utility[0], torch.tensor([0.1, 0.0, 0.0, 0.0]))
    w1, b1, w2, b2 = (p.detach() for p in net.parameters())
    keep = [0, 2, 3]
    assert torch.equal(w1[keep], before[0][keep]) and torch.equal(w2[:, keep], before[2][:, keep])
    assert torch.equal(b2, before[3]) and torch.equal(b1, torch.zeros(4))
    assert not torch.equal(w1[1], before[0][1]) and w1[1].abs().max() <= 1 / math.sqrt(2)  # nn.Linear's init
    assert torch.equal(w2[:, 1], torch.zeros(2))


@pytest.mark.parametrize("maturity", [0, 3])
def test_the_fractional_accumulator_replaces_the_expected_number(td3_cbp, maturity):
    """10 units, rate 0.013 (maturity 0: 0.13 expected an update): at most one a step, the running total
    floor(sum_t rate * mature_t) at every update, 130 of them in 1000 updates (a Bernoulli draw would wander)."""
    net = mlp(3, 10, 1)
    opt = adam_state(net)
    cbp = td3_cbp.ContinualBackprop([(list(net), opt)], 0.013, maturity, 0.99)
    x, owed, replaced = torch.randn(8, 3), 0.0, []
    for _ in range(1000):
        owed += 0.013 * int((cbp.age[0] + 1 > maturity).sum())  # the units mature at this update
        before = cbp.units_replaced
        net(x)
        cbp.step(opt)
        replaced.append(cbp.units_replaced - before)
        assert abs(cbp.units_replaced - owed) < 1 + 1e-9 and cbp.units_replaced <= owed + 1e-9
    assert max(replaced) == 1
    if maturity == 0:
        assert cbp.units_replaced in (129, 130)  # 1000 * 0.13, up to the float sum
        times = [t for t, n in enumerate(replaced) if n]
        assert {b - a for a, b in zip(times, times[1:])} <= {7, 8}  # one every 1 / 0.13 = 7.7 updates
    else:
        assert 90 < cbp.units_replaced < 130  # fewer: a new unit waits 3 updates before it counts again


# ---------------------------------------------------------------------------------------------------------------
# What a replacement does
# ---------------------------------------------------------------------------------------------------------------
def test_replacing_a_dead_unit_leaves_the_output_unchanged(td3_cbp):
    """A unit that never fires has utility 0, so it goes first; its fresh incoming weights may make it fire, but
    its outgoing weights are 0: the network computes exactly what it computed before."""
    net = mlp(3, 5, 4, 2)
    with torch.no_grad():
        net[0].bias[3] = -100.0  # unit 3 of the first hidden layer never fires
        net[2].bias[1] = -100.0  # nor unit 1 of the second
    opt = adam_state(net)
    cbp = td3_cbp.ContinualBackprop([(list(net), opt)], 0.25, 0, 0.99)  # 5 x 0.25 and 4 x 0.25: one unit each
    x = torch.randn(32, 3)
    out = net(x).detach()
    cbp.step(opt)
    assert cbp.units_replaced == 2 and cbp.age[0].tolist() == [1, 1, 1, 0, 1] and cbp.age[1].tolist() == [1, 0, 1, 1]
    assert net[0].bias[3] == 0 and net[0](x)[:, 3].abs().sum() > 0  # a new unit, which fires
    assert torch.equal(net(x), out)


@pytest.mark.parametrize("kind", ["mlp", "conv"])
def test_a_replacement_resets_the_units_adam_moments_and_nothing_else(td3_cbp, kind):
    """After training (every moment non-zero), one unit of the first hidden layer is replaced: its incoming row,
    bias and outgoing column (a block of columns after a conv layer) and their Adam moments; the output is that of
    the network before, with the old unit's outgoing weights set to 0. Everything else stays bit for bit."""
    if kind == "mlp":
        net = mlp(3, 5, 4, 2)
        x, cols = torch.randn(16, 3), lambda j: [j]
    else:
        torch.manual_seed(0)
        net = nn.Sequential(nn.Conv2d(2, 5, 3, padding=1), nn.ReLU(), nn.Flatten(), nn.Linear(5 * 25, 4), nn.ReLU(),
                            nn.Linear(4, 2))
        x, cols = torch.randn(16, 2, 5, 5), lambda j: list(range(25 * j, 25 * j + 25))
    opt = adam_state(net)
    cbp = td3_cbp.ContinualBackprop([(list(net), opt)], 0.2, 0, 0.99)  # 5 units: 1 replaced; 4 units: 0.8, none
    (layer, _, reader, _), _ = cbp.layers
    params = [layer.weight, layer.bias, reader.weight]
    before = {name: [t.detach().clone() for t in (params if name == "p" else (opt.state[p][name] for p in params))]
              for name in ("p", "exp_avg", "exp_avg_sq")}
    others = [p.detach().clone() for p in net.parameters() if all(p is not q for q in params)]
    old = copy.deepcopy(net)
    net(x)
    cbp.step(opt)
    assert cbp.units_replaced == 1
    (j,) = torch.nonzero(cbp.age[0] == 0).flatten().tolist()
    rest, rest_cols = [i for i in range(5) if i != j], [c for c in range(reader.weight.shape[1]) if c not in cols(j)]
    for name in ("exp_avg", "exp_avg_sq"):
        w, b, out = (opt.state[p][name] for p in params)
        w0, b0, out0 = before[name]
        assert w0[j].abs().sum() > 0 and b0[j] != 0 and out0[:, cols(j)].abs().sum() > 0  # a reset shows
        assert torch.equal(w[j], torch.zeros_like(w[j])) and b[j] == 0
        assert torch.equal(out[:, cols(j)], torch.zeros_like(out[:, cols(j)]))
        assert torch.equal(w[rest], w0[rest]) and torch.equal(b[rest], b0[rest])
        assert torch.equal(out[:, rest_cols], out0[:, rest_cols])
    w, b, out = (p.detach() for p in params)
    assert torch.equal(w[rest], before["p"][0][rest]) and not torch.equal(w[j], before["p"][0][j])
    assert b[j] == 0 and torch.equal(b[rest], before["p"][1][rest])
    assert torch.equal(out[:, cols(j)], torch.zeros_like(out[:, cols(j)]))
    assert torch.equal(out[:, rest_cols], before["p"][2][:, rest_cols])
    assert all(torch.equal(p, q) for p, q in zip([p for p in net.parameters() if all(p is not r for r in params)],
                                                 others))
    with torch.no_grad():
        old_reader = [m for m in old if isinstance(m, nn.Linear)][0] if kind == "conv" else old[2]
        old_reader.weight[:, cols(j)] = 0
        torch.testing.assert_close(net(x), old(x), rtol=0, atol=1e-6)


def test_state_dict_round_trip_continues_identically(td3_cbp):
    """20 updates with replacements, a checkpoint (networks, Adam, CBP, the RNG), 20 more; restored into new
    objects, the 20 more are the same to the bit. The state_dict is a copy, not a view of the live state."""
    def build():
        net = mlp(3, 6, 6, 1)
        return net, torch.optim.Adam(net.parameters(), lr=1e-2)

    def run(net, opt, cbp, n, seed):
        g = torch.Generator().manual_seed(seed)
        for _ in range(n):
            x = torch.randn(8, 3, generator=g)
            opt.zero_grad()
            net(x).pow(2).mean().backward()
            opt.step()
            cbp.step(opt)

    net, opt = build()
    cbp = td3_cbp.ContinualBackprop([(list(net), opt)], 0.1, 2, 0.9)
    run(net, opt, cbp, 20, 0)
    assert cbp.units_replaced > 0
    saved = copy.deepcopy(dict(net=net.state_dict(), opt=opt.state_dict(), cbp=cbp.state_dict(),
                               rng=torch.get_rng_state()))
    state = cbp.state_dict()
    run(net, opt, cbp, 20, 1)
    assert not torch.equal(state["utility"][0], cbp.utility[0])  # a copy
    net2, opt2 = build()
    cbp2 = td3_cbp.ContinualBackprop([(list(net2), opt2)], 0.1, 2, 0.9)
    net2.load_state_dict(saved["net"])
    opt2.load_state_dict(saved["opt"])
    cbp2.load_state_dict(saved["cbp"])
    torch.set_rng_state(saved["rng"])
    run(net2, opt2, cbp2, 20, 1)
    assert cbp2.units_replaced == cbp.units_replaced and cbp2.accumulated == cbp.accumulated
    assert all(torch.equal(a, b) for a, b in zip(cbp2.utility + cbp2.age, cbp.utility + cbp.age))
    assert all(torch.equal(a, b) for a, b in zip(net2.parameters(), net.parameters()))


# ---------------------------------------------------------------------------------------------------------------
# The scripts, run as a user runs them
# ---------------------------------------------------------------------------------------------------------------
CBP_FLAGS = ["--cbp-maturity", "50", "--cbp-replacement-rate", "0.01"]  # replacements from update 51 on
# 250 updates, the CBP values logged at the 100th and the 200th; an evaluation at the end (1000)
TD3_RUN = [*TINY, "--total-timesteps", "1000", "--drift", "ou", *CBP_FLAGS]
DQN_RUN = [*flags(), "--drift", "nonperiodic", "--cbp-maturity", "20", "--cbp-replacement-rate", "0.05"]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """td3_cbp.py and dqn_cbp.py once each, side by side, under two drift kinds."""
    root = tmp_path_factory.mktemp("cbp_smoke")
    done = side_by_side({root / "td3_cbp": ("td3_cbp", TD3_RUN), root / "dqn_cbp": ("dqn_cbp", DQN_RUN)})
    return {name: done[root / name] for name in ("td3_cbp", "dqn_cbp")}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["td3_cbp", "dqn_cbp"])
def test_smoke_run(name, smoke):
    """Exit 0, the banner with the number of units under CBP, every TensorBoard scalar and summary key present and
    finite, units replaced (a cumulative count that never falls), the summary's cbp values the last logged ones."""
    status, output, run = smoke[name]
    assert status == 0, output[-3000:]
    assert "Traceback" not in output
    units = "CBP on 96 units" if name == "td3_cbp" else "CBP on 208 units"  # 32 a ReLU layer; 4 x 32 + 16 + 2 x 32
    assert output.splitlines()[0].startswith(f"{name}: ") and units in output.splitlines()[0]
    result = summary(run)
    keys = BODIES_SUMMARY_KEYS if name == "td3_cbp" else FOURROOMS_SUMMARY_KEYS
    assert keys <= set(result) and result["status"] == "ok" and result["error"] is None
    for key in ("final_eval_return", "auc", "sps", "wall_time_s"):
        assert math.isfinite(result[key]), (key, result[key])
    assert all(map(math.isfinite, result["eval_returns"] + list(result["losses"].values())))
    expected = (BASE_TAGS if name == "td3_cbp" else expected_tags("dqn")) | CBP_TAGS
    tags = scalars(run)
    assert expected <= set(tags), expected - set(tags)
    for tag, values in tags.items():
        assert values and all(math.isfinite(v) for _, v in values), tag
    assert set(result["losses"]) == {t for t in expected if t.startswith(("losses/", "cbp/"))}
    replaced = [v for _, v in tags["cbp/units_replaced"]]
    assert replaced == sorted(replaced) and replaced[-1] > 0
    assert len(replaced) == 1 if name == "dqn_cbp" else replaced[-1] > replaced[0]  # logged every 100 updates
    assert result["losses"]["cbp/units_replaced"] == replaced[-1]
    assert result["losses"]["cbp/utility_mean"] == pytest.approx(tags["cbp/utility_mean"][-1][1])
    assert not (run / "checkpoint.pt").exists()
