"""Learning goes the right way: each family's own update functions, on a tiny task built here whose answer is
known, end near that answer after a few hundred updates, from a start far from it (seconds each; the networks
drawn with the scripts' default `--init`, the authors'). A flipped loss sign, a target without (or with a wrong)
discount, a policy gradient the wrong way round cannot get there.

- four rooms (dqn.py, dqn_sf.py): a two-state chain of pixel observations through the scripts' replay memory;
  Q* is known exactly (gamma = 0.5).
- continuous (td3.py, sf.py): a two-step task: the first step leads to the second (no reward); the second pays
  1 - (a - 0.5)^2 and ends. Q*(second, a) = 1 - (a - 0.5)^2, Q*(first, .) = gamma (TD3's smoothed target: a bit
  less); the actor must pick a = 0.5 in the second state.
- ppo.py: a one-step bandit paying 1 - (a - 0.5)^2: the policy's mean moves from 0 to 0.5.
"""
import copy

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
from util import load_script

pytestmark = pytest.mark.slow  # hundreds of updates a test: seconds each, out of `-m "not slow"`


@pytest.fixture(autouse=True)
def seeded(one_thread):
    torch.manual_seed(0)


# ---------------------------------------------------------------------------------------------------------------
# Four rooms: a chain of two pixel states
# ---------------------------------------------------------------------------------------------------------------
OBS = (4, 4, 3)
GAMMA = 0.5
# s0 --right--> s1 --right--> goal (reward 1, terminal); "left" anywhere: a dead end (reward 0, terminal)
Q_STAR = np.array([[0.0, GAMMA], [0.0, 1.0]])


def chain_memory(module, episodes=300):
    rng = np.random.default_rng(0)
    s0, s1, goal, dead = (rng.integers(0, 256, OBS, dtype=np.uint8) for _ in range(4))
    rb = module.ReplayBuffer(1000, OBS, n_step=1, gamma=GAMMA, rng=np.random.default_rng(1))
    for _ in range(episodes):  # uniformly random behaviour
        rb.start_episode(s0)
        if rng.integers(2) == 0:
            rb.add(0, 0.0, dead, True, False)
            continue
        rb.add(1, 0.0, s1, False, False)
        right = rng.integers(2) == 1
        rb.add(int(right), 1.0 if right else 0.0, goal if right else dead, True, False)
    return rb, torch.as_tensor(np.stack([s0, s1])), torch.as_tensor(np.stack([goal, dead]))


def train_chain(module, q_values, update, rb, updates=300):
    """`update(data)` is one update of the script's functions; `q_values()` -> Q(s0, .), Q(s1, .)."""
    for i in range(updates):
        data = module.Batch(*(torch.as_tensor(x) for x in rb.sample(32)))
        update(data, i)
    return q_values()


def test_dqn_learns_q_star_of_the_chain():
    dqn = load_script("dqn")
    rb, states, _ = chain_memory(dqn)
    q = dqn.weight_init(dqn.QNetwork(OBS, 2, 16, 32, 1), dqn.Args.init)  # the script's default init
    target = copy.deepcopy(q)
    optimizer = torch.optim.Adam(q.parameters(), lr=3e-3)

    def update(data, i):
        dqn.update_q(data, dqn.td_target(data, q, target), q, optimizer)
        if i % 20 == 0:  # the script's hard target update, every target_network_frequency steps
            target.load_state_dict(q.state_dict())

    def q_values():
        with torch.no_grad():
            return q(states).numpy()

    start = q_values()
    assert np.abs(start - Q_STAR).max() > 0.4
    learned = train_chain(dqn, q_values, update, rb)
    np.testing.assert_allclose(learned, Q_STAR, atol=0.1)
    assert (learned.argmax(1) == 1).all()


def test_dqn_sf_learns_q_star_of_the_chain_through_psi_and_w():
    dqn_sf = load_script("dqn_sf")
    rb, states, ends = chain_memory(dqn_sf)
    net = dqn_sf.weight_init(dqn_sf.SFNetwork(OBS, 2, 16, 32), dqn_sf.Args.init)  # the script's default init
    w = nn.Parameter(F.normalize(torch.rand(16), dim=0))
    target = copy.deepcopy(net)
    optimizer, w_optimizer = torch.optim.Adam(net.parameters(), lr=3e-3), torch.optim.Adam([w], lr=2e-2)

    def update(data, i):
        dqn_sf.update_sf(data, dqn_sf.td_target(data, net, target, w.detach()), net, w, optimizer)
        dqn_sf.update_w(data, net, w, w_optimizer)
        if i % 20 == 0:
            target.load_state_dict(net.state_dict())

    def q_values():
        with torch.no_grad():
            return net(states, w).numpy()

    start = q_values()
    assert np.abs(start - Q_STAR).max() > 0.4
    sample = rb.sample(500)
    rewards, next_obs = torch.as_tensor(sample.rewards), torch.as_tensor(sample.next_observations)
    learned = train_chain(dqn_sf, q_values, update, rb, updates=600)
    np.testing.assert_allclose(learned, Q_STAR, atol=0.12)
    assert (learned.argmax(1) == 1).all()
    with torch.no_grad():  # L_w went down: the reward model phi_bar(s')^T w (predicting the mean reward: 0.07)
        assert 0.5 * ((rewards - net.features(next_obs) @ w) ** 2).mean().item() < 0.1


# ---------------------------------------------------------------------------------------------------------------
# Continuous: a two-step task (observations [first?, x, done?], x = the first step's action in the second state)
# ---------------------------------------------------------------------------------------------------------------
def two_step_batch(n, g):
    """Half first steps (to the second state [0, a, 0], reward 0, discount gamma), half second steps (from a
    random second state to the end [0, a, 1], reward 1 - (a - 0.5)^2, no bootstrap); uniform actions."""
    a = torch.rand(n, 1, generator=g) * 2 - 1
    first = torch.arange(n) < n // 2
    x = torch.rand(n, generator=g) * 2 - 1
    obs = torch.stack([first.float(), torch.where(first, 0.0, x), torch.zeros(n)], 1)
    next_obs = torch.stack([torch.zeros(n), a[:, 0], (~first).float()], 1)
    rewards = torch.where(first, 0.0, 1 - (a[:, 0] - 0.5) ** 2)
    discounts = torch.where(first, GAMMA, 0.0)
    return dict(obs=obs, actions=a, next_obs=next_obs, returns=rewards, discounts=discounts, rewards=rewards,
                next_obs_1=next_obs)


SECOND = torch.stack([torch.zeros(9), torch.linspace(-1, 1, 9), torch.zeros(9)], 1)  # second states
FIRST = torch.tensor([[1.0, 0.0, 0.0]]).repeat(9, 1)
GRID = torch.linspace(-1, 1, 9)[:, None]  # actions


def start_far(actor):
    """The actor starts at about tanh(-1.5) = -0.9 everywhere, far from the answer 0.5."""
    last = [m for m in actor.modules() if isinstance(m, nn.Linear)][-1]
    with torch.no_grad():
        last.bias.sub_(1.5)
    return actor


def check_continuous(policy, q1, start_policy, start_q):
    """policy(states) -> actions; q1(states, actions) -> Q_1."""
    with torch.no_grad():
        target = 1 - (GRID[:, 0] - 0.5) ** 2
        assert (start_policy - 0.5).abs().min() > 1.0 and (start_q - target).abs().max() > 0.5
        actions = policy(SECOND)
        assert (actions - 0.5).abs().max() < 0.15, actions.T  # the best action in every second state
        second_q = torch.stack([q1(SECOND[4:5], a[None]) for a in GRID])[:, 0]
        torch.testing.assert_close(second_q, target, atol=0.12, rtol=0)
        first_q = q1(FIRST, GRID)  # gamma max_a Q(second, a); the target action's noise takes a little off
        assert ((first_q > GAMMA - 0.12) & (first_q < GAMMA + 0.05)).all(), first_q.T


def test_td3_critics_and_actor_solve_the_two_step_task():
    td3 = load_script("td3")
    actor = start_far(td3.weight_init(td3.Actor(3, 1, 32), td3.Args.init))  # the script's default init
    qf = td3.weight_init(td3.Critic(3, 1, 32), td3.Args.init)
    qf_target = copy.deepcopy(qf)  # no target actor: the target action is a sample of the live actor
    q_optimizer = torch.optim.Adam(qf.parameters(), lr=2e-3)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=2e-3)
    q1 = lambda s, a: qf(s, a)[0].view(-1)  # noqa: E731
    with torch.no_grad():
        start_policy, start_q = actor(SECOND), torch.stack([q1(SECOND[4:5], a[None]) for a in GRID])[:, 0]
    g = torch.Generator().manual_seed(0)
    for i in range(800):
        data = two_step_batch(64, g)
        y = td3.td_target(data, actor, qf_target, 0.2, 0.3)
        td3.update_critics(data, y, qf, q_optimizer)
        td3.update_actor(data, actor, qf, 0.2, 0.3, actor_optimizer)  # the actor and the target at every update
        td3.soft_update(qf, qf_target, 0.05)
    check_continuous(actor, q1, start_policy, start_q)


def test_sf_heads_w_and_actor_solve_the_two_step_task():
    sf_ = load_script("sf")
    feature_dim = 8
    sf = sf_.weight_init(sf_.SFNetwork(3, 1, feature_dim, 32), sf_.Args.init)  # the script's default init
    actor = start_far(sf_.weight_init(sf_.Actor(3 + feature_dim, 1, 32), sf_.Args.init))
    w = nn.Parameter(F.normalize(torch.rand(feature_dim), dim=0))
    target_heads = copy.deepcopy(sf.heads)  # no target actor, no target feature net
    q_optimizer = torch.optim.Adam(sf.parameters(), lr=2e-3)
    actor_optimizer, w_optimizer = torch.optim.Adam(actor.parameters(), lr=2e-3), torch.optim.Adam([w], lr=1e-2)
    policy = lambda s: actor(sf_.actor_input(s, w))  # noqa: E731
    q1 = lambda s, a: sf(s, a, w)[0].view(-1)  # noqa: E731
    with torch.no_grad():
        start_policy, start_q = policy(SECOND), torch.stack([q1(SECOND[4:5], a[None]) for a in GRID])[:, 0]
    g = torch.Generator().manual_seed(0)
    test_batch = two_step_batch(500, torch.Generator().manual_seed(1))

    def reward_loss():
        with torch.no_grad():
            s = test_batch["next_obs_1"]
            phi = F.normalize(sf.features(s, F.normalize(w, dim=0), policy(s)), dim=1)
            return 0.5 * ((test_batch["rewards"] - phi @ w) ** 2).mean().item()

    for i in range(800):
        data = two_step_batch(64, g)
        y = sf_.td_target(data, actor, sf, target_heads, w.detach(), 0.2, 0.3)
        sf_.update_sf(data, y, sf, w, q_optimizer)
        sf_.update_w(data, sf, actor, w, w_optimizer)
        sf_.update_actor(data, actor, sf, w, 0.2, 0.3, actor_optimizer)
        sf_.soft_update(sf.heads, target_heads, 0.05)
    check_continuous(policy, q1, start_policy, start_q)
    assert reward_loss() < 0.1  # L_w went down: the reward model phi_bar(s', pi(s'))^T w


# ---------------------------------------------------------------------------------------------------------------
# PPO: a one-step bandit
# ---------------------------------------------------------------------------------------------------------------
def test_ppo_moves_the_policy_mean_to_the_bandits_best_action():
    ppo = load_script("ppo")
    args = ppo.Args(learning_rate=3e-3, ent_coef=0.0)
    agent = ppo.Agent(3, 1, 16)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    obs = torch.randn(256, 3)  # the contexts do not matter: the best action is 0.5 everywhere
    mean = lambda: agent.actor_mean(obs).clamp(-1, 1).mean().item()  # noqa: E731
    start = mean()
    assert abs(start - 0.5) > 0.4
    for _ in range(40):
        with torch.no_grad():
            action, logprob, _, value = agent.get_action_and_value(obs)
        reward = 1 - (action[:, 0].clamp(-1, 1) - 0.5) ** 2
        ends = torch.ones(1, len(obs))  # one-step episodes: no bootstrap
        advantages, returns = ppo.gae(reward[None], value[None], torch.zeros(1, len(obs)), ends, ends,
                                      args.gamma, args.gae_lambda)
        b = dict(obs=obs, actions=action, logprobs=logprob, advantages=advantages[0], returns=returns[0],
                 values=value)
        for _ in range(4):
            for idx in torch.randperm(len(obs)).view(4, -1):
                ppo.update_agent({k: v[idx] for k, v in b.items()}, agent, optimizer, args)
    assert abs(mean() - 0.5) < 0.1, mean()
    with torch.no_grad():  # the value learned the policy's expected reward (near 1 once it acts near 0.5)
        assert agent.get_value(obs).mean().item() > 0.8
