"""The initial weights of the continuous scripts (docs/continuous.md, implementation detail 1), checked on the
networks each script builds, in-process up to the first line of its main loop (tiny sizes, a fraction of a second
each): `--init orthogonal` (the default, the authors' utils.weight_init) gives every Linear an orthogonal weight
(gain 1) and a zero bias and leaves LayerNorm at weight 1, bias 0, and each independently initialised consolidation
variable is its own such draw; `--init pytorch` builds the networks the scripts built before the flag, draw for draw.
"""
import copy
import dataclasses

import pytest
import torch
import torch.nn as nn
from inprocess import Script, Stop, line_after, main_loop_first_line
from util import load_script

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

TD3 = ("td3", "td3_sc", "td3_ewc", "td3_cbp", "td3_plast")
SF = ("sf", "sf_sc", "sf_ewc", "sf_sc_xattn")
SC = ("td3_sc", "sf_sc", "sf_sc_xattn")
K, HIDDEN, FEATURES, ATTENTION = 4, 12, 5, 3
TINY = ["--env-id", "cheetah", "--hidden-dim", HIDDEN, "--batch-size", 8, "--buffer-size", 100, "--total-timesteps",
        20, "--learning-starts", 10, "--no-progress"]
OBS, ACT = 17, 6  # cheetah's


def argv(name, init, seed, tmp_path):
    extra = ["--num-consolidation-variables", K] if name in SC else []
    extra += ["--feature-dim", FEATURES] if name in SF else []
    extra += ["--attention-dim", ATTENTION] if name == "sf_sc_xattn" else []
    return [*TINY, *extra, "--init", init, "--seed", seed, "--runs-dir", tmp_path]


def at_line(name, line, args, monkeypatch):
    """The script's namespace when it reaches `line` (a copy of it: the run stops there)."""
    script, ns = Script(name, monkeypatch), {}

    def watcher(namespace, lineno):
        if lineno == line:
            ns.update(namespace)
            raise Stop

    script.watch(watcher)
    script.run(args)
    return ns


def built(name, init, tmp_path, monkeypatch, seed=3):
    """The namespace at the first line of the main loop: every network built, nothing trained."""
    return at_line(name, main_loop_first_line(name), argv(name, init, seed, tmp_path), monkeypatch)


def networks(ns):
    """Every network in the namespace (actor, critic or SF side with its target, the xattn recall inside the SF side)."""
    nets = {k: v for k, v in ns.items() if isinstance(v, nn.Module)}
    assert {"actor", "qf", "qf_target"} <= set(nets) or {"actor", "sf", "target_heads"} <= set(nets), sorted(nets)
    return nets


def hidden_variables(ns):
    """u_2..u_K of the consolidation, each loaded into a copy of the consolidated network."""
    c, live = ns["consolidation"], ns["qf"] if "qf" in ns else ns["sf"]
    copies = []
    for row in c.hidden:
        net = copy.deepcopy(live)
        params = list(net.parameters())[: len(c.params)]  # the consolidated ones (xattn: the recall comes after)
        assert [p.shape for p in params] == [p.shape for p in c.params]
        torch.nn.utils.vector_to_parameters(row.to(params[0].dtype), params)
        copies.append(net)
    return copies


def assert_authors_init(net):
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


def state(net):
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


def assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.mark.parametrize("name", TD3 + SF)
def test_every_network_starts_orthogonal_with_zero_biases_by_default(name, tmp_path, monkeypatch):
    ns = built(name, "orthogonal", tmp_path, monkeypatch)
    assert ns["args"].init == "orthogonal" == load_script(name).Args.init  # the default
    for net in networks(ns).values():
        assert_authors_init(net)
    if name == "sf_sc_xattn":  # W_q, W_k, W_v: no bias
        assert [m.bias for m in ns["sf"].recall.modules() if isinstance(m, nn.Linear)] == [None] * 3


@pytest.mark.parametrize("name", SC)
def test_each_consolidation_variable_is_its_own_orthogonal_draw(name, tmp_path, monkeypatch):
    ns = built(name, "orthogonal", tmp_path, monkeypatch)
    c, variables = ns["consolidation"], hidden_variables(ns)
    assert len(variables) == K - 1
    for net in variables:
        assert_authors_init(net)
    rows = [c.live.double(), *c.hidden]
    for i in range(K):
        for j in range(i):
            assert not torch.equal(rows[i], rows[j]), (i, j)  # u_1 and each u_k: different draws


def today(module, name, seed):
    """The networks as the scripts built them before --init: PyTorch's default init, in the scripts' order of
    draws from torch.manual_seed(seed) (actor, critic or SF side [, w], then u_2..u_K [, the recall's W_q, W_k, W_v])."""
    torch.manual_seed(seed)
    if name in TD3:
        nets = {"actor": module.Actor(OBS, ACT, HIDDEN), "qf": module.Critic(OBS, ACT, HIDDEN)}
        rows = [module.Critic(OBS, ACT, HIDDEN) for _ in range(K - 1)] if name in SC else []
    else:
        nets = {"actor": module.Actor(OBS + FEATURES, ACT, HIDDEN), "sf": module.SFNetwork(OBS, ACT, FEATURES, HIDDEN)}
        nets["w"] = torch.randn(FEATURES)
        rows = [module.SFNetwork(OBS, ACT, FEATURES, HIDDEN) for _ in range(K - 1)] if name in SC else []
        if name == "sf_sc_xattn":
            nets["recall"] = [nn.Linear(FEATURES, n, bias=False) for n in (ATTENTION, ATTENTION, FEATURES)]
    return nets, [torch.nn.utils.parameters_to_vector(net.parameters()).double() for net in rows]


@pytest.mark.parametrize("name", TD3 + SF)
def test_init_pytorch_builds_the_networks_of_before_the_flag(name, tmp_path, monkeypatch):
    ns = built(name, "pytorch", tmp_path, monkeypatch)
    nets, rows = today(load_script(name), name, seed=3)
    if name == "sf_sc_xattn":
        recall = [m for m in ns["sf"].recall.modules() if isinstance(m, nn.Linear)]
        for got, expected in zip(recall, nets.pop("recall"), strict=True):
            assert torch.equal(got.weight, expected.weight)
        del ns["sf"].recall  # the rest of the SF side below
    for key, expected in nets.items():
        if key == "w":
            assert torch.equal(ns["w"].detach(), expected)
        else:
            assert_same(state(ns[key]), state(expected))
    if name in SC:
        assert len(rows) == len(ns["consolidation"].hidden)
        for got, expected in zip(ns["consolidation"].hidden, rows):
            assert torch.equal(got, expected)


@pytest.mark.parametrize("name", TD3 + SF)
def test_the_init_is_deterministic_under_a_seed(name, tmp_path, monkeypatch):
    runs = [built(name, "orthogonal", tmp_path / str(i), monkeypatch) for i in range(2)]  # the same seed twice
    nets = [{k: state(v) for k, v in networks(ns).items()} for ns in runs]
    assert nets[0].keys() == nets[1].keys()
    for k in nets[0]:
        assert_same(nets[0][k], nets[1][k])
    if name in SC:
        assert torch.equal(runs[0]["consolidation"].hidden, runs[1]["consolidation"].hidden)


@pytest.mark.parametrize("init", ["orthogonal", "pytorch"])
def test_p_last_injects_heads_drawn_with_the_init(init, tmp_path, monkeypatch):
    """In the loop (here at the end of step 1): theta1' = theta2', a fresh draw of `--init` for each critic head;
    PyTorch's is nn.Linear's draw from the generator state the injection starts from."""
    inject_line = line_after("td3_plast", "if not injected and global_step >= injection_step:")
    script, at = Script("td3_plast", monkeypatch), {}

    def watcher(ns, lineno):
        if lineno == inject_line:
            at["rng"] = torch.get_rng_state()
        elif lineno == inject_line + 1 and "rng" in at:
            at["heads"] = [net[-1] for net, _, _ in ns["networks"]]
            raise Stop

    script.watch(watcher)
    script.run([*argv("td3_plast", init, 3, tmp_path), "--injection-fraction", 0.05])
    assert len(at["heads"]) == 2 and all(type(head).__name__ == "InjectedHead" for head in at["heads"])
    torch.set_rng_state(at["rng"])
    for head in at["heads"]:
        expected = nn.Linear(HIDDEN, 1)
        assert torch.equal(head.theta1.weight, head.theta2.weight) and torch.equal(head.theta1.bias, head.theta2.bias)
        assert not torch.equal(head.theta1.weight, head.theta.weight)  # a fresh draw, not the old last layer
        if init == "orthogonal":
            assert_authors_init(head.theta1)
            torch.nn.init.orthogonal_(expected.weight)  # the draws weight_init makes
        assert torch.equal(head.theta1.weight, expected.weight), init


@pytest.mark.parametrize("name", TD3 + SF)
def test_a_checkpoint_saved_before_the_flag_resumes_with_pytorch_init(name, tmp_path):
    module = load_script(name)
    saved = dataclasses.asdict(module.Args(env_id="cheetah"))
    for init in (None, "orthogonal", "pytorch"):  # None: the key absent, as in a checkpoint from before the flag
        saved.pop("init", None)
        if init is not None:
            saved["init"] = init
        torch.save({"args": saved}, tmp_path / "checkpoint.pt")
        args, _ = module.parse_args(["--resume", str(tmp_path)])
        assert args.init == (init or "pytorch")
