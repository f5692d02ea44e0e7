"""Tests of the continuous-control scripts: algorithms/td3.py, td3_sc.py, sf.py, sf_sc.py (docs/continuous.md).

The update functions and the networks are checked against hand computations in-process (seconds), in every
script that has them (the TD3 and SF families, each sibling's own mechanism made a no-op); the scripts then run
as a user runs them (`python algorithms/X.py ...`, cwd = repo root, no PYTHONPATH) at tiny sizes, marked slow,
with the runs shared by the checks through a module-level cache.
"""
import copy
import inspect
import math
import runpy
import shutil
import signal
import sys
import time

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from consolidation import Consolidation
from inprocess import Script, until_the_loop
from util import (ROOT, SAME_RUN_KEYS, SF_FAMILY, TD3_FAMILY, as_base, assert_same_run, layers_by_hand, load_script,
                  run_dirs, run_script, scalars, sf_side, start_script, summary, wait_for, with_recall)

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py: the in-process runs, 5-10x faster loaded

SCRIPTS = ("td3", "td3_sc", "sf", "sf_sc")
CONTINUOUS = (*TD3_FAMILY, *SF_FAMILY)
# each script's smoke run under another drift kind (each drift process is checked in tests/test_envs.py)
DRIFT_OF = {"td3": "ou", "td3_sc": "nonperiodic", "sf": "none", "sf_sc": "periodic"}
K = 9
TINY = ["--env-id", "cheetah", "--total-timesteps", "2000", "--learning-starts", "500", "--batch-size", "32",
        "--hidden-dim", "32", "--buffer-size", "5000", "--eval-frequency", "1000", "--eval-episodes", "1",
        "--drift-period", "4000", "--episodes-per-change", "1", "--no-progress", "--seed", "3"]
SUMMARY_KEYS = {"status", "error", "final_eval_return", "auc", "sps", "wall_time_s", "global_step", "n_updates",
                "device", "losses", "physics_errors", "args", "eval_steps", "eval_returns"}
BASE_TAGS = {"charts/episodic_return", "charts/episodic_length", "charts/SPS", "drift/value", "eval/episodic_return",
             "eval/auc", "losses/qf1_loss", "losses/qf2_loss", "losses/qf_loss", "losses/actor_loss",
             "losses/qf1_values"}
SF_TAGS = {"losses/reward_loss", "sf/w_norm"}
SC_TAGS = {f"consolidation/u{k}_distance" for k in range(2, K + 1)}


@pytest.fixture(scope="module")
def td3():
    return load_script("td3")


@pytest.fixture(scope="module")
def sf():
    return load_script("sf")


@pytest.fixture(scope="module", params=TD3_FAMILY)
def td3_like(request):
    """Each script with TD3's critic, actor and update functions."""
    return load_script(request.param)


@pytest.fixture(scope="module", params=SF_FAMILY)
def sf_like(request):
    """Each script with SF's network, actor and update functions."""
    return load_script(request.param)


def batch(obs_dim=3, act_dim=2, n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return dict(obs=torch.randn(n, obs_dim, generator=g), actions=torch.rand(n, act_dim, generator=g) * 2 - 1,
                next_obs=torch.randn(n, obs_dim, generator=g), returns=torch.randn(n, generator=g),
                discounts=torch.tensor([0.99**3, 0.0, 0.99, 0.99**2, 0.99**3, 0.99**3])[:n],
                rewards=torch.randn(n, generator=g), next_obs_1=torch.randn(n, obs_dim, generator=g))


def params(*nets):
    return [p.detach().clone() for net in nets for p in net.parameters()]


def assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


def assert_close_params(a, b):
    """A script's step against the hand computation's: a few ulps apart at most (the two may order the same sums
    differently); a wrong loss moves Adam's first step by ~lr."""
    assert len(a) == len(b)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=1e-6, atol=1e-7)


def assert_changed(before, after):
    assert any(not torch.equal(x, y) for x, y in zip(before, after))


# ---------------------------------------------------------------------------------------------------------------
# The paper's TD3 (Yarats et al. 2021's DDPG with twin Q heads), by hand
# ---------------------------------------------------------------------------------------------------------------
EPS = 1e-6  # the TruncatedNormal's margin inside [-1, 1]


def td3_nets(module, seed=0):
    torch.manual_seed(seed)
    actor, qf = module.Actor(3, 2, 8), module.Critic(3, 2, 8)
    return actor, qf, copy.deepcopy(qf)


TRUNK, HEAD = ("linear", "layernorm", "tanh"), ("linear", "relu", "linear")  # Yarats et al. 2021's layers


def actor_by_hand(actor, x):
    """tanh(L3 relu(L2 tanh(LayerNorm(L1 x)))), from the modules' parameters."""
    return torch.tanh(layers_by_hand(actor.policy, HEAD, layers_by_hand(actor.trunk, TRUNK, x)))


def critic_by_hand(qf, x, a):
    """(Q_1, Q_2): one trunk tanh(LayerNorm(L [x, a])), each head L2 relu(L1 h)."""
    h = layers_by_hand(qf.trunk, TRUNK, torch.cat([x, a], 1))
    return [layers_by_hand(head, HEAD, h)[:, 0] for head in qf.heads]


def clipped_sample_by_hand(mean, std, clip, seed):
    """mean + clip(std z, -clip, clip), z the N(0, 1) draws torch makes after manual_seed(seed), into [-1, 1]."""
    torch.manual_seed(seed)
    noise = std * torch.randn(mean.shape)
    noise = noise if clip is None else noise.clamp(-clip, clip)
    return (mean + noise).clamp(-1 + EPS, 1 - EPS)


def disagree(qf):
    for p in qf.heads[1].parameters():  # make the two heads disagree clearly
        p.data.mul_(3.0)
    return qf


def test_truncated_normal_clips_the_noise_then_the_action_with_a_straight_through_gradient(td3):
    mean = torch.tensor([[0.0, 0.95], [-0.99, 0.5], [0.2, -0.1]], requires_grad=True)
    torch.manual_seed(4)
    x = td3.TruncatedNormal(mean, 10.0).sample(clip=0.3)
    expected = clipped_sample_by_hand(mean.detach(), 10.0, 0.3, seed=4)
    torch.testing.assert_close(x.detach(), expected, rtol=0, atol=0)
    assert ((x - mean).abs() <= 0.3 + 1e-6).all() and (x.abs() <= 1 - EPS).all()
    assert (x.detach() == 1 - EPS).any() or (x.detach() == -1 + EPS).any()  # the [-1, 1] clamp did act
    x.sum().backward()  # straight-through: d x / d mean = 1 even where the clamp acted
    torch.testing.assert_close(mean.grad, torch.ones_like(mean), rtol=0, atol=0)
    # exploration: no clip of the noise (std 10: most samples land on the bounds)
    torch.manual_seed(5)
    x = td3.TruncatedNormal(torch.zeros(1000, 2), 10.0).sample()
    torch.testing.assert_close(x, clipped_sample_by_hand(torch.zeros(1000, 2), 10.0, None, seed=5), rtol=0, atol=0)
    assert (x.abs() <= 1 - EPS).all() and (x.abs() > 0.3).float().mean() > 0.9
    # std sets the spread: at std 0.2 unclipped noise has std ~0.2
    torch.manual_seed(6)
    assert abs(td3.TruncatedNormal(torch.zeros(20_000), 0.2).sample().std().item() - 0.2) < 0.01


def test_evaluation_takes_the_mean_and_exploration_samples(td3):
    """The deterministic policy is the actor's output (the TruncatedNormal's mean); acting samples it."""
    actor, *_ = td3_nets(td3)
    x = torch.randn(4, 3)
    torch.testing.assert_close(actor(x), actor_by_hand(actor, x))
    for script in CONTINUOUS:
        source = (ROOT / "algorithms" / f"{script}.py").read_text()
        start = source.index("        def policy(obs):")
        policy = source[start:source.index("\n\n", start)]
        assert "actor(" in policy and "TruncatedNormal" not in policy, script  # evaluation: the mean
        start = source.index("                mean = actor(")
        acting = source[start:source.index("            next_obs, reward", start)]
        assert "TruncatedNormal(mean, args.stddev).sample()" in acting, script  # exploration: unclipped sample


@pytest.mark.parametrize("script", CONTINUOUS)
def test_the_networks_compute_their_layers_in_the_documented_order(script):
    """Every continuous script's actor (and TD3's critic, trunk and heads; SF's feature-task net and SF heads) on
    random inputs, against the layers applied by hand in their order: Linear -> LayerNorm -> Tanh trunks (a Tanh
    before the LayerNorm fails), Linear -> ReLU -> Linear heads."""
    module = load_script(script)
    torch.manual_seed(0)
    x, a, w = torch.randn(5, 3), torch.rand(5, 2) * 2 - 1, torch.randn(4)
    nets = (sf_nets(module) if script.startswith("sf") else td3_nets(module))[:2]
    with torch.no_grad():
        for m in (m for net in nets for m in net.modules() if isinstance(m, torch.nn.LayerNorm)):
            m.weight.normal_(), m.bias.normal_()  # LayerNorm's affine away from (1, 0), whatever the init
        actor, inputs = nets[0], torch.cat([x, w.expand(5, -1)], 1) if script.startswith("sf") else x
        torch.testing.assert_close(actor.trunk(inputs), layers_by_hand(actor.trunk, TRUNK, inputs))
        torch.testing.assert_close(actor(inputs), actor_by_hand(actor, inputs))
        if script.startswith("td3"):
            qf, xa = nets[1], torch.cat([x, a], 1)
            torch.testing.assert_close(qf.trunk(xa), layers_by_hand(qf.trunk, TRUNK, xa))
            torch.testing.assert_close(list(qf(x, a)), critic_by_hand(qf, x, a))
        else:
            net, xwa = nets[1], torch.cat([x, F.normalize(w, dim=0).expand(5, -1), a], 1)
            torch.testing.assert_close(net.feature_task(xwa), layers_by_hand(net.feature_task, FEATURES, xwa))
            torch.testing.assert_close(list(net(x, a, w)), sf_by_hand(net, x, a, w))


def test_td3_target_is_the_min_of_the_target_heads_at_a_clipped_sample_of_the_live_actor(td3_like):
    td3 = td3_like
    actor, qf, qf_target = td3_nets(td3)
    disagree(qf_target)
    data = batch()
    torch.manual_seed(1)
    y = td3.td_target(data, actor, qf_target, 0.5, 0.3)
    with torch.no_grad():
        a_next = clipped_sample_by_hand(actor_by_hand(actor, data["next_obs"]), 0.5, 0.3, seed=1)
        q1, q2 = critic_by_hand(qf_target, data["next_obs"], a_next)
    assert (q1 != q2).all() and (q1 < q2).any() and (q2 < q1).any()
    expected = data["returns"] + data["discounts"] * torch.minimum(q1, q2)  # y = r_n + gamma^n min(Q1', Q2')
    torch.testing.assert_close(y, expected)
    assert not y.requires_grad
    torch.manual_seed(1)  # the online critic is not the target's: another y
    assert not torch.allclose(td3.td_target(data, actor, qf, 0.5, 0.3), y)


def test_td3_critic_update_is_one_adam_step_on_mse_q1_plus_mse_q2_and_touches_only_the_critic(td3_like):
    td3 = td3_like
    actor, qf, _ = td3_nets(td3)
    disagree(qf)
    ref, actor_before = copy.deepcopy(qf), params(actor)
    extra = as_base(td3, "update_critics", qf)
    opt, ref_opt = torch.optim.Adam(qf.parameters(), lr=1e-2), torch.optim.Adam(ref.parameters(), lr=1e-2)
    data, y = batch(), torch.randn(6)
    q1, loss1, loss2 = td3.update_critics(data, y, qf, opt, *extra)
    r1, r2 = critic_by_hand(ref, data["obs"], data["actions"])
    torch.testing.assert_close(loss1, ((r1 - y) ** 2).mean())  # the authors' mse: no factor 0.5
    torch.testing.assert_close(loss2, ((r2 - y) ** 2).mean())
    torch.testing.assert_close(q1, r1.detach())
    ref_opt.zero_grad()
    (((r1 - y) ** 2).mean() + ((r2 - y) ** 2).mean()).backward()
    ref_opt.step()
    assert_close_params(params(qf), params(ref))
    assert_same(params(actor), actor_before)


def test_td3_actor_update_ascends_min_q_at_a_clipped_sample_and_steps_only_the_actor(td3_like):
    """The heads disagree, each the smaller one on some rows: an actor loss on Q_1 alone (or on the max) fails."""
    td3 = td3_like
    actor, qf, _ = td3_nets(td3)
    disagree(qf)
    ref_actor, critic_before = copy.deepcopy(actor), params(qf)
    opt, ref_opt = torch.optim.Adam(actor.parameters(), lr=1e-2), torch.optim.Adam(ref_actor.parameters(), lr=1e-2)
    data = batch()
    torch.manual_seed(2)
    loss = td3.update_actor(data, actor, qf, 0.5, 0.3, opt)
    assert all(p.grad is None for p in qf.parameters())  # the actor's backward writes no critic gradient
    mean = actor_by_hand(ref_actor, data["obs"])
    a = clipped_sample_by_hand(mean.detach(), 0.5, 0.3, seed=2)
    a = mean + (a - mean).detach()  # the sample's gradient is the mean's (straight-through)
    q1, q2 = critic_by_hand(qf, data["obs"], a)
    assert (q1 < q2).any() and (q2 < q1).any()  # the min picks each head somewhere
    ref_loss = -torch.minimum(q1, q2).mean()
    torch.testing.assert_close(loss, ref_loss.detach())
    ref_opt.zero_grad()
    ref_loss.backward()
    ref_opt.step()
    assert_close_params(params(actor), params(ref_actor))
    assert_same(params(qf), critic_before)


@pytest.mark.parametrize("script", CONTINUOUS)
def test_soft_update_moves_the_target_one_percent_towards_the_online_net(script):
    """target <- (1 - tau) target + tau online at tau = 0.01, the online net untouched."""
    module = load_script(script)
    online, target = torch.nn.Linear(2, 3), torch.nn.Linear(2, 3)
    with torch.no_grad():
        for p, tp in zip(online.parameters(), target.parameters()):
            p.fill_(1.0)
            tp.copy_(torch.arange(tp.numel(), dtype=torch.float32).view_as(tp))
    before = params(target)
    module.soft_update(online, target, module.Args().tau)
    assert module.Args().tau == 0.01
    for tp, b in zip(target.parameters(), before):
        torch.testing.assert_close(tp.detach(), 0.99 * b + 0.01 * 1.0)
    assert all((p == 1.0).all() for p in online.parameters())


@pytest.mark.slow
@pytest.mark.parametrize("script", CONTINUOUS)
def test_actor_and_target_critic_update_at_every_update(script, tmp_path, monkeypatch):
    """No delay: run in-process for 60 updates; the critic and the actor each take one Adam step per update and the
    target critic one soft update (tau = 0.01) per update."""
    original, soft = torch._foreach_lerp_, []
    monkeypatch.setattr(torch, "_foreach_lerp_", lambda targets, nets, weight: soft.append((weight, len(targets)))
                        or original(targets, nets, weight))
    monkeypatch.setattr(sys, "argv", [script, "--env-id", "cheetah", "--total-timesteps", "620", "--learning-starts",
                                      "500", "--batch-size", "8", "--hidden-dim", "8", "--buffer-size", "1000",
                                      "--eval-frequency", "1000", "--eval-episodes", "1", "--checkpoint-frequency",
                                      "0", "--no-progress", "--runs-dir", str(tmp_path)])
    run = runpy.run_path(str(ROOT / "algorithms" / f"{script}.py"), run_name="__main__")
    assert run["n_updates"] == 60
    target = run["qf_target"] if "qf_target" in run else run["target_heads"]
    assert soft == [(0.01, len(list(target.parameters())))] * 60  # one soft update of the whole target per update
    for net, opt in ((run["actor"], run["actor_optimizer"]), (run.get("qf", run.get("sf")), run["q_optimizer"])):
        assert int(opt.state[next(net.parameters())]["step"]) == 60  # one Adam step per update


def test_td3_sc_critic_update_is_the_gradient_step_then_the_chain_step():
    """The order of Algorithm 1: u_1^{t+1/2} from Adam, then Eqs. 12-14 (reversing the two fails this test)."""
    td3_sc = load_script("td3_sc")
    actor, qf, _ = td3_nets(td3_sc)
    ref = copy.deepcopy(qf)
    opt, ref_opt = torch.optim.Adam(qf.parameters(), lr=1e-2), torch.optim.Adam(ref.parameters(), lr=1e-2)
    cons, ref_cons = Consolidation(list(qf.parameters()), 3), Consolidation(list(ref.parameters()), 3)
    for seed in range(3):
        data, y = batch(seed=seed), torch.randn(6)
        td3_sc.update_critics(data, y, qf, opt, cons)
        ref_loss = sum(((q - y) ** 2).mean() for q in critic_by_hand(ref, data["obs"], data["actions"]))
        ref_opt.zero_grad()
        ref_loss.backward()
        ref_opt.step()
        ref_cons.step()
    assert_same(params(qf), params(ref))
    torch.testing.assert_close(cons.rows(), ref_cons.rows(), rtol=0, atol=0)
    assert (cons.distances() > 0).all()


# ---------------------------------------------------------------------------------------------------------------
# SF's updates, by hand
# ---------------------------------------------------------------------------------------------------------------
FEATURES, SF_HEAD = (*TRUNK, "linear"), ("linear", "relu", "linear", "relu", "linear")


def sf_nets(module, seed=0):
    torch.manual_seed(seed)
    actor, net = module.Actor(3 + 4, 2, 8), with_recall(module, module.SFNetwork(3, 2, 4, 8), 4)
    w = torch.nn.Parameter(torch.randn(4))
    return actor, net, w, copy.deepcopy(net.heads)


def sf_by_hand(net, x, a, w, heads=None):
    """(Q_1, Q_2), Q_i = psi_i(h)^T w (Eq. 2): h = L2 tanh(LayerNorm(L1 [x, w/|w|, a])), psi_i = L5 relu(L4 relu(L3
    h)), from the modules' parameters (the cross-attention scripts' recall left out: at gain 0 it adds nothing)."""
    h = layers_by_hand(net.feature_task, FEATURES, torch.cat([x, (w / w.norm()).expand(len(x), -1), a], 1))
    return [layers_by_hand(head, SF_HEAD, h) @ w for head in (heads or net.heads)]


@torch.no_grad()
def each_head_smaller_somewhere(net, heads, x, a, w):
    """Shift psi_2's last bias along w by the median of Q_2 - Q_1 at (x, a): each head is the smaller on some rows."""
    q1, q2 = sf_by_hand(net, x, a, w, heads)
    heads[1][-1].bias.sub_((q2 - q1).median() * w / w.norm() ** 2)


def test_sf_target_is_the_clipped_double_q_of_the_target_heads_on_the_live_features(sf_like):
    sf = sf_like
    actor, net, w, target_heads = sf_nets(sf)
    for p in target_heads[1].parameters():
        p.data.mul_(3.0)
    data, w_unit = batch(), w.detach() / w.detach().norm()
    with torch.no_grad():  # a clipped sample of the live actor at [s', w/|w|] (no target actor)
        mean = actor_by_hand(actor, torch.cat([data["next_obs"], w_unit.expand(6, -1)], 1))
        a_next = clipped_sample_by_hand(mean, 0.5, 0.3, seed=1)
    each_head_smaller_somewhere(net, target_heads, data["next_obs"], a_next, w.detach())
    torch.manual_seed(1)
    y = sf.td_target(data, actor, net, target_heads, w.detach(), 0.5, 0.3)
    with torch.no_grad():
        q1, q2 = sf_by_hand(net, data["next_obs"], a_next, w.detach(), target_heads)  # the live feature net
    assert (q1 < q2).any() and (q2 < q1).any()
    torch.testing.assert_close(y, data["returns"] + data["discounts"] * torch.minimum(q1, q2))


def test_sf_psi_update_trains_the_sf_side_only(sf_like):
    """L_psi (Eq. 6) steps the feature-task net and the heads; w and the actor are constants there."""
    sf = sf_like
    actor, net, w, *_ = sf_nets(sf)
    with torch.no_grad():  # the two heads disagree
        for p in net.heads[1].parameters():
            p.mul_(3.0)
    ref, w_before, actor_before = copy.deepcopy(net), w.detach().clone(), params(actor)
    opt, ref_opt = torch.optim.Adam(sf_side(net), lr=1e-2), torch.optim.Adam(sf_side(ref), lr=1e-2)
    data, y = batch(), torch.randn(6)
    _, loss1, _ = sf.update_sf(data, y, net, w, opt, *as_base(sf, "update_sf", net))
    q1, q2 = sf_by_hand(ref, data["obs"], data["actions"], w.detach())
    torch.testing.assert_close(loss1, 0.5 * ((q1 - y) ** 2).mean())
    ref_opt.zero_grad()
    (0.5 * ((q1 - y) ** 2).mean() + 0.5 * ((q2 - y) ** 2).mean()).backward()
    ref_opt.step()
    assert_close_params(sf_side(net), sf_side(ref))
    assert w.grad is None and torch.equal(w.detach(), w_before)
    assert_same(params(actor), actor_before)


def test_sf_reward_loss_trains_only_w_through_stop_gradient_features(sf_like):
    """L_w (Eq. 5) = 0.5 (r_{t+1} - phi_bar(s_{t+1}, pi(s_{t+1}))^T w)^2: no gradient reaches phi or the actor."""
    sf = sf_like
    actor, net, w, *_ = sf_nets(sf)
    before = params(net, actor)
    w_ref = torch.nn.Parameter(w.detach().clone())
    opt, ref_opt = torch.optim.Adam([w], lr=1e-2), torch.optim.Adam([w_ref], lr=1e-2)
    data = batch()
    loss = sf.update_w(data, net, actor, w, opt)
    s1, w_unit = data["next_obs_1"], w_ref.detach() / w_ref.detach().norm()
    a1 = actor_by_hand(actor, torch.cat([s1, w_unit.expand(6, -1)], 1))
    h = layers_by_hand(net.feature_task, FEATURES, torch.cat([s1, w_unit.expand(6, -1), a1], 1))
    phi = F.normalize(h, dim=1).detach()
    ref_loss = 0.5 * ((data["rewards"] - phi @ w_ref) ** 2).mean()
    torch.testing.assert_close(loss, ref_loss.detach())
    ref_opt.zero_grad()
    ref_loss.backward()
    ref_opt.step()
    torch.testing.assert_close(w.detach(), w_ref.detach(), rtol=0, atol=0)
    assert all(p.grad is None for p in [*net.parameters(), *actor.parameters()])  # the stop-gradient
    assert_same(params(net, actor), before)


def test_sf_actor_update_ascends_min_q_at_a_clipped_sample_and_steps_only_the_actor(sf_like):
    """The heads disagree, each the smaller one on some rows: an actor loss on Q_1 alone (or on the max) fails."""
    sf = sf_like
    actor, net, w, *_ = sf_nets(sf)
    data, w_unit = batch(), w.detach() / w.detach().norm()
    mean = actor_by_hand(actor, torch.cat([data["obs"], w_unit.expand(6, -1)], 1))
    a = mean + (clipped_sample_by_hand(mean.detach(), 0.5, 0.3, seed=2) - mean).detach()  # straight-through
    each_head_smaller_somewhere(net, net.heads, data["obs"], a, w.detach())
    ref_actor, sf_before = copy.deepcopy(actor), params(net)
    opt, ref_opt = torch.optim.Adam(actor.parameters(), lr=1e-2), torch.optim.Adam(ref_actor.parameters(), lr=1e-2)
    torch.manual_seed(2)
    loss = sf.update_actor(data, actor, net, w, 0.5, 0.3, opt)
    assert all(p.grad is None for p in net.parameters())  # nor an SF gradient
    mean = actor_by_hand(ref_actor, torch.cat([data["obs"], w_unit.expand(6, -1)], 1))
    a = mean + (clipped_sample_by_hand(mean.detach(), 0.5, 0.3, seed=2) - mean).detach()
    q1, q2 = sf_by_hand(net, data["obs"], a, w.detach())
    assert (q1 < q2).any() and (q2 < q1).any()
    ref_loss = -torch.minimum(q1, q2).mean()
    torch.testing.assert_close(loss, ref_loss.detach())
    ref_opt.zero_grad()
    ref_loss.backward()
    ref_opt.step()
    assert_close_params(params(actor), params(ref_actor))
    assert_same(params(net), sf_before)
    assert w.grad is None


def test_sf_sc_psi_update_is_the_gradient_step_then_the_chain_step():
    sf_sc = load_script("sf_sc")
    actor, net, w, *_ = sf_nets(sf_sc)
    ref = copy.deepcopy(net)
    opt, ref_opt = torch.optim.Adam(net.parameters(), lr=1e-2), torch.optim.Adam(ref.parameters(), lr=1e-2)
    cons, ref_cons = Consolidation(list(net.parameters()), 3), Consolidation(list(ref.parameters()), 3)
    for seed in range(3):
        data, y = batch(seed=seed), torch.randn(6)
        sf_sc.update_sf(data, y, net, w, opt, cons)
        q1, q2 = ref(data["obs"], data["actions"], w.detach())
        ref_opt.zero_grad()
        (0.5 * F.mse_loss(q1, y) + 0.5 * F.mse_loss(q2, y)).backward()
        ref_opt.step()
        ref_cons.step()
    assert_same(params(net), params(ref))
    torch.testing.assert_close(cons.rows(), ref_cons.rows(), rtol=0, atol=0)


def test_q_is_psi_dot_w(sf_like):
    sf = sf_like
    torch.manual_seed(0)
    net = with_recall(sf, sf.SFNetwork(obs_dim=5, act_dim=2, feature_dim=10, hidden_dim=16), 10)
    x, a, w = torch.randn(4, 5), torch.rand(4, 2) * 2 - 1, torch.randn(10)
    q1, q2 = net(x, a, w)
    h = net.feature_task(torch.cat([x, (w / w.norm()).expand(4, -1), a], 1))
    torch.testing.assert_close(net.features(x, w / w.norm(), a), h)
    torch.testing.assert_close(q1, net.heads[0](h) @ w)
    torch.testing.assert_close(q2, net.heads[1](h) @ w)
    # h sees only the direction of w, Q uses the raw w: doubling w doubles Q
    torch.testing.assert_close(net(x, a, 2 * w)[0], 2 * q1)


# ---------------------------------------------------------------------------------------------------------------
# Pieces: n-step returns, the buffer's state, the progress line, what the scripts share
# ---------------------------------------------------------------------------------------------------------------
class _Indices:
    """Stands in for the buffer's generator so that sample() returns chosen indices."""

    def __init__(self, idx):
        self.idx = np.asarray(idx)

    def integers(self, low, high, size):
        assert size == len(self.idx) and self.idx.max() < high
        return self.idx


def nstep(rb, idx):
    rng, rb.rng = rb.rng, _Indices(idx)
    d = rb.sample(len(idx))
    rb.rng = rng
    return d["returns"], d["next_obs"][:, 0], d["discounts"]


def test_nstep_returns_by_hand(td3):
    g = 0.5
    rb = td3.ReplayBuffer(size=10, obs_dim=1, act_dim=1, n_step=3, gamma=g, seed=0)
    # episode A: entries 0-1, truncated at 1; B: 2-4, terminal at 4; C: 5-6, still running (6 is the newest)
    steps = [(1, False, False), (2, False, True), (4, False, False), (8, False, False), (16, True, False),
             (32, False, False), (64, False, False)]
    for i, (reward, terminated, truncated) in enumerate(steps):
        rb.add([i], [100 + i], [0.0], reward, terminated, truncated)
    returns, next_obs, discounts = nstep(rb, range(7))
    np.testing.assert_allclose(returns, [1 + g * 2, 2, 4 + g * 8 + g**2 * 16, 8 + g * 16, 16, 32 + g * 64, 64])
    np.testing.assert_array_equal(next_obs, [101, 101, 104, 104, 104, 106, 106])  # truncation: its stored next_obs
    np.testing.assert_allclose(discounts, [g**2, g, 0, 0, 0, g**2, g])  # terminal: no bootstrap; gamma^k used
    rb.rng = _Indices(range(7))  # one-step fields (the reward loss): the sampled step's own reward and next obs
    d = rb.sample(7)
    np.testing.assert_array_equal(d["rewards"], [s[0] for s in steps])
    np.testing.assert_array_equal(d["next_obs_1"][:, 0], 100 + np.arange(7))

    # the ring: after wrapping, the newest entry (the write head - 1) stops the sum and the oldest entries are
    # never read as if they followed it
    for i in range(7, 13):  # entries 7..9 then 0..2 (overwritten), one long episode
        rb.add([i], [100 + i], [0.0], 1.0, False, False)
    returns, next_obs, discounts = nstep(rb, [7, 8, 9, 1, 2, 3])
    np.testing.assert_allclose(returns, [1 + g + g**2] * 3 + [1 + g, 1, 8 + g * 16])
    np.testing.assert_array_equal(next_obs, [109, 110, 111, 112, 112, 104])  # 8 -> 9 -> 0 wraps; 2 is the newest
    np.testing.assert_allclose(discounts, [g**3, g**3, g**3, g**2, g, 0])
    assert len(rb) == 10


@pytest.mark.parametrize("filled", [7, 13])  # part-filled, and wrapped
def test_buffer_state_dict_round_trip_continues_identically(td3, filled):
    rb = td3.ReplayBuffer(size=10, obs_dim=2, act_dim=1, n_step=3, gamma=0.9, seed=5)
    for i in range(filled):
        rb.add([i, -i], [i + 1, -i], [0.1 * i], float(i), i % 5 == 4, i % 7 == 6)
    rb.sample(4)  # the sampler has moved
    state = rb.state_dict()
    other = td3.ReplayBuffer(size=10, obs_dim=2, act_dim=1, n_step=3, gamma=0.9, seed=99)
    other.load_state_dict(state)
    assert len(other) == len(rb)
    for _ in range(3):
        a, b = rb.sample(8), other.sample(8)
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        rb.add([1, 1], [2, 2], [0.5], 1.0, False, False)
        other.add([1, 1], [2, 2], [0.5], 1.0, False, False)


def test_progress_eta_uses_the_rate_of_the_current_phase(td3):
    """10,000 random steps at 1000 steps/s, then learning at 10 steps/s: the ETA is (remaining) / 10, not the
    whole-run average; the random phase says when learning starts; '-' before the first episode."""
    progress = td3.Progress(total=110_000, learning_starts=10_000)
    t0, _ = progress.marks[0]
    line = progress.line(5000, None, t0 + 5)
    assert "SPS 1000" in line and "learning starts in 0:00:05" in line and line.endswith("last episodic return -")
    progress.line(10_000, 12.0, t0 + 10)
    progress.line(10_010, 12.0, t0 + 11)  # learning starts: the fast phase is forgotten
    line = progress.line(10_100, 12.5, t0 + 20)
    assert "SPS 10 " in line and "ETA 2:46:30" in line and "last episodic return 12.5" in line  # 99,900 / 10
    assert "nan" not in progress.line(10_200, None, t0 + 30)


def test_buffer_and_loop_code_shared(td3, sf):
    """td3.py and sf.py share the buffer, the actor, the evaluation, checkpointing and the progress line."""
    for name in ("ReplayBuffer", "Actor", "TruncatedNormal", "evaluate", "write_summary", "soft_update", "paper_budget",
                 "save_checkpoint", "Progress", "hms", "fail"):
        assert inspect.getsource(getattr(td3, name)) == inspect.getsource(getattr(sf, name)), name


def test_checkpoint_write_is_atomic(td3, tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    td3.save_checkpoint(path, {"step": 1})

    def crash(obj, f):
        open(f, "wb").write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(td3.torch, "save", crash)
    with pytest.raises(OSError):
        td3.save_checkpoint(path, {"step": 2})
    assert torch.load(path) == {"step": 1}  # the previous checkpoint survives


# ---------------------------------------------------------------------------------------------------------------
# The scripts, run as a user runs them
# ---------------------------------------------------------------------------------------------------------------
_RUNS = {}


def tiny_run(script, drift, tmp_path_factory, extra=()):
    """One tiny run per (script, drift, extra), cached for the module."""
    key = (script, drift, tuple(extra))
    if key not in _RUNS:
        runs_dir = tmp_path_factory.mktemp(f"{script}_{drift}")
        proc, dirs = run_script(script, [*TINY, "--drift", drift, *extra], runs_dir)
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert len(dirs) == 1, dirs
        _RUNS[key] = (proc, dirs[0], summary(dirs[0]))
    return _RUNS[key]


def values(tags, tag):
    return [v for _, v in tags[tag]]


def smoke_run(script, tmp_path_factory):
    """The script's one smoke run (under its DRIFT_OF kind, --save-model), shared by the checks below."""
    return tiny_run(script, DRIFT_OF[script], tmp_path_factory, ["--save-model"])


@pytest.mark.slow
@pytest.mark.parametrize("script", SCRIPTS)
def test_smoke_run(script, tmp_path_factory):
    drift = DRIFT_OF[script]
    proc, run_dir, s = smoke_run(script, tmp_path_factory)
    assert SUMMARY_KEYS <= set(s)
    assert s["status"] == "ok" and s["error"] is None and s["device"] == "cpu"
    assert s["global_step"] == 2000 and s["eval_steps"] == [1000, 2000] and s["n_updates"] == 750
    numbers = [s[k] for k in ("final_eval_return", "auc", "sps", "wall_time_s")] + s["eval_returns"]
    assert all(isinstance(x, float) and math.isfinite(x) for x in numbers), numbers
    assert s["physics_errors"] == 0
    assert s["args"]["drift"] == drift and s["args"]["env_id"] == "cheetah"
    assert s["args"].get("chain") == ("authors" if script.endswith("_sc") else None)  # the chain is recorded
    assert not (run_dir / "checkpoint.pt").exists()  # a finished run leaves nothing to resume
    assert "Traceback" not in proc.stderr and "settotalmass" not in proc.stderr

    tags = scalars(run_dir)
    expected = BASE_TAGS | (SF_TAGS if script.startswith("sf") else set()) | (SC_TAGS if "_sc" in script else set())
    assert expected <= set(tags), expected - set(tags)
    assert not any(tag.startswith("consolidation/") for tag in tags) or "_sc" in script
    assert all(math.isfinite(v) for tag in tags for v in values(tags, tag))
    assert set(s["losses"]) == {t for t in expected if t.startswith(("losses/", "consolidation/", "sf/"))}
    assert s["losses"]["losses/qf_loss"] == pytest.approx(values(tags, "losses/qf_loss")[-1])
    assert values(tags, "eval/episodic_return") == pytest.approx(s["eval_returns"])
    assert values(tags, "eval/auc")[-1] == pytest.approx(s["auc"])
    assert s["auc"] == pytest.approx(0.5 * 1000 * sum(s["eval_returns"]))  # trapezoid, two points
    drift_values = values(tags, "drift/value")
    if drift == "none":
        assert set(drift_values) == {1.0}
    else:
        assert len(set(drift_values)) > 1 and all(0.2 - 1e-6 <= v <= 1.8 + 1e-6 for v in drift_values)
    if "_sc" in script:  # slow variables separate from u_1 once learning starts
        assert values(tags, f"consolidation/u{K}_distance")[-1] > 0


@pytest.mark.slow
# the SC sibling (the fused chain step): td3.py's lines run in it too (tests/test_siblings.py: an SC script is its
# base plus the chain's lines), so the base's compiled updates are checked here as well
@pytest.mark.parametrize("script", ["td3_sc"])
def test_compile_gives_the_plain_numbers(script, tmp_path):
    """--compile: the same update functions under torch.compile, its compile time reported and left out of SPS.
    A short run (150 updates), as in tests/test_compile_sf.py: over the smoke run's 750 updates the few-ulp
    differences of the compiled kernels (LayerNorm's among them) reach the env's trajectory (1e-3 apart)."""
    # PyTorch's init: under the authors' (the default) the values logged at update 100 already differ by up to
    # 6e-4 relative (2026-12-24: actor loss 0.029, Q 0.115), against 4e-5 here; the compiled functions are the same
    short = [*TINY, "--total-timesteps", "800", "--drift", "periodic", "--init", "pytorch"]  # later flags win in tyro
    runs = {mode: start_script(script, [*short, *extra], tmp_path / mode)
            for mode, extra in (("plain", []), ("compiled", ["--compile"]))}
    for process in runs.values():
        output = process.communicate(timeout=600)[0]
        assert process.returncode == 0 and "Traceback" not in output, output[-3000:]
    plain, s = (summary(run_dirs(tmp_path / mode)[0]) for mode in runs)
    assert s["status"] == "ok" and s["compile_time_s"] > 0 and plain["compile_time_s"] == 0
    assert s["losses"].keys() == plain["losses"].keys() and len(plain["losses"]) >= 5
    assert s["losses"] == pytest.approx(plain["losses"], rel=1e-4)
    assert s["n_updates"] == plain["n_updates"] == 150 and s["eval_steps"] == plain["eval_steps"]


@pytest.mark.slow
@pytest.mark.parametrize("script", SCRIPTS)
def test_banner_and_last_line(script, tmp_path_factory):
    proc, run_dir, _ = smoke_run(script, tmp_path_factory)
    first, last = proc.stderr.strip().splitlines()[0], proc.stderr.strip().splitlines()[-1]
    assert first.startswith(f"{script}: cheetah, drift {DRIFT_OF[script]} (severe), seed 3, device cpu, hidden 32, "
                            "batch 32")
    assert str(run_dir) in first
    assert last.startswith("done: final eval return") and last.endswith(str(run_dir / "summary.json"))


@pytest.mark.slow
@pytest.mark.parametrize("script,saved", [("td3_sc", ("actor", "qf")), ("sf_sc", ("actor", "sf", "w"))])
def test_save_model_holds_the_live_parameters_only(script, saved, tmp_path_factory):
    _, run_dir, _ = smoke_run(script, tmp_path_factory)
    path = run_dir / f"{script}.pt"
    model = torch.load(path, weights_only=True)
    assert set(model) == set(saved)  # no chain
    numel = sum(t.numel() for part in model.values() for t in (part.values() if isinstance(part, dict) else [part]))
    assert path.stat().st_size < 4 * numel + 50_000  # fp32 live params plus the zip's bookkeeping


@pytest.mark.slow
def test_same_seed_same_numbers(tmp_path_factory):
    """td3.py twice with one seed (under OU drift, whose noise is seeded too). td3_sc.py and sf.py repeat their
    first 1000 steps in test_killed_run_resumes_to_the_same_numbers and test_ctrl_c_checkpoints_..._and_resumes."""
    _, _, first = smoke_run("td3", tmp_path_factory)
    proc, dirs = run_script("td3", [*TINY, "--drift", DRIFT_OF["td3"], "--save-model"],
                            tmp_path_factory.mktemp("td3_again"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    second = summary(dirs[0])
    for key in SAME_RUN_KEYS:
        assert first[key] == second[key], key


# --- resume, interruption --------------------------------------------------------------------------------------
# a checkpoint at step 1000 (an episode end), 1000 steps after it
LONG = [*TINY, "--total-timesteps", "2000", "--checkpoint-frequency", "1000", "--drift", "periodic"]


def start_and_wait_for_checkpoint(script, runs_dir):
    """Start a LONG run; return (process, run folder) once its first checkpoint is on disk."""
    process = start_script(script, LONG, runs_dir)
    deadline = time.time() + 120
    while not run_dirs(runs_dir):
        assert process.poll() is None and time.time() < deadline, "the run ended before making its folder"
        time.sleep(0.02)
    (run_dir,) = run_dirs(runs_dir)
    wait_for(run_dir / "checkpoint.pt", process)
    return process, run_dir


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """td3_sc.py and sf.py run through once, with checkpoints on: the reference of the resume tests."""
    out = {}
    for script in ("td3_sc", "sf"):
        proc, dirs = run_script(script, LONG, tmp_path_factory.mktemp(f"{script}_whole"))
        assert proc.returncode == 0, proc.stderr[-3000:]
        out[script] = dirs[0]
    return out


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_numbers(uninterrupted, tmp_path):
    """td3_sc.py killed (SIGKILL) after a checkpoint, resumed: the same eval returns, losses, chain distances and
    TensorBoard curves as the run that was never interrupted."""
    process, run_dir = start_and_wait_for_checkpoint("td3_sc", tmp_path / "runs")
    process.kill()
    process.wait()
    assert summary_status(run_dir) is None  # no summary: killed, not stopped
    proc, _ = run_script("td3_sc", ["--resume", run_dir], tmp_path / "runs")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert_same_run(run_dir, uninterrupted["td3_sc"])
    assert any(k.startswith("consolidation/") for k in summary(run_dir)["losses"])


def summary_status(run_dir):
    return summary(run_dir)["status"] if (run_dir / "summary.json").exists() else None


@pytest.mark.slow
def test_ctrl_c_checkpoints_says_how_to_resume_and_resumes(uninterrupted, tmp_path, monkeypatch, capfd):
    """A real SIGINT mid-episode: the run stops at the end of that env step with a checkpoint of it (the running
    episode included), and the resumed run continues that episode to the uninterrupted run's numbers and curves."""
    process, run_dir = start_and_wait_for_checkpoint("sf", tmp_path / "runs")  # then stop it mid-run
    time.sleep(0.5)  # past the checkpoint's step (an episode end), into the next episode
    process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=120)
    assert process.returncode == 130, output[-3000:]
    assert "Traceback" not in output
    assert "stopping at the end of this step" in output
    s = summary(run_dir)
    step = s["global_step"]
    assert s["status"] == "interrupted" and 1000 < step < 2000, step  # mid-episode
    assert f"interrupted at step {step}; the checkpoint holds step {step}; " \
           f"resume with: python algorithms/sf.py --resume {run_dir}" in output
    loop = torch.load(run_dir / "checkpoint.pt", weights_only=False)["loop"]
    assert loop["global_step"] == step and loop["episode_length"] == step % 1000  # 1000-step episodes
    proc, _ = run_script("sf", ["--resume", run_dir], tmp_path / "runs")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert_same_run(run_dir, uninterrupted["sf"])
    with pytest.raises(SystemExit) as stopped:  # finished: nothing to resume (the refusal in this process)
        Script("sf", monkeypatch).run(["--resume", run_dir])
    assert stopped.value.code == 2 and "already finished" in capfd.readouterr().err


# --- bad input and failures ------------------------------------------------------------------------------------
BAD_INPUT = [
    ("sf_sc", ["--env-id", "cheetahh"], "error: unknown env id 'cheetahh'; valid: cheetah, walker, quadruped, "
                                        "humanoid, or any dm_control domain-task"),  # not four rooms: refused
    ("td3", ["--total-timesteps=-5"], "error: --total-timesteps must be > 0, got -5"),
    ("sf", ["--batch-size", "64", "--buffer-size", "32"], "error: --batch-size (64) must be <= --buffer-size (32)"),
    ("td3_sc", ["--num-consolidation-variables", "1"], "error: --num-consolidation-variables must be >= 2, got 1"),
    ("td3_sc", ["--consolidation-clip", "-1"], "error: --consolidation-clip must be >= 0 (0: off), got -1.0"),
    ("sf", ["--w-train-frequency", "3"], "error: --w-train-frequency (3) must be a multiple of --train-frequency"),
    ("td3", ["--resume", "no/such/run"], "error: --resume no/such/run: no such folder"),
    ("td3", ["--resume", "no/such/run", "--env-id", "cheetah"], "error: --resume continues a run with its own "
                                                                 "arguments; it takes no --env-id"),
    ("td3", ["--drift", "sideways"], "error: invalid choice 'sideways' for argument '--drift'"),  # tyro's choices
    ("td3_cbp", ["--batch-size", "abc"], "error: --batch-size: invalid literal for int() with base 10: 'abc'"),
    ("td3_plast", ["--no-such-flag"], "error: unrecognized options: --no-such-flag (see --help)"),  # one line
    ("sf_ewc", ["--env-id", "fourrooms"], "error: this script is for the DeepMind Control bodies; four rooms"),
    ("ppo", ["--total-timesteps", "1e6", "--learning-rate", "0"], "error: --learning-rate must be > 0"),  # 1e6: ok
    pytest.param("td3_sc", ["--cudagraphs"], "error: --cudagraphs needs a CUDA device (and --cuda)",
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")),
    pytest.param("sf", ["--cudagraphs"], "error: --cudagraphs needs a CUDA device (and --cuda)",
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")),
]


def check_refusal(script, stderr, message, dirs):
    (line,) = stderr.strip().splitlines()
    assert line.startswith(message), line
    assert dirs == []  # refused before any work
    if script == "sf_sc":
        assert "did you mean 'cheetah'" in stderr and "walker-walk," not in stderr  # not 60 ids


def bad_argv(args):
    return args if "--resume" in args else ["--env-id", "cheetah", *args]  # --resume takes no other flag


@pytest.mark.parametrize("script,args,message", BAD_INPUT)
def test_bad_input_one_line_exit_2_no_run_folder(script, args, message, tmp_path, monkeypatch, capfd):
    """The script's main block in this process (runpy, as `python algorithms/X.py`): exit status 2 and one line on
    stderr, before any work. Two of them as real processes below."""
    with pytest.raises(SystemExit) as stopped:
        Script(script, monkeypatch).run([*bad_argv(args), "--runs-dir", tmp_path / "runs"])
    assert stopped.value.code == 2
    out, err = capfd.readouterr()
    assert out == ""
    check_refusal(script, err, message, run_dirs(tmp_path / "runs"))


@pytest.mark.slow
@pytest.mark.parametrize("script,args,message", [case for case in BAD_INPUT if not hasattr(case, "marks") and
                                                  case[1] in (["--total-timesteps=-5"], ["--no-such-flag"])])
def test_bad_input_one_line_exit_2_no_run_folder_as_a_process(script, args, message, tmp_path):
    """As a user runs it: the process's exit status, and nothing else on its stderr (no import noise)."""
    proc, dirs = run_script(script, bad_argv(args), tmp_path / "runs", timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    check_refusal(script, proc.stderr, message, dirs)


@pytest.mark.slow
def test_track_needs_wandb_or_runs_offline(tmp_path, monkeypatch, capfd):
    try:
        import wandb  # noqa: F401
    except ImportError:
        with pytest.raises(SystemExit) as stopped:  # in this process, as test_bad_input_one_line_exit_2_...
            Script("td3", monkeypatch).run([*TINY, "--track", "--runs-dir", tmp_path / "runs"])
        assert stopped.value.code == 2
        assert "error: --track needs Weights and Biases: pip install wandb" in capfd.readouterr().err
        assert run_dirs(tmp_path / "runs") == []
        pytest.skip("wandb is not installed: only the refusal is checked")
    import os
    os.environ["WANDB_MODE"] = "offline"
    proc, dirs = run_script("td3", [*TINY, "--track", "--total-timesteps", "1000"], tmp_path / "runs")
    assert proc.returncode == 0, proc.stderr[-3000:]


@pytest.mark.slow
@pytest.mark.parametrize("script", ["td3", "sf"])
def test_failed_run_still_writes_summary(script, tmp_path):
    """An absurd learning rate makes the losses non-finite: the run stops, exits non-zero, and says why."""
    args = [*TINY, "--total-timesteps", "800", "--drift", "periodic", "--learning-rate", "1e30"]  # checked at
    proc, dirs = run_script(script, args, tmp_path / "runs")  # update 100 (step 700), when the losses are logged
    assert proc.returncode not in (0, 2)
    s = summary(dirs[0])
    assert s["status"] == "failed" and "non-finite" in s["error"]
    assert SUMMARY_KEYS <= set(s) and s["global_step"] < 800


@pytest.mark.slow
def test_script_runs_when_copied_next_to_the_shared_modules(tmp_path):
    """The design promise: copy one script with envs.py and consolidation.py anywhere and run it there; a
    missing one is named in one line."""
    shutil.copy(ROOT / "algorithms" / "sf_sc.py", tmp_path)
    for missing, them in (("envs.py, consolidation.py", "them"), ("consolidation.py", "it")):  # all at once
        proc, dirs = run_script("sf_sc", ["--help"], tmp_path / "runs", cwd=tmp_path)
        assert proc.returncode == 2 and dirs == [] and proc.stderr.strip().splitlines() == [
            f"error: sf_sc.py needs {missing} beside it: copy {them} from the repository"], proc.stderr
        shutil.copy(ROOT / missing.split(",")[0], tmp_path)
    for path in (ROOT / "algorithms" / "sf_sc.py", ROOT / "envs.py", ROOT / "consolidation.py"):
        shutil.copy(path, tmp_path)
    args = [*TINY, "--total-timesteps", "600", "--eval-frequency", "600"]  # later flags win in tyro
    proc, (run_dir,) = run_script("sf_sc", args, tmp_path / "runs", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert summary(run_dir)["status"] == "ok"


@pytest.mark.slow
def test_paper_sizes_on_a_cpu_warn_with_a_rough_duration(tmp_path, monkeypatch, capfd):
    """The warning comes before the first env step: the script's set-up in this process, stopped there."""
    args = ["--env-id", "humanoid", "--total-timesteps", "60", "--learning-starts", "50", "--eval-frequency", "60",
            "--eval-episodes", "1", "--no-progress", "--runs-dir", tmp_path]  # hidden 1024, batch 1024: the paper's
    until_the_loop("sf_sc", args, monkeypatch)
    err = capfd.readouterr().err
    (warning,) = [line for line in err.splitlines() if line.startswith("warning:")]
    assert warning.startswith("warning: paper-scale networks on the CPU: roughly 0:00:")
    assert "hidden 1024, batch 1024, K 9" in err.splitlines()[0]
