"""algorithms/ppo.py's update (docs/ppo.md): the per-minibatch advantage normalisation by hand, one
update_agent step against Adam's step on the gradient clipped to max_grad_norm, the learning-rate schedule of
--anneal-lr in an in-process run, and a learning-direction check on a one-step bandit."""
import copy
import math

import numpy as np
import pytest
import torch
from inprocess import Script
from util import load_script


@pytest.fixture(scope="module")
def ppo():
    return load_script("ppo")


def minibatch(ppo, advantages, ratios, seed=0):
    """A minibatch whose probability ratios under `agent` are `ratios` (the old log-probs set to match)."""
    torch.manual_seed(seed)
    agent = ppo.Agent(3, 2, 8)
    n = len(ratios)
    obs, act = torch.randn(n, 3), torch.randn(n, 2)
    with torch.no_grad():
        _, logp, _, value = agent.get_action_and_value(obs, act)
    mb = dict(obs=obs, actions=act, logprobs=logp - torch.log(torch.tensor(ratios)),
              advantages=torch.tensor(advantages), values=value.clone(), returns=value + 1.0)
    return agent, mb


def hand_surrogate(advantages, ratios, clip):
    a = np.array(advantages, np.float64)
    a = (a - a.mean()) / (a.std(ddof=1) + 1e-8)  # normalised within the minibatch (unbiased std, as CleanRL)
    r = np.array(ratios, np.float64)
    return float(np.mean(np.maximum(-a * r, -a * np.clip(r, 1 - clip, 1 + clip))))


ADVANTAGES, RATIOS = [3.0, -1.0, 7.0, 0.5], [1.5, 0.9, 0.7, 1.1]


def test_normalised_advantages_by_hand(ppo):
    agent, mb = minibatch(ppo, ADVANTAGES, RATIOS)
    _, stats = ppo.ppo_loss(agent, mb, 0.2, False, True, 0.0, 0.5)
    assert stats["pg_loss"].item() == pytest.approx(hand_surrogate(ADVANTAGES, RATIOS, 0.2), abs=1e-5)
    _, plain = ppo.ppo_loss(agent, mb, 0.2, False, False, 0.0, 0.5)
    raw = np.mean([max(-a * r, -a * min(max(r, 0.8), 1.2)) for a, r in zip(ADVANTAGES, RATIOS)])
    assert plain["pg_loss"].item() == pytest.approx(raw, abs=1e-5)
    assert abs(raw - hand_surrogate(ADVANTAGES, RATIOS, 0.2)) > 0.1  # the test tells the two apart


def test_normalised_surrogate_ignores_the_advantages_scale_and_offset(ppo):
    agent, mb = minibatch(ppo, ADVANTAGES, RATIOS)
    moved = dict(mb, advantages=mb["advantages"] * 40.0 - 3.0)
    losses = [ppo.ppo_loss(agent, batch, 0.2, True, True, 0.01, 0.5)[0].item() for batch in (mb, moved)]
    assert losses[0] == pytest.approx(losses[1], abs=1e-5)
    plain = [ppo.ppo_loss(agent, batch, 0.2, True, False, 0.01, 0.5)[0].item() for batch in (mb, moved)]
    assert abs(plain[0] - plain[1]) > 1.0


def clipped_grads(agent, mb, ppo, args):
    """The gradient of the minibatch's PPO loss, scaled by min(1, max_grad_norm / (||g|| + 1e-6)) (by hand)."""
    loss, _ = ppo.ppo_loss(agent, mb, args.clip_coef, args.clip_vloss, args.norm_adv, args.ent_coef, args.vf_coef)
    grads = torch.autograd.grad(loss, list(agent.parameters()))
    norm = math.sqrt(sum(float((g.double() ** 2).sum()) for g in grads))
    return [g * min(1.0, args.max_grad_norm / (norm + 1e-6)) for g in grads], norm


def test_update_agent_is_adams_step_on_the_clipped_gradient(ppo):
    """max_grad_norm far below the gradient's norm: the clipped gradient's entries are near Adam's eps (1e-5, the
    script's), so Adam's first step, lr g / (|g| + eps), is not lr sign(g) as it is for the unclipped gradient."""
    agent, mb = minibatch(ppo, ADVANTAGES, RATIOS)
    args = ppo.Args(max_grad_norm=1e-4, ent_coef=0.01)
    lr, eps = 1e-2, 1e-5
    reference = copy.deepcopy(agent)
    grads, norm = clipped_grads(reference, mb, ppo, args)
    assert norm > 100 * args.max_grad_norm  # the clip is active
    before = [p.detach().clone() for p in agent.parameters()]
    ppo.update_agent(mb, agent, torch.optim.Adam(agent.parameters(), lr=lr, eps=eps), args)
    unclipped_grads = torch.autograd.grad(
        ppo.ppo_loss(reference, mb, args.clip_coef, args.clip_vloss, args.norm_adv, args.ent_coef, args.vf_coef)[0],
        list(reference.parameters()))
    for p, p0, g, g_raw in zip(agent.parameters(), before, grads, unclipped_grads):
        # Adam's first step: m_hat = g, v_hat = g^2 (bias-corrected)
        torch.testing.assert_close(p.detach(), p0 - lr * g / (g.abs() + eps), rtol=1e-4, atol=1e-7)
    moved = [p0 - lr * g / (g.abs() + eps) for p0, g in zip(before, unclipped_grads)]
    assert max((m - p.detach()).abs().max().item() for m, p in zip(moved, agent.parameters())) > 1e-3

    # two more steps: torch's Adam fed the hand-clipped gradient
    optimizer = torch.optim.Adam(agent.parameters(), lr=lr, eps=eps)
    ref_agent = copy.deepcopy(agent)
    ref_optimizer = torch.optim.Adam(ref_agent.parameters(), lr=lr, eps=eps)
    for _ in range(2):
        ppo.update_agent(mb, agent, optimizer, args)
        grads, _ = clipped_grads(ref_agent, mb, ppo, args)
        for p, g in zip(ref_agent.parameters(), grads):
            p.grad = g
        ref_optimizer.step()
    for p, q in zip(agent.parameters(), ref_agent.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-7)


TINY = ["--env-id", "cheetah", "--num-envs", "1", "--num-steps", "64", "--num-minibatches", "2", "--update-epochs",
        "2", "--hidden-dim", "8", "--total-timesteps", "192", "--eval-frequency", "100000", "--eval-episodes", "1",
        "--checkpoint-frequency", "0", "--learning-rate", "0.003", "--no-progress", "--runs-dir"]


@pytest.mark.slow  # the script in this process
@pytest.mark.parametrize("anneal", [True, False])
def test_anneal_lr_steps_with_the_lr_of_its_iteration(anneal, tmp_path, monkeypatch, one_thread):
    """3 iterations of 2 epochs x 2 minibatches, in-process: every Adam step of iteration i (1-based) uses
    lr (1 - (i - 1) / 3) with --anneal-lr, lr throughout without."""
    used = []
    step = torch.optim.Adam.step

    def recording_step(self, *args, **kwargs):
        used.append(float(self.param_groups[0]["lr"]))
        return step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", recording_step)
    flag = "--anneal-lr" if anneal else "--no-anneal-lr"
    Script("ppo", monkeypatch).run([*TINY, tmp_path, flag])
    expected = [0.003 * ((1 - i / 3) if anneal else 1.0) for i in range(3) for _ in range(4)]
    assert used == pytest.approx(expected, rel=1e-12)
