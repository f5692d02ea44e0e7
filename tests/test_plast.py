"""Tests of plasticity injection of the last layer, P-last: algorithms/td3_plast.py, dqn_plast.py
(docs/plasticity_injection.md).

In-process, on tiny networks: at the injection every output is unchanged (Q of every action, the actor's action,
the target networks and the TD targets, the epsilon-greedy action); afterwards theta and theta2' stay bit-identical
through hand-driven updates while theta1' and the trunk learn, theta1' taking plain Adam steps from a fresh state of
its own; the trunk's gradient comes through theta1' alone; an injected network's state loads into a freshly injected
one. The `slow` tests run both scripts as a user runs them, with the injection in the middle of the run. A resume
from a checkpoint taken after the injection: tests/test_roundtrip.py (both scripts, in-process).
"""
import copy
import inspect
import math
import random

import pytest
import torch
import torch.nn as nn
from test_continuous import BASE_TAGS, TINY, assert_changed, assert_same, batch
from test_continuous import params, td3_nets
from test_continuous import SUMMARY_KEYS as TD3_SUMMARY_KEYS
from test_fourrooms_agents import ACTIONS, B, expected_tags, flags, perturbed, side_by_side, tiny_batch, tiny_q
from test_fourrooms_agents import SUMMARY_KEYS as DQN_SUMMARY_KEYS
from util import load_script, scalars, summary


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def td3():
    return load_script("td3_plast")


@pytest.fixture(scope="module")
def dqn():
    return load_script("dqn_plast")


def heads_of(*nets):
    return [m for net in nets for m in net.modules() if type(m).__name__ == "InjectedHead"]


def frozen(heads):
    """theta and theta2' of each head (copies)."""
    return params(*[head.theta for head in heads], *[head.theta2 for head in heads])


def theta1(heads):
    return params(*[head.theta1 for head in heads])


def ids(tensors):
    return [id(t) for t in tensors]


# ---------------------------------------------------------------------------------------------------------------
# The injected head
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("init", ["orthogonal", "pytorch"])
def test_injected_head_is_the_old_layer_plus_a_fresh_zero_correction(td3, init):
    torch.manual_seed(0)
    old = nn.Linear(4, 3)
    head = td3.InjectedHead(old, init)
    x = torch.randn(5, 4)
    assert head.theta is old and not any(p.requires_grad for p in (*head.theta.parameters(), *head.theta2.parameters()))
    assert all(p.requires_grad for p in head.theta1.parameters())
    assert_same(params(head.theta1), params(head.theta2))  # theta1' = theta2' ...
    assert head.theta1.weight.data_ptr() != head.theta2.weight.data_ptr()  # ... as two copies
    assert not torch.equal(head.theta1.weight, old.weight)  # a fresh draw, not the old layer
    if init == "pytorch":
        bound = 1 / math.sqrt(4)  # nn.Linear's default init: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
        assert head.theta1.weight.abs().max() <= bound and head.theta1.bias.abs().max() <= bound
    else:  # the authors': orthogonal rows (3 <= 4), bias 0
        w = head.theta1.weight.detach()
        torch.testing.assert_close(w @ w.T, torch.eye(3), rtol=0, atol=1e-6)
        assert not head.theta1.bias.any()
    torch.testing.assert_close(head(x), old(x), rtol=0, atol=0)


def test_the_trunk_gradient_comes_through_theta1_alone(dqn):
    """sg(h_theta(x)) and sg(h_theta2'(x)): the features x get d/dx h_theta1'(x) only, theta and theta2' nothing."""
    torch.manual_seed(0)
    head = dqn.InjectedHead(nn.Linear(4, 3), "pytorch")
    with torch.no_grad():
        head.theta1.weight.add_(1.0)  # theta1' != theta2', as after some learning
    x = torch.randn(5, 4, requires_grad=True)
    (head(x) * torch.arange(3.0)).sum().backward()
    torch.testing.assert_close(x.grad, (torch.arange(3.0) @ head.theta1.weight).expand(5, 4))
    torch.testing.assert_close(head.theta1.weight.grad, torch.arange(3.0)[:, None] * x.sum(0).detach())
    assert head.theta.weight.grad is None and head.theta2.weight.grad is None


def test_the_injection_code_is_the_same_in_both_scripts(td3, dqn):
    for name in ("InjectedHead", "inject"):
        assert inspect.getsource(getattr(td3, name)) == inspect.getsource(getattr(dqn, name))


# ---------------------------------------------------------------------------------------------------------------
# TD3 + P-last, by hand
# ---------------------------------------------------------------------------------------------------------------
def td3_setup(module, lr=1e-2):
    actor, qf, qf_target = td3_nets(module)
    for p in qf_target.parameters():
        p.data.add_(0.05 * torch.randn_like(p))  # a target that lags the online critic, as in a run
    q_optimizer = torch.optim.Adam(qf.parameters(), lr=lr)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=lr)
    nets = dict(actor=actor, qf=qf, qf_target=qf_target)
    networks = [(head, target, q_optimizer) for head, target in zip(qf.heads, qf_target.heads)]  # as the script
    networks += [(actor.policy, copy.deepcopy(actor.policy), actor_optimizer)]  # no target actor: a spare copy
    return nets, networks, q_optimizer, actor_optimizer


def td3_outputs(module, nets, data):
    with torch.no_grad():
        torch.manual_seed(7)  # the same target-action noise
        y = module.td_target(data, nets["actor"], nets["qf_target"], 0.2, 0.3)
        return [*nets["qf"](data["obs"], data["actions"]), nets["actor"](data["obs"]),
                *nets["qf_target"](data["next_obs"], data["actions"]), y]


def td3_update(module, nets, q_optimizer, actor_optimizer, data, tau=0.5):
    """One critic update, one actor update and the soft target update, as the main loop does them."""
    y = module.td_target(data, nets["actor"], nets["qf_target"], 0.2, 0.3)
    module.update_critics(data, y, nets["qf"], q_optimizer)
    module.update_actor(data, nets["actor"], nets["qf"], 0.2, 0.3, actor_optimizer)
    module.soft_update(nets["qf"], nets["qf_target"], tau)


def test_td3_injection_leaves_q_the_action_and_the_targets_unchanged(td3):
    nets, networks, q_optimizer, actor_optimizer = td3_setup(td3)
    data = batch()
    td3_update(td3, nets, q_optimizer, actor_optimizer, data)  # not at the init: trained heads
    before = td3_outputs(td3, nets, data)
    heads = td3.inject(networks, "pytorch")
    assert len(heads) == 3 and len(heads_of(*nets.values())) == 5  # the actor, both Q heads and the target's
    assert_same(td3_outputs(td3, nets, data), before)  # bit for bit
    for (net, target, _), head in zip(networks, heads):  # the target's theta1' = theta2' is the online one's
        (target_head,) = heads_of(target)
        assert_same(params(target_head.theta1, target_head.theta2), params(head.theta1, head.theta1))
        assert target_head.theta1 is not head.theta1


def test_td3_inject_actor_off_injects_the_critics_only(td3):
    nets, networks, *_ = td3_setup(td3)
    td3.inject(networks[:2], "pytorch")  # what the default (no --inject-actor) builds
    assert not heads_of(nets["actor"]) and len(heads_of(*nets.values())) == 4


def test_td3_after_injection_theta_and_theta2_stay_bit_identical_while_theta1_learns(td3):
    nets, networks, q_optimizer, actor_optimizer = td3_setup(td3)
    heads = td3.inject(networks, "pytorch")
    targets = heads_of(nets["qf_target"])
    kept, learning = frozen(heads), theta1(heads)
    trunks = params(nets["actor"].trunk, nets["actor"].policy[0], nets["qf"].trunk, *[h[0] for h in nets["qf"].heads])
    target_theta2 = params(*[head.theta2 for head in targets])
    for seed in range(3):
        td3_update(td3, nets, q_optimizer, actor_optimizer, batch(seed=seed))
    assert_same(frozen(heads), kept)
    assert_same(params(*[head.theta2 for head in targets]), target_theta2)  # soft updates toward an equal copy
    after = theta1(heads)
    for i in range(0, len(after), 2):  # every head's theta1' weight learns
        assert not torch.equal(after[i], learning[i])
    assert all(not torch.equal(a, b) for a, b in zip(params(nets["actor"].trunk, nets["actor"].policy[0],
                                                            nets["qf"].trunk, *[h[0] for h in nets["qf"].heads]),
                                                     trunks))  # and every layer below the heads
    # the target heads follow the usual soft updates: theta1' toward the online theta1', theta toward the frozen theta
    assert_changed(theta1(targets), learning)


def test_the_optimizer_steps_theta1_from_a_fresh_adam_state_and_keeps_the_trunk_state(td3):
    """theta1' is a param group of its own: its first step is Adam's first, -lr g / (|g| + eps) (bias-corrected),
    while the trunk's Adam state (step count, moments) carries on from before the injection."""
    nets, networks, q_optimizer, actor_optimizer = td3_setup(td3, lr=1e-2)
    td3_update(td3, nets, q_optimizer, actor_optimizer, batch(seed=5))
    trunk = nets["qf"].trunk[0].weight
    trunk_moment = q_optimizer.state[trunk]["exp_avg"].clone()
    groups = len(q_optimizer.param_groups)
    head1, head2, actor_head = td3.inject(networks, "pytorch")
    assert len(q_optimizer.param_groups) == groups + 2 and len(actor_optimizer.param_groups) == 2
    assert ids(q_optimizer.param_groups[-2]["params"]) == ids(head1.theta1.parameters())
    assert ids(q_optimizer.param_groups[-1]["params"]) == ids(head2.theta1.parameters())
    assert ids(actor_optimizer.param_groups[-1]["params"]) == ids(actor_head.theta1.parameters())
    assert q_optimizer.param_groups[-1]["lr"] == 1e-2

    data, y = batch(seed=6), torch.randn(6)
    reference = copy.deepcopy(nets["qf"])
    loss = sum(((q - y) ** 2).mean() for q in reference(data["obs"], data["actions"]))  # mse(Q1) + mse(Q2)
    reference_head = heads_of(reference)[0]  # Q_1's
    g = torch.autograd.grad(loss, reference_head.theta1.weight)[0]
    start = head1.theta1.weight.detach().clone()
    td3.update_critics(data, y, nets["qf"], q_optimizer)
    torch.testing.assert_close(head1.theta1.weight.detach(), start - 1e-2 * g / (g.abs() + 1e-8))
    assert q_optimizer.state[head1.theta1.weight]["step"] == 1 and q_optimizer.state[trunk]["step"] == 2
    assert not torch.equal(q_optimizer.state[trunk]["exp_avg"], trunk_moment)  # carried on, not restarted
    assert head1.theta.weight not in q_optimizer.state or q_optimizer.state[head1.theta.weight]["step"] == 1


def test_an_injected_state_loads_into_a_freshly_injected_network(td3):
    """What --resume does with a checkpoint taken after the injection: build the injected structure, then load."""
    nets, networks, q_optimizer, actor_optimizer = td3_setup(td3)
    td3.inject(networks, "pytorch")
    td3_update(td3, nets, q_optimizer, actor_optimizer, batch(seed=1))
    saved = {name: copy.deepcopy(net.state_dict()) for name, net in nets.items()}
    saved_optimizers = copy.deepcopy((q_optimizer.state_dict(), actor_optimizer.state_dict()))
    torch.manual_seed(123)
    other, other_networks, other_q, other_actor = td3_setup(td3)
    with pytest.raises(RuntimeError, match="theta1"):  # the base structure cannot hold an injected state
        copy.deepcopy(other["qf"]).load_state_dict(saved["qf"])
    td3.inject(other_networks, "pytorch")
    for name, net in other.items():
        net.load_state_dict(saved[name])
    other_q.load_state_dict(saved_optimizers[0])
    other_actor.load_state_dict(saved_optimizers[1])
    for model, optimizers in ((nets, (q_optimizer, actor_optimizer)), (other, (other_q, other_actor))):
        torch.manual_seed(9)  # the same target-action and actor-sample noise
        td3_update(td3, model, *optimizers, batch(seed=2))
    for name in nets:
        assert_same(params(other[name]), params(nets[name]))


# ---------------------------------------------------------------------------------------------------------------
# DQN + P-last, by hand
# ---------------------------------------------------------------------------------------------------------------
def epsilon_greedy(q_network, observations, epsilon, seed):
    """The scripts' acting rule, draw for draw: a random action with probability epsilon, else argmax_a Q."""
    rng = random.Random(seed)
    with torch.no_grad():
        greedy = q_network(observations).argmax(1).tolist()
    return [rng.randrange(ACTIONS) if rng.random() < epsilon else a for a in greedy]


def dqn_setup(module, lr=1e-2):
    q = tiny_q(module)
    target = perturbed(q, 1)
    return q, target, torch.optim.Adam(q.parameters(), lr=lr)


def test_dqn_injection_leaves_every_q_value_the_greedy_action_and_the_target_unchanged(dqn):
    q, target, optimizer = dqn_setup(dqn)
    data = tiny_batch(dqn, 2)
    dqn.update_q(data, dqn.td_target(data, q, target), q, optimizer)  # trained, not at the init
    with torch.no_grad():
        before = [q(data.observations), target(data.observations), dqn.td_target(data, q, target)]
    acting = epsilon_greedy(q, data.observations, 0.3, seed=4)
    assert len(set(acting)) > 1
    (head,) = dqn.inject([(q, target, optimizer)], "pytorch")
    (target_head,) = heads_of(target)
    assert heads_of(q) == [head] and q.head[-1] is head and target.head[-1] is target_head
    assert_same(params(target_head.theta1, target_head.theta2), params(head.theta1, head.theta1))
    with torch.no_grad():
        after = [q(data.observations), target(data.observations), dqn.td_target(data, q, target)]
    assert after[0].shape == (B, ACTIONS)
    assert_same(after, before)  # Q of every action, the target network's, the double-Q target: bit for bit
    assert epsilon_greedy(q, data.observations, 0.3, seed=4) == acting
    assert epsilon_greedy(q, data.observations, 0.0, seed=4) == before[0].argmax(1).tolist()


def test_dqn_after_injection_theta_and_theta2_stay_bit_identical_while_theta1_learns(dqn):
    q, target, optimizer = dqn_setup(dqn)
    heads = dqn.inject([(q, target, optimizer)], "pytorch")
    assert ids(optimizer.param_groups[-1]["params"]) == ids(heads[0].theta1.parameters())
    kept, learning, encoder = frozen(heads), theta1(heads), params(q.encoder)
    for step in range(4):
        data = tiny_batch(dqn, 10 + step)
        dqn.update_q(data, dqn.td_target(data, q, target), q, optimizer)
        if step == 1:  # the hard target copy of the main loop: the target's injected head follows
            target.load_state_dict(q.state_dict())
    assert_same(frozen(heads), kept)
    after = theta1(heads)
    assert not torch.equal(after[0], learning[0]) and not torch.equal(after[1], learning[1])
    assert_changed(params(q.encoder), encoder)
    (target_head,) = heads_of(target)
    assert_same(params(target_head.theta, target_head.theta2), kept)  # the copy at step 1: theta, theta2' unchanged


# ---------------------------------------------------------------------------------------------------------------
# The scripts, run as a user runs them: the injection in the middle of the run
# ---------------------------------------------------------------------------------------------------------------
# 350 updates (learning after 500), the losses logged at steps 700, 900, 1100: the injection between the first two
TD3_RUN = [*TINY, "--total-timesteps", "1200", "--drift", "nonperiodic", "--injection-fraction", "0.6"]
TD3_INJECTION = 720  # 0.6 * 1200
DQN_RUN = flags(train_frequency=1) + ["--drift", "ou"]  # 350 updates: losses logged at steps 150, 250, 350
DQN_INJECTION = 200  # 10M of 20M at paper scale: the end of the first segment


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """td3_plast.py and dqn_plast.py once each, side by side, under two different drift kinds."""
    root = tmp_path_factory.mktemp("plast")
    done = side_by_side({root / "td3": ("td3_plast", TD3_RUN), root / "dqn": ("dqn_plast", DQN_RUN)})
    return {name: done[root / name] for name in ("td3", "dqn")}


def check_injection_curve(tags, injection_step, output, result):
    curve = tags["plast/injected"]
    assert [v for s, v in curve if s <= injection_step] and {v for s, v in curve if s <= injection_step} == {0.0}
    assert [v for s, v in curve if s > injection_step] and {v for s, v in curve if s > injection_step} == {1.0}
    assert f"plasticity injection at the end of step {injection_step}" in output
    assert result["losses"]["plast/injected"] == 1.0


@pytest.mark.slow
def test_td3_plast_tiny_run(smoke):
    status, output, run = smoke["td3"]
    assert status == 0, output[-3000:]
    assert "Traceback" not in output
    result = summary(run)
    assert TD3_SUMMARY_KEYS <= set(result) and result["status"] == "ok" and result["global_step"] == 1200
    for key in ("final_eval_return", "auc", "sps", "wall_time_s"):
        assert math.isfinite(result[key]), key
    assert all(map(math.isfinite, result["eval_returns"] + list(result["losses"].values())))
    tags = scalars(run)
    assert BASE_TAGS | {"plast/injected"} <= set(tags), BASE_TAGS - set(tags)
    assert all(math.isfinite(v) for values in tags.values() for _, v in values)
    assert set(result["losses"]) == {tag for tag in tags if tag.startswith(("losses/", "plast/"))}
    check_injection_curve(tags, TD3_INJECTION, output, result)


@pytest.mark.slow
def test_dqn_plast_tiny_run(smoke):
    status, output, run = smoke["dqn"]
    assert status == 0, output[-3000:]
    assert "Traceback" not in output and "nan" not in output
    result = summary(run)
    assert DQN_SUMMARY_KEYS <= set(result) and result["status"] == "ok" and result["global_step"] == 400
    assert result["eval_steps"] == [200, 400] and result["eval_tasks"] == [1, 2]
    for key in ("final_eval_return", "auc", "sps", "wall_time_s"):
        assert math.isfinite(result[key]), key
    assert all(map(math.isfinite, result["eval_returns"] + result["eval_lengths"] + list(result["losses"].values())))
    tags = scalars(run)
    missing = (expected_tags("dqn") | {"plast/injected"}) - set(tags)
    assert not missing, missing
    assert all(math.isfinite(v) for values in tags.values() for _, v in values)
    assert set(result["losses"]) == {tag for tag in tags if tag.startswith(("losses/", "plast/"))}
    check_injection_curve(tags, DQN_INJECTION, output, result)
