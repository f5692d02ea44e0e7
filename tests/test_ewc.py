"""Tests of online EWC (docs/ewc.md): algorithms/td3_ewc.py, sf_ewc.py, dqn_ewc.py, dqn_sf_ewc.py.

The EWC class (the same code in the four scripts) and each script's update function are checked in-process
against hand computations: the penalty and its gradient, the Fisher's interval and decay, which parameters are
penalised, and the whole update (TD loss + penalty, one Adam step, the Fisher taken at the step's parameters)
on cloned networks. The `slow` tests run the scripts as a user runs them, at tiny sizes, side by side: each
under another drift kind, and one same-seed rerun. A resume from a checkpoint taken after a Fisher update:
tests/test_roundtrip.py (the four scripts, in-process).
"""
import inspect
import math

import pytest
import torch
import torch.nn.functional as F
from test_continuous import BASE_TAGS, SF_TAGS, TINY, batch, sf_nets, td3_nets
from test_continuous import SUMMARY_KEYS as BODIES_KEYS
from test_fourrooms_agents import B, expected_tags, flags, side_by_side, tiny_batch, tiny_q, tiny_sf
from test_fourrooms_agents import SUMMARY_KEYS as FOURROOMS_KEYS
from util import assert_same_run, load_script, scalars, summary

SCRIPTS = ("td3_ewc", "sf_ewc", "dqn_ewc", "dqn_sf_ewc")
EWC_TAGS = {"ewc/penalty", "ewc/fisher_mean"}


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def modules():
    return {name: load_script(name) for name in SCRIPTS}


def flat(tensors):
    return torch.cat([t.detach().reshape(-1) for t in tensors])


# ---------------------------------------------------------------------------------------------------------------
# The EWC class, by hand
# ---------------------------------------------------------------------------------------------------------------
def test_the_ewc_class_is_the_same_code_in_all_four_scripts(modules):
    sources = {name: inspect.getsource(module.EWC) for name, module in modules.items()}
    assert len(set(sources.values())) == 1, [name for name in SCRIPTS if sources[name] != sources["td3_ewc"]]


def test_penalty_is_zero_at_the_anchor_and_its_gradient_is_lambda_f_delta(modules):
    """Two parameters (3 numbers), lambda 2, g = (0.5, -1, 2): F = g^2 = (0.25, 1, 4); moved by delta = (0.5, 0, -1)
    from the anchor: penalty = (2 / 2) (0.25 * 0.25 + 0 + 4 * 1) = 4.0625, gradient 2 F delta = (0.25, 0, -8)."""
    a, b = torch.nn.Parameter(torch.tensor([1.0, 2.0])), torch.nn.Parameter(torch.tensor([[3.0]]))
    ewc = modules["td3_ewc"].EWC([a, b], lam=2.0, interval=10, decay=0.99)
    with torch.no_grad():
        a.add_(1.0)
    assert ewc.penalty().item() == 0.0  # before the first Fisher update: F = 0, whatever theta - theta*
    with torch.no_grad():
        a.sub_(1.0)
    ewc.update_fisher([torch.tensor([0.5, -1.0]), torch.tensor([[2.0]])])
    torch.testing.assert_close(ewc.fisher, torch.tensor([0.25, 1.0, 4.0]), rtol=0, atol=0)
    penalty = ewc.penalty()
    assert penalty.item() == 0.0  # at the anchor
    penalty.backward()
    assert a.grad.abs().sum() == 0 and b.grad.abs().sum() == 0
    a.grad = b.grad = None
    with torch.no_grad():
        a.add_(torch.tensor([0.5, 0.0]))
        b.sub_(1.0)
    penalty = ewc.penalty()
    assert penalty.item() == pytest.approx(4.0625)
    penalty.backward()
    torch.testing.assert_close(a.grad, torch.tensor([0.25, 0.0]))
    torch.testing.assert_close(b.grad, torch.tensor([[-8.0]]))
    a.grad, b.grad = torch.tensor([1.0, 1.0]), torch.tensor([[1.0]])  # the scripts' path: added to the TD gradient
    ewc.add_penalty_grad()
    torch.testing.assert_close(a.grad, torch.tensor([1.25, 1.0]))
    torch.testing.assert_close(b.grad, torch.tensor([[-7.0]]))


def test_fisher_is_taken_exactly_every_interval_steps_and_decays_by_gamma(modules):
    """interval 3: steps 3, 6, 9 only. decay 0.5 over g = 1, 2, 4 (one parameter): F = 1, 0.5 + 4 = 4.5,
    2.25 + 16 = 18.25; the anchor is theta at each update."""
    ewc = modules["dqn_ewc"].EWC([torch.nn.Parameter(torch.zeros(1))], lam=1.0, interval=3, decay=0.5)
    assert [step for step in range(1, 11) if ewc.due(step)] == [3, 6, 9]
    p = ewc.params[0]
    for g, theta, expected in ((1.0, 0.1, 1.0), (2.0, 0.2, 4.5), (4.0, 0.3, 18.25)):
        with torch.no_grad():
            p.fill_(theta)
        ewc.update_fisher([torch.tensor([g])])
        assert ewc.fisher.item() == pytest.approx(expected)
        assert ewc.anchor.item() == pytest.approx(theta)
    assert ewc.anchor.data_ptr() != p.data_ptr()  # a copy: the anchor stays when theta moves


def test_state_dict_round_trip(modules):
    module = modules["sf_ewc"]
    p = torch.nn.Parameter(torch.tensor([1.0, -1.0]))
    ewc = module.EWC([p], lam=4.0, interval=2, decay=0.9)
    ewc.update_fisher([torch.tensor([1.0, 3.0])])
    with torch.no_grad():
        p.add_(0.5)
    other = module.EWC([p], lam=4.0, interval=2, decay=0.9)
    other.load_state_dict(ewc.state_dict())
    assert other.penalty().item() == ewc.penalty().item() == pytest.approx(2.0 * (0.25 + 9 * 0.25))
    ewc.update_fisher([torch.tensor([5.0, 5.0])])
    torch.testing.assert_close(other.fisher, torch.tensor([1.0, 9.0]))  # the loaded copy is its own
    torch.testing.assert_close(other.anchor, torch.tensor([1.0, -1.0]))


@pytest.mark.parametrize("name", ["sf_ewc"])  # td3_ewc's TD loss is that loss: F squares its own gradient
def test_the_bodies_fisher_squares_the_gradient_of_the_authors_critic_loss(name, modules):
    """Q_1 = a x, Q_2 = b x, x = (1, 2), y = 0, a = 1, b = 0.5: d/da mse(Q_1, y) = mean(2 a x^2) = mean(2, 8) = 5,
    d/db mse(Q_2, y) = mean(1, 4) = 2.5, so F = (25, 6.25) (the 0.5 (.)^2 loss would give a quarter of it)."""
    a, b = torch.nn.Parameter(torch.tensor(1.0)), torch.nn.Parameter(torch.tensor(0.5))
    x, y = torch.tensor([1.0, 2.0]), torch.zeros(2)
    ewc = modules[name].EWC([a, b], lam=1.0, interval=1, decay=0.5)
    ewc.update_fisher(modules[name].fisher_grad(a * x, b * x, y, ewc))
    torch.testing.assert_close(ewc.fisher, torch.tensor([25.0, 6.25]))
    assert a.grad is None and b.grad is None  # the Fisher's pass leaves .grad to the TD loss's backward


# ---------------------------------------------------------------------------------------------------------------
# Each script's update function, against a hand sequence on cloned networks
# ---------------------------------------------------------------------------------------------------------------
def setup(kind, module):
    """Tiny networks of one family, seeded: (the EWC params, update(opt, data, y, *extra): the script's update
    with extra = (ewc, step) for an EWC script, the hand TD loss, what EWC must leave alone, a batch maker, the hand
    loss whose gradient the Fisher squares: the authors' mse(Q_1) + mse(Q_2) (bodies), their 0.5 mse (four rooms))."""
    if kind == "td3":
        actor, qf, _ = td3_nets(module)
        critic_loss = lambda data, y: sum(F.mse_loss(q, y) for q in qf(data["obs"], data["actions"]))  # noqa: E731
        return (list(qf.parameters()),
                lambda opt, data, y, *extra: module.update_critics(data, y, qf, opt, *extra),
                critic_loss, list(actor.parameters()), lambda seed: batch(seed=seed), critic_loss)  # mse(Q1) + mse(Q2)
    if kind == "sf":
        actor, net, w, *_ = sf_nets(module)
        return (list(net.parameters()), lambda opt, data, y, *extra: module.update_sf(data, y, net, w, opt, *extra),
                lambda data, y: sum(0.5 * F.mse_loss(q, y) for q in net(data["obs"], data["actions"], w.detach())),
                [*actor.parameters(), w], lambda seed: batch(seed=seed),
                lambda data, y: sum(F.mse_loss(q, y) for q in net(data["obs"], data["actions"], w.detach())))
    if kind == "dqn":
        q = tiny_q(module)
        td = lambda data, y: 0.5 * F.mse_loss(q(data.observations)[torch.arange(B), data.actions], y)  # noqa: E731
        return (list(q.parameters()), lambda opt, data, y, *extra: module.update_q(data, y, q, opt, *extra),
                td, [], lambda seed: tiny_batch(module, seed), td)
    net, w = tiny_sf(module)
    td = lambda data, y: 0.5 * F.mse_loss(net(data.observations, w.detach())[torch.arange(B), data.actions], y)  # noqa: E731
    return (list(net.parameters()), lambda opt, data, y, *extra: module.update_sf(data, y, net, w, opt, *extra),
            td, [w], lambda seed: tiny_batch(module, seed), td)


BASE = {"td3_ewc": "td3", "sf_ewc": "sf", "dqn_ewc": "dqn", "dqn_sf_ewc": "dqn_sf"}


def targets(data, seed):
    n = len(data["obs"]) if isinstance(data, dict) else B
    return torch.randn(n, generator=torch.Generator().manual_seed(100 + seed))


LAM, INTERVAL, DECAY, LR, STEPS = 1e3, 2, 0.5, 1e-2, range(1, 5)  # Fisher updates at steps 2 and 4


def hand_sequence(params, td_loss, make_batch, fisher_loss, lam=LAM):
    """Online EWC written out per parameter: L = L_TD + sum (lam / 2) F (theta - theta*)^2, one Adam step on it;
    at steps that are multiples of the interval, F <- decay F + g^2 with g = grad fisher_loss (the authors' TD loss)
    at theta_t and theta* <- theta_t (this step's own penalty uses the F of before). Returns (F, theta*, theta) after
    every step."""
    fisher, anchor = [torch.zeros_like(p) for p in params], [p.detach().clone() for p in params]
    opt, history = torch.optim.Adam(params, lr=LR), []
    for step in STEPS:
        data = make_batch(step)
        td = td_loss(data, targets(data, step))
        penalty = sum((lam / 2 * f * (p - a) ** 2).sum() for p, f, a in zip(params, fisher, anchor))
        if step % INTERVAL == 0:
            g = torch.autograd.grad(fisher_loss(data, targets(data, step)), params)
            fisher = [DECAY * f + gi**2 for f, gi in zip(fisher, g)]
            anchor = [p.detach().clone() for p in params]
        opt.zero_grad()
        (td + penalty).backward()
        opt.step()
        history.append((flat(fisher), flat(anchor), flat(params)))
    return history


@pytest.mark.parametrize("name", SCRIPTS)
def test_the_update_is_one_adam_step_on_td_plus_penalty_with_the_fisher_of_its_own_gradient(name, modules):
    """The script's update on one set of networks, the hand sequence on another built the same way: the same
    parameters, F and anchor after every step; F changes at steps 2 and 4 only; EWC changed the result."""
    module = modules[name]
    ewc_params, update, _, untouched, make_batch, _ = setup(BASE[name], module)
    hand_params, _, hand_td, _, _, hand_fisher = setup(BASE[name], module)
    plain_params, _, plain_td, _, _, plain_fisher = setup(BASE[name], module)
    before = [t.detach().clone() for t in untouched]
    ewc, opt = module.EWC(ewc_params, LAM, INTERVAL, DECAY), torch.optim.Adam(ewc_params, lr=LR)
    history, previous = hand_sequence(hand_params, hand_td, make_batch, hand_fisher), torch.zeros_like(ewc.fisher)
    changed = []
    for step, (fisher, anchor, theta) in zip(STEPS, history):
        data = make_batch(step)
        update(opt, data, targets(data, step), ewc, step)
        torch.testing.assert_close(ewc.fisher, fisher)
        torch.testing.assert_close(ewc.anchor, anchor)
        torch.testing.assert_close(flat(ewc_params), theta)
        changed += [step] if not torch.equal(ewc.fisher, previous) else []
        previous = ewc.fisher.clone()
    assert changed == [2, 4]
    hand_sequence(plain_params, plain_td, make_batch, plain_fisher, lam=0.0)  # the same without the penalty
    assert (flat(ewc_params) - flat(plain_params)).abs().max() > 1e-4, "the penalty had no effect: the test is blind"
    for t, t0 in zip(untouched, before):  # the actor, w: no EWC step, no gradient
        assert torch.equal(t.detach(), t0) and t.grad is None


@pytest.mark.parametrize("name", SCRIPTS)
def test_before_the_first_fisher_update_the_update_is_the_base_update_bit_for_bit(name, modules):
    """F = 0 until the first Fisher update: the EWC script's update equals its base script's exactly."""
    ewc_params, update, _, _, make_batch, _ = setup(BASE[name], modules[name])
    base_params, base_update, *_ = setup(BASE[name], load_script(BASE[name]))
    ewc, opt = modules[name].EWC(ewc_params, LAM, 1000, DECAY), torch.optim.Adam(ewc_params, lr=LR)
    base_opt = torch.optim.Adam(base_params, lr=LR)
    for step in range(1, 4):
        data = make_batch(step)
        update(opt, data, targets(data, step), ewc, step)
        base_update(base_opt, data, targets(data, step))
    for a, b in zip(ewc_params, base_params):
        assert torch.equal(a.detach(), b.detach())


def test_each_script_builds_its_ewc_on_the_named_networks_only(modules):
    """The critic, trunk and both heads (TD3), the SF side (SF; not the actor, not w), the whole Q network (DQN),
    the whole SF network (four-rooms SF; not w): the one line that builds the EWC object."""
    expected = {"td3_ewc": "EWC([*qf.parameters()], ",
                "sf_ewc": "EWC(list(sf.parameters()), ",
                "dqn_ewc": "EWC(list(q_network.parameters()), ",
                "dqn_sf_ewc": "EWC(list(sf_network.parameters()), "}
    for name, module in modules.items():
        built = [line.strip() for line in inspect.getsource(module).splitlines() if "= EWC(" in line]
        assert len(built) == 1 and built[0].startswith(f"ewc = {expected[name]}"), (name, built)
    torch.manual_seed(0)
    net, actor = modules["sf_ewc"].SFNetwork(3, 2, 4, 8), modules["sf_ewc"].Actor(7, 2, 8)
    assert {k.split(".")[0] for k, _ in net.named_parameters()} == {"feature_task", "heads"}
    assert not {id(p) for p in net.parameters()} & {id(p) for p in actor.parameters()}


@pytest.mark.parametrize("name", SCRIPTS)
def test_validate_refuses_bad_ewc_flags(name, modules):
    module = modules[name]
    tiny = dict(total_timesteps=400, learning_starts=50, train_frequency=2, ewc_interval=100)
    if name.startswith("dqn"):
        tiny.update(steps_per_task=200, batch_size=8, buffer_size=1000, obs_size=16)
    if name == "sf_ewc":
        tiny.update(w_learning_rate=1e-3)
    module.validate(module.Args(**tiny))
    for changes, message in ((dict(ewc_interval=101), "multiple of --train-frequency"),
                             (dict(ewc_decay=1.5), "--ewc-decay"), (dict(ewc_lambda=0.0), "--ewc-lambda"),
                             (dict(ewc_interval=0), "--ewc-interval")):
        with pytest.raises(ValueError, match=message):
            module.validate(module.Args(**{**tiny, **changes}))


# ---------------------------------------------------------------------------------------------------------------
# The scripts, run as a user runs them (tiny sizes, side by side)
# ---------------------------------------------------------------------------------------------------------------
DRIFT_OF = {"td3_ewc": "periodic", "sf_ewc": "nonperiodic", "dqn_ewc": "ou", "dqn_sf_ewc": "none"}
# 350 updates (learning after 500), the losses logged at steps 700, 900, 1100: F at 800 and 1200
BODIES = [*TINY, "--total-timesteps", "1200", "--ewc-interval", "400"]  # later flags win in tyro
FOURROOMS = flags(max_episode_steps=50, ewc_interval=100)  # F at 100, 200, 300, 400
FIRST_FISHER = {"td3_ewc": 800, "sf_ewc": 800, "dqn_ewc": 100, "dqn_sf_ewc": 100}


def run_flags(name):
    return [*(BODIES if name in ("td3_ewc", "sf_ewc") else FOURROOMS), "--drift", DRIFT_OF[name]]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """Each script once under its own drift kind, and dqn_ewc.py again with the same seed, all side by side."""
    root = tmp_path_factory.mktemp("ewc_smoke")
    runs = {root / name: (name, run_flags(name)) for name in SCRIPTS}
    runs[root / "again"] = ("dqn_ewc", run_flags("dqn_ewc"))
    done = side_by_side(runs)
    return {name: done[root / name] for name in [*SCRIPTS, "again"]}


def values(tags, tag):
    return [v for _, v in tags[tag]]


@pytest.mark.slow
@pytest.mark.parametrize("name", SCRIPTS)
def test_smoke_run(name, smoke):
    """Exit 0; every TensorBoard scalar and summary key present and finite; the penalty and F are 0 until the
    first Fisher update and positive after it."""
    status, output, run = smoke[name]
    assert status == 0, output[-3000:]
    assert "Traceback" not in output and output.rstrip().splitlines()[-1].startswith("done: final eval return")
    bodies = name in ("td3_ewc", "sf_ewc")
    s = summary(run)
    assert (BODIES_KEYS if bodies else FOURROOMS_KEYS) <= set(s)
    assert s["status"] == "ok" and s["error"] is None and s["args"]["drift"] == DRIFT_OF[name]
    defaults = (25.0, 0.99) if bodies else (10.0, 0.9)  # the paper's lambda (bodies); the authors' four-rooms yaml
    assert (s["args"]["ewc_lambda"], s["args"]["ewc_decay"]) == defaults
    numbers = [s[k] for k in ("final_eval_return", "auc", "sps", "wall_time_s")] + s["eval_returns"]
    assert all(isinstance(x, float) and math.isfinite(x) for x in numbers + list(s["losses"].values())), numbers
    expected = (BASE_TAGS | (SF_TAGS if name == "sf_ewc" else set()) if bodies else expected_tags(name)) | EWC_TAGS
    tags = scalars(run)
    assert expected <= set(tags), expected - set(tags)
    assert all(tags[tag] and all(math.isfinite(v) for v in values(tags, tag)) for tag in tags)
    assert set(s["losses"]) == {tag for tag in expected if tag.split("/")[0] in ("losses", "sf", "ewc")}
    assert s["losses"]["ewc/penalty"] == pytest.approx(values(tags, "ewc/penalty")[-1])
    first = FIRST_FISHER[name]
    for tag in EWC_TAGS:
        assert all(v == 0 for step, v in tags[tag] if step < first), tag
        assert all(v > 0 for step, v in tags[tag] if step > first) and tags[tag][-1][0] > first, tag


@pytest.mark.slow
def test_same_seed_same_numbers(smoke):
    """dqn_ewc.py twice with one seed: the same summary numbers and the same curves."""
    assert smoke["again"][0] == 0, smoke["again"][1][-3000:]
    assert_same_run(smoke["again"][2], smoke["dqn_ewc"][2])
