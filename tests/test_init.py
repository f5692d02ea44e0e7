"""The initial weights (`--init`; docs/continuous.md, implementation detail 1; docs/fourrooms.md), checked on the
networks each script builds, in-process up to the first line of its main loop (tiny sizes, a fraction of a second
each). The default is the authors' init: in the continuous scripts their utils.weight_init, every Linear weight
orthogonal (gain 1), every bias 0, LayerNorm left at weight 1 and bias 0; in the four-rooms scripts flax's default,
every Linear and Conv2d weight LeCun normal (truncated at 2 std, variance 1 / fan_in), every bias 0. Each
independently initialised consolidation variable is its own such draw. `--init pytorch` builds the networks the
scripts built before the flag, draw for draw, and a checkpoint saved before the flag resumes with it.
The `slow` tests run each script's set-up in this process (a second each for four rooms' envs); the others check
each script's weight_init on its own network classes.
"""
import copy
import dataclasses

import pytest
import torch
import torch.nn as nn
from inprocess import Script, Stop, line_after, until_the_loop
from util import load_script

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

TD3 = ("td3", "td3_sc", "td3_ewc", "td3_cbp", "td3_plast")
SF = ("sf", "sf_sc", "sf_ewc", "sf_sc_xattn")
DQN = ("dqn", "dqn_sc", "dqn_ewc", "dqn_cbp", "dqn_plast")
DQN_SF = ("dqn_sf", "dqn_sf_sc", "dqn_sf_ewc", "dqn_sf_sc_xattn")
CONTINUOUS, FOURROOMS = TD3 + SF, DQN + DQN_SF
SCRIPTS = CONTINUOUS + FOURROOMS
SC = ("td3_sc", "sf_sc", "sf_sc_xattn", "dqn_sc", "dqn_sf_sc", "dqn_sf_sc_xattn")
AUTHORS = {**dict.fromkeys(CONTINUOUS, "orthogonal"), **dict.fromkeys(FOURROOMS, "lecun")}
K, HIDDEN, FEATURES, ATTENTION, SEED = 4, 12, 5, 64, 3  # ATTENTION: W_q, W_k large enough for assert_lecun
TINY = {"continuous": ["--env-id", "cheetah", "--hidden-dim", HIDDEN, "--batch-size", 8, "--buffer-size", 100,
                       "--total-timesteps", 20, "--learning-starts", 10],
        "fourrooms": ["--obs-size", 16, "--max-episode-steps", 25, "--steps-per-task", 10, "--total-timesteps", 20,
                      "--learning-starts", 10, "--batch-size", 8, "--buffer-size", 100, "--hidden-dim", HIDDEN,
                      "--feature-dim", FEATURES]}
OBS, ACT = 17, 6  # cheetah's
TRUNCATION = 0.87962566103423978  # the std of N(0, 1) truncated at +-2 (jax's variance_scaling corrects by it)


def argv(name, init, tmp_path):
    extra = ["--num-consolidation-variables", K] if name in SC else []
    extra += ["--attention-dim", ATTENTION] if name.endswith("xattn") else []
    extra += ["--feature-dim", FEATURES] if name in SF else []
    family = "continuous" if name in CONTINUOUS else "fourrooms"
    return [*TINY[family], *extra, "--no-progress", "--init", init, "--seed", SEED, "--runs-dir", tmp_path]


def set_up(name, init, tmp_path, monkeypatch):
    """The namespace at the first line of the main loop: every network built, nothing trained."""
    return until_the_loop(name, argv(name, init, tmp_path), monkeypatch)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """built(name, init, run=0): the set-up's namespace, each (name, init, run) run once for the module."""
    cache = {}

    def get(name, init, run=0):
        if (name, init, run) not in cache:
            with pytest.MonkeyPatch.context() as monkeypatch:
                cache[name, init, run] = set_up(name, init, tmp_path_factory.mktemp(name), monkeypatch)
        return cache[name, init, run]

    return get


LIVE = {"qf": ("actor", "qf", "qf_target"), "sf": ("actor", "sf", "target_heads"),
        "q_network": ("q_network", "target_network"), "sf_network": ("sf_network", "target_network")}


def live(ns):
    """The name of the network the consolidation (if any) covers: the critic or SF side, the Q or SF network."""
    return next(name for name in LIVE if name in ns)


def networks(ns):
    """Every network in the namespace (a recall inside the SF side)."""
    nets = {k: v for k, v in ns.items() if isinstance(v, nn.Module)}
    assert set(LIVE[live(ns)]) <= set(nets), sorted(nets)
    return nets


def hidden_variables(ns):
    """u_2..u_K of the consolidation, each loaded into a fresh copy of the consolidated network."""
    c, net = ns["consolidation"], ns[live(ns)]
    copies = []
    for row in c.hidden:
        variable = copy.deepcopy(net)
        params = list(variable.parameters())[: len(c.params)]  # the consolidated ones (xattn: the recall comes after)
        assert [p.shape for p in params] == [p.shape for p in c.params]
        torch.nn.utils.vector_to_parameters(row.to(params[0].dtype), params)
        copies.append(variable)
    return copies


def assert_orthogonal(net):
    """Every Linear: W W^T = I (as many rows as columns or fewer) or W^T W = I (more), bias 0; LayerNorm: 1, 0."""
    linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
    assert linears
    for m in linears:
        w = m.weight.detach().double()
        gram = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
        torch.testing.assert_close(gram, torch.eye(len(gram), dtype=gram.dtype), rtol=0, atol=1e-5)
        assert m.bias is None or not m.bias.any()
    for m in net.modules():
        if isinstance(m, nn.LayerNorm):
            assert torch.equal(m.weight, torch.ones_like(m.weight)) and not m.bias.any()


def assert_lecun(net, minimum=5000):
    """Every Linear and Conv2d: bias 0, weights within 2 std of 0 (std = 1 / (sqrt(fan_in) 0.8796)), and the
    weights times sqrt(fan_in), pooled over the layers (at least `minimum`), of mean 0 and variance 1 within 5
    standard errors (PyTorch's default: variance 1/3)."""
    layers = [m for m in net.modules() if isinstance(m, (nn.Linear, nn.Conv2d))]
    assert layers
    scaled = []
    for m in layers:
        fan_in = m.weight[0].numel()
        assert m.weight.abs().max() <= 2 / (fan_in**0.5 * TRUNCATION) * (1 + 1e-6)
        assert m.bias is None or not m.bias.any()
        scaled.append(m.weight.detach().flatten() * fan_in**0.5)
    z = torch.cat(scaled).double()
    n = len(z)
    assert n >= minimum and abs(z.mean()) < 5 / n**0.5 and abs(z.var() - 1) < 5 * (2 / n) ** 0.5, (n, z.mean(), z.var())


def assert_authors_init(name, net):
    (assert_orthogonal if name in CONTINUOUS else assert_lecun)(net)


def state(net):
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


def assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def own_networks(module, name):
    """The script's network classes at tiny sizes (four rooms: 16 x 16 RGB, 3 actions)."""
    if name in TD3:
        return [module.Actor(OBS, ACT, HIDDEN), module.Critic(OBS, ACT, HIDDEN)]
    if name in SF:
        return [module.Actor(OBS + FEATURES, ACT, HIDDEN), module.SFNetwork(OBS, ACT, FEATURES, HIDDEN)]
    if name in DQN:
        return [module.QNetwork((16, 16, 3), 3, FEATURES, HIDDEN, 2)]
    return [module.SFNetwork((16, 16, 3), 3, FEATURES, HIDDEN)]


@pytest.mark.parametrize("name", SCRIPTS)
def test_weight_init_is_the_authors_init_and_pytorch_leaves_the_default(name):
    module = load_script(name)
    torch.manual_seed(0)
    default = [state(net) for net in own_networks(module, name)]
    torch.manual_seed(0)
    untouched = [module.weight_init(net, "pytorch") for net in own_networks(module, name)]
    for net, expected in zip(untouched, default, strict=True):
        assert_same(state(net), expected)
    torch.manual_seed(0)
    nets = [module.weight_init(net, AUTHORS[name]) for net in own_networks(module, name)]
    for net, first in zip(nets, default):
        assert_authors_init(name, net)
        assert state(net).keys() == first.keys()
    torch.manual_seed(0)
    for net, again in zip(nets, [module.weight_init(net, AUTHORS[name]) for net in own_networks(module, name)]):
        assert_same(state(net), state(again))  # deterministic under a seed


@pytest.mark.slow
@pytest.mark.parametrize("name", SCRIPTS)
def test_every_network_starts_with_the_authors_init_by_default(name, built):
    ns = built(name, AUTHORS[name])
    assert ns["args"].init == AUTHORS[name] == load_script(name).Args.init  # the default
    for net in networks(ns).values():
        assert_authors_init(name, net)
    if name.endswith("xattn"):  # W_q, W_k, W_v, inside the SF side: no bias; the small recall on its own too
        assert [m.bias for m in ns[live(ns)].recall.modules() if isinstance(m, nn.Linear)] == [None] * 3
        if name in FOURROOMS:
            assert_lecun(ns[live(ns)].recall, minimum=600)


@pytest.mark.slow
@pytest.mark.parametrize("name", SC)
def test_each_consolidation_variable_is_its_own_draw_of_the_authors_init(name, built):
    ns = built(name, AUTHORS[name])
    c, variables = ns["consolidation"], hidden_variables(ns)
    assert len(variables) == K - 1
    for net in variables:
        assert_authors_init(name, net)
    rows = [c.live.double(), *c.hidden]
    for i in range(K):
        for j in range(i):
            assert not torch.equal(rows[i], rows[j]), (i, j)  # u_1 and each u_k: different draws


def today(module, name, ns):
    """The networks as the scripts built them before --init: PyTorch's default init, in the scripts' order of
    draws from torch.manual_seed(seed): the actor and the critic or SF side (and w), or the Q or SF network; u_2..u_K;
    the recall's W_q, W_k, W_v (four rooms: the target's own too); four rooms' w last."""
    def new():  # the consolidated network (or the Q / SF network)
        if name in TD3:
            return module.Critic(OBS, ACT, HIDDEN)
        if name in SF:
            return module.SFNetwork(OBS, ACT, FEATURES, HIDDEN)
        if name in DQN:
            return module.QNetwork(ns["obs_shape"], ns["n_actions"], FEATURES, HIDDEN, ns["args"].hidden_layers)
        return module.SFNetwork(ns["obs_shape"], ns["n_actions"], FEATURES, HIDDEN)

    torch.manual_seed(SEED)
    if name in TD3:
        nets = {"actor": module.Actor(OBS, ACT, HIDDEN), "qf": new()}
    elif name in SF:
        nets = {"actor": module.Actor(OBS + FEATURES, ACT, HIDDEN), "sf": new(), "w": torch.randn(FEATURES)}
    else:
        nets = {live(ns): new()}
    rows = [torch.nn.utils.parameters_to_vector(new().parameters()).double() for _ in range(K - 1 if name in SC else 0)]
    if name.endswith("xattn"):
        nets["recall"] = [nn.Linear(FEATURES, n, bias=False) for n in (ATTENTION, ATTENTION, FEATURES)]
        if name in FOURROOMS:  # the target's, drawn and then overwritten by the online network's state
            [nn.Linear(FEATURES, n, bias=False) for n in (ATTENTION, ATTENTION, FEATURES)]
    if name in DQN_SF:
        w = torch.rand(FEATURES)
        nets["w"] = w / w.norm()
    return nets, rows


@pytest.mark.slow
@pytest.mark.parametrize("name", SCRIPTS)
def test_init_pytorch_builds_the_networks_of_before_the_flag(name, built):
    ns = built(name, "pytorch")
    nets, rows = today(load_script(name), name, ns)
    if name.endswith("xattn"):
        recall = [m for m in ns[live(ns)].recall.modules() if isinstance(m, nn.Linear)]
        for got, expected in zip(recall, nets.pop("recall"), strict=True):
            assert torch.equal(got.weight, expected.weight)
    for key, expected in nets.items():
        if key == "w":
            assert torch.equal(ns["w"].detach(), expected)
        else:  # the recall (xattn) checked above
            assert_same({k: v for k, v in state(ns[key]).items() if not k.startswith("recall.")}, state(expected))
    if name in SC:
        assert len(rows) == len(ns["consolidation"].hidden)
        for got, expected in zip(ns["consolidation"].hidden, rows):
            assert torch.equal(got, expected)


@pytest.mark.slow
@pytest.mark.parametrize("name", SCRIPTS)
def test_the_init_is_deterministic_under_a_seed(name, built):
    runs = [built(name, AUTHORS[name], run) for run in range(2)]  # the same seed twice
    nets = [{k: state(v) for k, v in networks(ns).items()} for ns in runs]
    assert nets[0].keys() == nets[1].keys()
    for k in nets[0]:
        assert_same(nets[0][k], nets[1][k])
    if name in SC:
        assert torch.equal(runs[0]["consolidation"].hidden, runs[1]["consolidation"].hidden)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["td3_plast", "dqn_plast"])
@pytest.mark.parametrize("init", ["authors", "pytorch"])
def test_p_last_injects_heads_drawn_with_the_init(name, init, tmp_path, monkeypatch):
    """In the loop (here at the end of step 1): theta1' = theta2', a fresh draw of `--init` for each injected head,
    the one weight_init makes on an nn.Linear from the generator state the injection starts from."""
    init = AUTHORS[name] if init == "authors" else init
    module, inject_line = load_script(name), line_after(name, "if not injected and global_step >= injection_step:")
    script, at = Script(name, monkeypatch), {}

    def watcher(ns, lineno):
        if lineno == inject_line:
            at["rng"] = torch.get_rng_state()
        elif lineno == inject_line + 1 and "rng" in at:
            at["heads"] = [m for net, _, _ in ns["networks"] for m in net.modules()
                           if type(m).__name__ == "InjectedHead"]
            raise Stop

    script.watch(watcher)
    script.run([*argv(name, init, tmp_path), "--injection-fraction", 0.05])
    assert len(at["heads"]) == (2 if name == "td3_plast" else 1)
    torch.set_rng_state(at["rng"])
    for head in at["heads"]:
        expected = module.weight_init(nn.Linear(head.theta.in_features, head.theta.out_features), init)
        assert torch.equal(head.theta1.weight, head.theta2.weight) and torch.equal(head.theta1.bias, head.theta2.bias)
        assert not torch.equal(head.theta1.weight, head.theta.weight)  # a fresh draw, not the old last layer
        assert torch.equal(head.theta1.weight, expected.weight) and torch.equal(head.theta1.bias, expected.bias)
        if init == "orthogonal":
            assert_orthogonal(head.theta1)
        elif init == "lecun":
            assert not head.theta1.bias.any()
            assert head.theta1.weight.abs().max() <= 2 / (head.theta.in_features**0.5 * TRUNCATION) * (1 + 1e-6)


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_checkpoint_saved_before_the_flag_resumes_with_pytorch_init(name, tmp_path):
    module = load_script(name)
    saved = dataclasses.asdict(module.Args())
    for init in (None, AUTHORS[name], "pytorch"):  # None: the key absent, as in a checkpoint from before the flag
        saved.pop("init", None)
        if init is not None:
            saved["init"] = init
        torch.save({"args": saved}, tmp_path / "checkpoint.pt")
        args, _ = module.parse_args(["--resume", str(tmp_path)])
        assert args.init == (init or "pytorch")
