"""Tests of cross-attention recall: algorithms/sf_sc_xattn.py and dqn_sf_sc_xattn.py (docs/xattn.md).

The recall (paper Appendix N) is checked in-process on tiny networks against a hand computation in which every
psi_k comes from a network of its own loaded with the row u_k; which parameters the TD loss trains; the gain at 0
giving the SC script's numbers; the cached fp32 rows following the chain. The `slow` tests run both scripts as a
user runs them (one drift kind each); their checkpoints' round trips (the attention and its optimizer group
included): tests/test_roundtrip.py, in-process.
"""
import copy
import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F
from test_continuous import assert_same, batch, params
from test_fourrooms_agents import ACTIONS, B, OBS, tiny_batch
from util import load_script, run_dirs, scalars, start_script, summary

from consolidation import Consolidation

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

K, D = 4, 5  # a short chain; D unlike the SF dimension, so that a mixed-up projection fails
CONTINUOUS, FOURROOMS = "sf_sc_xattn", "dqn_sf_sc_xattn"


@pytest.fixture(scope="module")
def xc():
    return load_script(CONTINUOUS)


@pytest.fixture(scope="module")
def xf():
    return load_script(FOURROOMS)


def build(module, gain=1.0, seed=0, attention_seed=1):
    """A tiny SF network with a K-variable chain (no backflow) whose slow rows differ from u_1, and its Recall.
    The same seeds give the same numbers, so two calls make a net and its hand-checked twin."""
    torch.manual_seed(seed)
    if module.__name__.endswith(FOURROOMS):
        net, d = module.SFNetwork(OBS, ACTIONS, 8, 16), 8
        w = torch.nn.Parameter(F.normalize(torch.rand(8), dim=0))
    else:
        net, d = module.SFNetwork(3, 2, 4, 8), 4
        w = torch.nn.Parameter(torch.randn(4))
    cons = Consolidation(list(net.parameters()), K, backflow=False)
    g = torch.Generator().manual_seed(seed + 7)
    cons.hidden.add_(0.3 * torch.randn(cons.hidden.shape, generator=g, dtype=torch.float64))
    torch.manual_seed(attention_seed)
    net.recall = module.Recall(net, cons, d, D, gain, 0.125 / 2.0)
    return net, w, cons


def inputs(module, seed=0):
    """(args of the net, the base's kwargs) for a minibatch of either family."""
    if module.__name__.endswith(FOURROOMS):
        data = tiny_batch(module, seed)
        return data, (data.observations,)
    data = batch(seed=seed)
    return data, (data["obs"], data["actions"])


def row_net(module, net, cons, k):
    """A plain copy of the SF network holding row u_k of the chain (k = 0: u_1), loaded parameter by parameter."""
    other = copy.deepcopy(net)
    del other.recall
    flat = cons.rows()[k].float()
    torch.nn.utils.vector_to_parameters(flat, other.parameters())
    return other


def hand_recall(module, net, cons, w, args, psi, mask=(1.0,) * K):
    """psi_recalled by hand: psi_1 = psi (the live SFs, with their gradient), psi_k from a network per row; the K - 1
    differences of each sample and head (action) normalised together, no affine, eps 1e-6; softmax over k = 2..K,
    then alpha_k = 0 where mask[k - 1] = 0."""
    chain = torch.stack([psi] + [row_net(module, net, cons, k)(*args, w, sfs=True) for k in range(1, K)])
    d = chain[1:] - chain[:-1]
    mean, var = d.mean(dim=(0, -1), keepdim=True), d.var(dim=(0, -1), correction=0, keepdim=True)
    d = (d - mean) / torch.sqrt(var + 1e-6)
    r = net.recall
    scores = torch.einsum("k...e,e->k...", d @ r.key.weight.T, r.query.weight @ w) / math.sqrt(D)
    alpha = torch.softmax(scores, dim=0) * torch.tensor(mask[1:]).view(-1, 1, 1)
    return psi + r.gain * (0.125 / 2.0) * (alpha[..., None] * (d @ r.value.weight.T)).sum(0), alpha


@pytest.mark.parametrize("name", [CONTINUOUS, FOURROOMS])
def test_recall_equals_the_hand_computation_with_a_network_per_row(name):
    """The one vmapped call over the chain's rows gives each row's own network's SFs, and the recall formula."""
    module = load_script(name)
    net, w, cons = build(module)
    _, args = inputs(module)
    with torch.no_grad():
        q = net(*args, w)
        psi = net(*args, w, sfs=True)
        expected, alpha = hand_recall(module, net, cons, w, args, psi)
    if name == CONTINUOUS:
        torch.testing.assert_close(torch.stack(q), expected @ w)
    else:
        torch.testing.assert_close(q, expected @ w)
    torch.testing.assert_close(net.recall.alpha, alpha)
    assert (expected - psi).abs().max() > 1e-3  # the recall term is not negligible here: the check means something


@pytest.mark.parametrize("name", [CONTINUOUS, FOURROOMS])
def test_the_differences_are_normalised_jointly_per_sample(name):
    """K = 3, D = 2, psi_1..3 = (0, 0), (1, 1), (1, 5): the differences (1, 1), (0, 4) have mean 1.5 and variance
    2.25 together, so LN gives (-1/3, -1/3), (-1, 5/3) (alone, (1, 1) would be (0, 0)); a second sample 10x the
    first gets the same (normalised on its own, not with the batch)."""
    one = torch.tensor([[0.0, 0.0], [1.0, 1.0], [1.0, 5.0]])
    chain = torch.stack([one, 10 * one], 1)  # (K, samples, D)
    expected = torch.tensor([[-1 / 3, -1 / 3], [-1.0, 5 / 3]])
    torch.testing.assert_close(load_script(name).Recall.differences(chain), torch.stack([expected, expected], 1))


def test_recall_mask_and_scale_by_hand(xc, xf):
    """The recall reads the chain's mask: mask[k] = 1 once more than T_{k-1} = 20 * 2^(k-1) updates are done (u_2
    after 20, u_3 after 40, u_9 after 2560), none with --chain paper; its scale is u_2's pull on u_1 in that chain."""
    chain = Consolidation([torch.zeros(3)], 9)
    for done, expected in ((0, [1.0] + [0.0] * 8), (20, [1.0] + [0.0] * 8), (21, [1.0, 1.0] + [0.0] * 7),
                           (41, [1.0] * 3 + [0.0] * 6), (2560, [1.0] * 8 + [0.0]), (2561, [1.0] * 9)):
        chain.update_step = done
        assert chain.mask().tolist() == expected
    assert Consolidation([torch.zeros(3)], 9, chain="paper").mask().tolist() == [1.0] * 9
    for module in (xc, xf):
        args = module.Args()
        assert module.recall_scale(args) == pytest.approx(0.025)  # the authors' g / c_1 = 0.05 / 2
        assert module.recall_scale(dataclasses.replace(args, chain="paper")) == pytest.approx(0.0625)  # g_12 / C_1


@pytest.mark.parametrize("name", [CONTINUOUS, FOURROOMS])
def test_masked_variables_get_zero_probability_and_the_others_keep_theirs(name):
    """u_3 masked: alpha_3 = 0 exactly, alpha_2 and alpha_4 those of the unmasked softmax (the authors zero after
    the softmax), and psi_recalled the hand computation's with that mask."""
    module = load_script(name)
    net, w, cons = build(module)
    _, args = inputs(module)
    with torch.no_grad():
        net(*args, w)
        unmasked = net.recall.alpha.clone()
        net.recall.set_mask(torch.tensor([1.0, 1.0, 0.0, 1.0]))
        q = net(*args, w)
        expected, alpha = hand_recall(module, net, cons, w, args, net(*args, w, sfs=True), mask=(1.0, 1.0, 0.0, 1.0))
    assert (net.recall.alpha[1] == 0).all() and (net.recall.alpha[[0, 2]] > 0).all()
    torch.testing.assert_close(net.recall.alpha[[0, 2]], unmasked[[0, 2]])
    torch.testing.assert_close(net.recall.alpha, alpha)
    torch.testing.assert_close(torch.stack(q) if name == CONTINUOUS else q, expected @ w)


@pytest.mark.parametrize("name", [CONTINUOUS, FOURROOMS])
def test_probabilities_sum_to_one_over_the_slow_variables(name):
    module = load_script(name)
    net, w, _ = build(module)
    _, args = inputs(module)
    with torch.no_grad():
        net(*args, w)
    alpha = net.recall.alpha
    assert alpha.shape == ((K - 1, 2, 6) if name == CONTINUOUS else (K - 1, B, ACTIONS))
    torch.testing.assert_close(alpha.sum(0), torch.ones(alpha.shape[1:]))
    assert (alpha > 0).all() and alpha.std() > 1e-3  # the rows differ: not a uniform attention


@pytest.mark.parametrize("name, base", [(CONTINUOUS, "sf_sc"), (FOURROOMS, "dqn_sf_sc")])
def test_gain_zero_gives_the_sc_scripts_q_values(name, base):
    """gamma_v = 0: psi_recalled = psi_1, so Q is the SC script's, bit for bit (live heads, target heads, head 1)."""
    module, base_module = load_script(name), load_script(base)
    net, w, _ = build(module, gain=0.0)
    torch.manual_seed(0)
    if name == CONTINUOUS:
        plain = base_module.SFNetwork(3, 2, 4, 8)
        plain.load_state_dict({k: v for k, v in net.state_dict().items() if not k.startswith("recall.")})
        data, target_heads = batch(), copy.deepcopy(plain.heads)
        for heads in (None, target_heads, net.heads[:1]):
            ours = net(data["obs"], data["actions"], w.detach(), heads)
            theirs = plain(data["obs"], data["actions"], w.detach(), plain.heads[:1] if heads is not None and len(
                heads) == 1 else heads)
            assert_same(ours, theirs)
    else:
        plain = base_module.SFNetwork(OBS, ACTIONS, 8, 16)
        plain.load_state_dict({k: v for k, v in net.state_dict().items() if not k.startswith("recall.")})
        data = tiny_batch(module, 0)
        assert torch.equal(net(data.observations, w.detach()), plain(data.observations, w.detach()))


def td_loss(module, q, data, y):
    """The script's L_psi on Q (stacked): both heads' 0.5 mse (bodies), 0.5 mse at the actions taken (four rooms)."""
    if module.__name__.endswith(FOURROOMS):
        return 0.5 * F.mse_loss(q[torch.arange(len(y)), data.actions], y)
    return sum(0.5 * F.mse_loss(qi, y) for qi in q)


@pytest.mark.parametrize("name", [CONTINUOUS, FOURROOMS])
def test_td_loss_trains_the_attention_and_u1_also_through_d2(name):
    """One update_sf of the script against a twin stepped by hand: W_q, W_k, W_v and the gain get gradients and
    Adam steps; u_1's gradient is the hand recall's, with psi_1 live inside d_2 (so not the one with the recall
    term held constant: psi_1 detached in d_2 fails); the chain's rows carry no gradient; no backflow: u_1 is the
    Adam step alone."""
    module = load_script(name)
    net, w, cons = build(module, gain=10.0)  # a recall term well above the tolerance, in both families
    twin, twin_w, twin_cons = build(module, gain=10.0)
    opt = torch.optim.Adam(list(net.parameters())[: len(cons.params)], lr=1e-2)
    opt.add_param_group({"params": list(net.recall.parameters())})
    twin_opt = torch.optim.Adam(list(twin.parameters())[: len(twin_cons.params)], lr=1e-2)
    twin_opt.add_param_group({"params": list(twin.recall.parameters())})
    data, args = inputs(module)
    y = torch.randn(len(args[0]), generator=torch.Generator().manual_seed(3))
    module.update_sf(data, y, net, w, opt, cons)

    sf_params, attention, v = twin_opt.param_groups[0]["params"], list(twin.recall.parameters()), twin_w.detach()
    q = twin(*args, v)
    q = torch.stack(q) if name == CONTINUOUS else q
    psi = twin(*args, v, sfs=True)
    held = psi @ v + (q - psi @ v).detach()  # the recall term held constant
    loss = td_loss(module, q, data, y)
    grads = torch.autograd.grad(loss, sf_params + attention, retain_graph=True)
    held_grads = torch.autograd.grad(td_loss(module, held, data, y), sf_params, retain_graph=True)
    by_hand, _ = hand_recall(module, twin, twin_cons, v, args, psi)
    hand_grads = torch.autograd.grad(td_loss(module, by_hand @ v, data, y), sf_params + attention, retain_graph=True)
    for g, h in zip(grads, hand_grads):
        torch.testing.assert_close(g, h, rtol=1e-4, atol=1e-6)
    assert max((g - h).abs().max() for g, h in zip(grads, held_grads)) > 1e-4, "no gradient into u_1 through d_2"
    assert all(g.abs().sum() > 0 for g in grads[len(sf_params):]), "W_q, W_k, W_v and the gain all learn"
    assert not twin.recall.flat.requires_grad and all(not r.requires_grad for r in twin.recall.rows.values())

    twin_opt.zero_grad()
    loss.backward()
    twin_opt.step()
    for p, g in zip(net.recall.parameters(), grads[len(sf_params):]):
        assert p.grad is not None and torch.equal(p.grad, g)
    assert_same(params(net), params(twin))  # u_1 and the attention: the Adam step, no pull of u_2 on u_1
    twin_cons.step()
    assert torch.equal(cons.rows(), twin_cons.rows())  # then the chain step, forward flow and leak only


def test_actions_get_the_gradient_through_the_slow_sfs_too(xc):
    """The actor's gradient dQ_1/da runs through psi_1 and through the recall term (the slow SFs at (s, pi(s)))."""
    grads = []
    for gain in (0.0, 1.0):
        net, w, _ = build(xc, gain=gain)
        data = batch()
        a = data["actions"].clone().requires_grad_()
        net(data["obs"], a, w.detach(), net.heads[:1])[0].sum().backward()
        grads.append(a.grad)
    assert (grads[0] - grads[1]).abs().max() > 1e-6


@pytest.mark.parametrize("name", [CONTINUOUS, FOURROOMS])
def test_cached_rows_follow_the_chain(name):
    """The fp32 rows are refreshed after a gradient step of u_1, a chain step and a load_state_dict: the recall
    then equals that of a Recall built afresh on the same chain."""
    module = load_script(name)
    net, w, cons = build(module)
    _, args = inputs(module)
    state = cons.state_dict()

    def fresh():
        other = copy.deepcopy(net)
        del other.recall
        other.recall = copy.deepcopy(net.recall)  # the same weights, its consolidation a copy: ...
        other.recall.consolidation, other.recall.version = cons, None  # ... pointed back at this chain
        other.recall.flat = cons.live.repeat(K - 1, 1)
        other.recall.rows = {n: c.view(K - 1, *p.shape) for (n, _), c, p in zip(
            list(net.named_parameters())[: len(cons.params)], other.recall.flat.split(
                [p.numel() for p in cons.params], 1), cons.params)}
        return other(*args, w.detach())

    with torch.no_grad():
        net(*args, w.detach())  # fills the cache
        for change in ("gradient", "step", "load"):
            if change == "gradient":
                for p in net.parameters():
                    p.add_(0.1)
            elif change == "step":
                for _ in range(3):
                    cons.step()
            else:
                cons.load_state_dict(state)
            ours = net(*args, w.detach())
            assert_same(ours if name == FOURROOMS else list(ours), fresh() if name == FOURROOMS else list(fresh()))


# ---------------------------------------------------------------------------------------------------------------
# The scripts, run as a user runs them
# ---------------------------------------------------------------------------------------------------------------
BODIES = ["--env-id", "cheetah", "--total-timesteps", "800", "--learning-starts", "500", "--batch-size", "16",
          "--hidden-dim", "16", "--buffer-size", "1000", "--eval-frequency", "800", "--eval-episodes", "1",
          "--drift-period", "4000", "--episodes-per-change", "1", "--no-progress", "--seed", "3",
          "--drift", "periodic"]  # 150 updates: losses logged at 100
ROOMS = ["--total-timesteps", "160", "--steps-per-task", "80", "--learning-starts", "50", "--train-frequency", "1",
         "--batch-size", "4", "--buffer-size", "500", "--eval-frequency", "100", "--eval-steps", "20",
         "--obs-size", "8", "--max-episode-steps", "30", "--feature-dim", "16", "--hidden-dim", "32", "--no-progress",
         "--drift", "ou"]  # 110 updates
SLOW_TAGS = {f"attention/u{k}" for k in range(2, 10)} | {"attention/gain"} | {
    f"consolidation/u{k}_distance" for k in range(2, 10)}
_RUNS = {}


def smoke(tmp_path_factory):
    """Both scripts once, side by side (cached for the module): {script: (status, output, run folder)}."""
    if not _RUNS:
        root = tmp_path_factory.mktemp("xattn")
        runs = {CONTINUOUS: BODIES, FOURROOMS: ROOMS}
        processes = {name: start_script(name, args, root / name) for name, args in runs.items()}
        for name, process in processes.items():
            output, _ = process.communicate(timeout=600)
            (run,) = run_dirs(root / name)
            _RUNS[name] = (process.returncode, output, run)
    return _RUNS


@pytest.mark.slow
@pytest.mark.parametrize("name", [CONTINUOUS, FOURROOMS])
def test_smoke_run(name, tmp_path_factory):
    """Exit 0; every TB scalar (attention/u2..u9 and the gain among them) and summary number present and finite."""
    status, output, run = smoke(tmp_path_factory)[name]
    assert status == 0, output[-3000:]
    assert "Traceback" not in output and output.rstrip().splitlines()[-1].startswith("done: final eval return")
    result = summary(run)
    assert result["status"] == "ok" and result["global_step"] == (800 if name == CONTINUOUS else 160)
    for key in ("final_eval_return", "auc", "sps", "wall_time_s"):
        assert math.isfinite(result[key]), key
    assert SLOW_TAGS <= set(result["losses"]) and all(map(math.isfinite, result["losses"].values()))
    tags = scalars(run)
    assert SLOW_TAGS | {"losses/reward_loss", "sf/w_norm", "eval/episodic_return", "drift/value"} <= set(tags)
    assert len(tags["attention/u9"]) == 1 and result["losses"]["attention/u9"] == tags["attention/u9"][-1][1]
    for tag, values in tags.items():
        assert values and all(math.isfinite(v) for _, v in values), tag
    last = [tags[f"attention/u{k}"][-1][1] for k in range(2, 10)]  # update 100: 99 done, u_2..u_4 past their T
    assert min(last[:3]) > 0 and max(last[3:]) == 0 and sum(last) <= 1 + 1e-5
    assert result["args"]["drift"] == ("periodic" if name == CONTINUOUS else "ou")
