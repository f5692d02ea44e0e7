"""Each SC script's chain flags reach the Consolidation it steps (docs/consolidation.md, docs/xattn.md).

The script's set-up runs in this process as `python algorithms/X.py ...` would (tests/inprocess.py), at tiny sizes,
and stops at the first line of its main loop, before any env step; its chain is then inspected: which parameters
it holds, where u_2..u_K start (by default, the authors' chain with --independent-init, as independently
initialised networks; with --no-independent-init or --chain paper, at u_1), and that K, g_12, C_1, the
consolidation lr, the capacity scaling, the clip and the recall mask are the flags' (and, in the cross-attention
scripts, the recall's scale, sizes and chain). The chain's own dynamics: tests/test_consolidation.py.
"""
import math

import pytest
import torch
from inprocess import until_the_loop
from test_roundtrip import CHAIN_OF
from util import sf_side

from consolidation import Consolidation

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

SCRIPTS = tuple(CHAIN_OF)  # the six SC scripts, each with the networks its chain holds
BODIES = ["--env-id", "cheetah", "--total-timesteps", "1000", "--learning-starts", "500", "--batch-size", "8",
          "--hidden-dim", "8", "--buffer-size", "1000", "--eval-frequency", "1000", "--eval-episodes", "1"]
ROOMS = ["--total-timesteps", "400", "--steps-per-task", "200", "--learning-starts", "50", "--batch-size", "8",
         "--buffer-size", "1000", "--eval-frequency", "200", "--eval-steps", "50", "--obs-size", "8",
         "--feature-dim", "8", "--hidden-dim", "16"]
# every chain flag away from its default (and from Consolidation's own defaults), for each geometry; the paper
# chain with --independent-init (the default), which it ignores
AUTHORS = dict(num_consolidation_variables=4, c1=3.0, consolidation_lr=0.5, capacity_scaling=7.0,
               consolidation_clip=2.5, recall_mask=False, independent_init=False)
PAPER = dict(chain="paper", num_consolidation_variables=5, g12=0.3, c1=3.0, consolidation_lr=0.5)
XATTN = dict(attention_dim=6, attention_gain=0.5)
_SET_UPS = {}


def argv(values):
    """--flag value for each entry (booleans as --flag / --no-flag)."""
    out = []
    for key, value in values.items():
        flag = key.replace("_", "-")
        out += [f"--{flag}" if value else f"--no-{flag}"] if isinstance(value, bool) else [f"--{flag}", str(value)]
    return out


def set_up(name, values, tmp_path_factory):
    """The script's namespace at its main loop's first line, (namespace, its chain, the parameters it should hold),
    once per script and flags for the module (the cross-attention scripts get the XATTN sizes too)."""
    key = (name, tuple(values.items()))
    if key not in _SET_UPS:
        sizes = ROOMS if name.startswith("dqn") else BODIES
        flags = [*sizes, *argv({**values, **(XATTN if name.endswith("xattn") else {})}), "--no-progress",
                 "--runs-dir", tmp_path_factory.mktemp(name)]
        with pytest.MonkeyPatch.context() as monkeypatch:
            ns = until_the_loop(name, flags, monkeypatch)
        _SET_UPS[key] = ns, ns["consolidation"], [p for net in CHAIN_OF[name] for p in sf_side(ns[net])]
    return _SET_UPS[key]


def check_holds(chain, chained):
    """The chain's u_1 is the live parameters of the chained networks (not the actor, not w, not the recall)."""
    assert [id(p) for p in chain.params] == [id(p) for p in chained]
    torch.testing.assert_close(chain.rows()[0], torch.cat([p.detach().reshape(-1) for p in chained]).double(),
                               rtol=0, atol=0)


@pytest.mark.parametrize("name", SCRIPTS)
def test_by_default_u2_to_uK_start_as_independently_initialised_networks(name, tmp_path_factory):
    """The authors' chain, --independent-init: each of u_2..u_K is a network of its own, (mostly) unequal to u_1
    and to each other (a script that drops `init` starts them all at u_1); the flags' defaults reach the chain."""
    ns, chain, chained = set_up(name, {}, tmp_path_factory)
    args = ns["args"]
    assert args.chain == "authors" and args.independent_init
    check_holds(chain, chained)
    rows = chain.rows()
    assert len(rows) == args.num_consolidation_variables == chain.num_variables
    for i in range(len(rows)):
        for j in range(i):
            assert (rows[i] != rows[j]).float().mean() > 0.5, f"u_{j + 1} and u_{i + 1} start (mostly) equal"
    assert (chain.chain, chain.scaling, chain.clip, chain.recall_mask) == (
        "authors", args.capacity_scaling, args.consolidation_clip, args.recall_mask)


@pytest.mark.parametrize("name", SCRIPTS)
@pytest.mark.parametrize("values", [AUTHORS, PAPER], ids=["no-independent-init", "paper"])
def test_without_independent_init_or_in_the_paper_chain_u2_to_uK_start_at_u1(name, values, tmp_path_factory):
    _, chain, chained = set_up(name, values, tmp_path_factory)
    check_holds(chain, chained)
    rows = chain.rows()
    assert chain.chain == values.get("chain", "authors")
    for row in rows[1:]:
        torch.testing.assert_close(row, rows[0], rtol=0, atol=0)


def reference_chain(values, backflow):
    """The chain those flag values describe, built directly (the dynamics it then has: tests/test_consolidation.py)."""
    return Consolidation([torch.zeros(3)], values["num_consolidation_variables"], values.get("g12", 0.125),
                         values["c1"], values["consolidation_lr"], backflow=backflow,
                         chain=values.get("chain", "authors"), scaling=values.get("capacity_scaling", 20.0),
                         recall_mask=values.get("recall_mask", True), clip=values.get("consolidation_clip", 10.0))


@pytest.mark.parametrize("name", SCRIPTS)
@pytest.mark.parametrize("values", [AUTHORS, PAPER], ids=["authors", "paper"])
def test_every_chain_flag_reaches_the_chain(name, values, tmp_path_factory):
    """K, g_12, C_1, the consolidation lr (the chain's matrix and timescales), the capacity scaling, the clip and
    the recall mask (its masks) are the flags'; no backflow into u_1 in the cross-attention scripts, whose recall
    reads this chain at recall_scale = g_12 / C_1 (paper) or 1 / (s c_1) (authors) with the attention flags' sizes."""
    xattn = name.endswith("xattn")
    ns, chain, chained = set_up(name, values, tmp_path_factory)
    check_holds(chain, chained)
    ref = reference_chain(values, backflow=not xattn)
    K = values["num_consolidation_variables"]
    assert chain.num_variables == K and chain.rows().shape[0] == K
    assert (chain.chain, chain.backflow, chain.recall_mask, chain.clip) == (ref.chain, ref.backflow, ref.recall_mask,
                                                                             ref.clip)
    torch.testing.assert_close(chain.matrix, ref.matrix, rtol=0, atol=0)
    torch.testing.assert_close(chain.timescales, ref.timescales, rtol=0, atol=0)
    for done in (0, 10, 100, 1000):  # the masks over the updates (all ones with --no-recall-mask)
        chain.update_step = ref.update_step = done
        assert chain.mask().tolist() == ref.mask().tolist()
    chain.update_step = 0
    if values.get("chain") == "paper":
        assert chain.g12 == values["g12"] and chain.c1 == values["c1"] and chain.lr == values["consolidation_lr"]
    else:
        assert chain.scaling == values["capacity_scaling"] and chain.clip == values["consolidation_clip"]
        assert not chain.recall_mask and chain.mask().tolist() == [1.0] * K
    if xattn:
        scale = (values["g12"] / values["c1"] if values.get("chain") == "paper"
                 else 1 / (values["capacity_scaling"] * values["c1"]))
        recalls = [ns[net].recall for net in ("sf_network", "target_network") if net in ns] or [ns["sf"].recall]
        for recall in recalls:
            assert recall.consolidation is chain and math.isclose(recall.scale, scale, rel_tol=1e-12)
            assert recall.query.out_features == recall.key.out_features == XATTN["attention_dim"]
            assert recall.gain.item() == XATTN["attention_gain"]
            assert recall.flat.shape == (K - 1, chain.live.numel())
            assert recall.mask is recalls[0].mask  # one recall mask (the online net's, which the loop sets)
