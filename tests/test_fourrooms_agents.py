"""Tests for the four-rooms agents: algorithms/dqn.py, dqn_sc.py, dqn_sf.py, dqn_sf_sc.py (docs/fourrooms.md).

The pixel replay memory (each frame stored once, n-step returns computed at sampling) is checked against an
independent reference built from the episode log, across terminal and truncated episode ends and the circular
wrap; each update (the double-Q target, which parameters each loss trains, the order of the gradient step and
the consolidation step) and each network against a hand computation on tiny networks, in every script that has
them (the DQN and four-rooms SF families, each sibling's own mechanism made a no-op); the metrics on hand-made
evaluation histories. The `slow` tests run the scripts as a user runs them (`python algorithms/X.py ...`, no
PYTHONPATH) at tiny sizes: smoke runs, resume after SIGKILL and after Ctrl-C (each against an uninterrupted run
with the same seed: determinism too), --save-model, bad input.
"""
import collections
import copy
import importlib.util
import inspect
import io
import math
import signal
import sys
import time
import typing

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
from inprocess import Script, until_the_loop
from util import (DQN_FAMILY, DQN_SF_FAMILY, as_base, assert_same_run, layers_by_hand, load_script, run_dirs,
                  run_script, scalars, sf_side, start_script, summary, wait_for, with_recall)

import envs
from consolidation import Consolidation

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

SCRIPTS = ("dqn", "dqn_sc", "dqn_sf", "dqn_sf_sc")
K = 9  # default number of consolidation variables


@pytest.fixture(scope="module")
def dqn():
    return load_script("dqn")


@pytest.fixture(scope="module")
def dqn_sf():
    return load_script("dqn_sf")


@pytest.fixture(scope="module", params=DQN_FAMILY)
def dqn_like(request):
    """Each script with DQN's Q network and update functions."""
    return load_script(request.param)


@pytest.fixture(scope="module", params=DQN_SF_FAMILY)
def dqn_sf_like(request):
    """Each script with the four-rooms SF network and update functions."""
    return load_script(request.param)
# ----------------------------------------------------------------------------------------------------------
# Replay memory
# ----------------------------------------------------------------------------------------------------------
def frame(i):
    """A 2-byte observation that names its frame: frame ids stay readable after sampling."""
    return np.array([i // 256, i % 256], dtype=np.uint8)


def frame_id(obs):
    return obs[..., 0].astype(np.int64) * 256 + obs[..., 1]


class Recorder:
    """Feeds a ReplayBuffer and keeps the plain episode log for the reference."""

    def __init__(self, rb):
        self.rb, self.next_id, self.episodes = rb, 0, []  # episodes: dict(frames, rewards, actions, terminated)

    def new_frame(self):
        self.next_id += 1
        return self.next_id - 1

    def start(self):
        i = self.new_frame()
        self.episodes.append(dict(frames=[i], rewards=[], actions=[], terminated=False, ended=False))
        self.rb.start_episode(frame(i))

    def step(self, reward, terminated=False, truncated=False, action=None):
        episode = self.episodes[-1]
        i = self.new_frame()
        action = len(episode["rewards"]) % 4 if action is None else action
        episode["frames"].append(i)
        episode["rewards"].append(reward)
        episode["actions"].append(action)
        episode["terminated"], episode["ended"] = terminated, terminated or truncated
        self.rb.add(action, reward, frame(i), terminated, truncated)

    def reference(self, n, gamma, oldest_frame):
        """frame id of S_t -> (A_t, R_{t+1}, id of S_{t+1}, n-step return, id of S_{t+k}, discount), for every
        transition still in memory whose k-step window is complete."""
        ref = {}
        for episode in self.episodes:
            frames, rewards = episode["frames"], episode["rewards"]
            for t in range(len(rewards)):
                k = min(n, len(rewards) - t)
                if not episode["ended"] and t + n > len(rewards):
                    continue  # the window runs past the newest frame
                if frames[t] < oldest_frame:
                    continue  # overwritten
                g = sum(gamma**j * rewards[t + j] for j in range(k))
                terminal = episode["terminated"] and t + k == len(rewards)
                ref[frames[t]] = (episode["actions"][t], rewards[t], frames[t + 1], g, frames[t + k],
                                  0.0 if terminal else gamma**k)
        return ref


def check_samples(rb, rec, n, gamma, draws=400):
    ref = rec.reference(n, gamma, oldest_frame=rec.next_id - rb.capacity)
    batch = rb.sample(draws)
    ids = frame_id(batch.observations)
    assert set(ids.tolist()) <= set(ref), "sampled a slot that is an episode end, overwritten or incomplete"
    for j, i in enumerate(ids.tolist()):
        action, reward, next_id, g, boot_id, discount = ref[i]
        assert batch.actions[j] == action and batch.rewards[j] == pytest.approx(reward)
        assert frame_id(batch.next_observations[j]) == next_id  # the frame actually observed next
        assert batch.returns[j] == pytest.approx(g, rel=1e-5, abs=1e-6)
        assert frame_id(batch.bootstrap_observations[j]) == boot_id
        assert batch.discounts[j] == pytest.approx(discount, rel=1e-6)
    # the sampleable set is exactly the reference set (valid mask over every slot)
    size = min(rb.frames_written, rb.capacity)
    valid = rb._windows(np.arange(size))[2]
    assert set(frame_id(rb.frames[:size][valid]).tolist()) == set(ref)
    return ref


def test_replay_buffer_is_the_same_code_in_all_four_scripts(dqn):
    source = inspect.getsource(dqn.ReplayBuffer) + inspect.getsource(dqn.Batch)
    for name in SCRIPTS[1:]:
        other = load_script(name)
        assert inspect.getsource(other.ReplayBuffer) + inspect.getsource(other.Batch) == source, name


def test_n_step_return_hand_computed(dqn):
    # gamma 0.9, n 3; episode A: rewards 1, 0, 2, 5 then terminal; episode B: rewards 1, 1 then truncated.
    rb = dqn.ReplayBuffer(64, (2,), n_step=3, gamma=0.9, rng=np.random.default_rng(0))
    rec = Recorder(rb)
    rec.start()  # frame 0
    for r, term in ((1.0, False), (0.0, False), (2.0, False), (5.0, True)):
        rec.step(r, terminated=term)  # frames 1..4, frame 4 the final observation
    rec.start()  # frame 5: the reset observation in its own slot
    rec.step(1.0)
    rec.step(1.0, truncated=True)  # frames 6, 7
    rec.start()  # frame 8, the episode running now
    ref = check_samples(rb, rec, n=3, gamma=0.9)
    assert ref[0][3] == pytest.approx(1 + 0.9 * 0 + 0.81 * 2) and ref[0][4:] == (3, pytest.approx(0.729))
    assert ref[1][3] == pytest.approx(0 + 0.9 * 2 + 0.81 * 5) and ref[1][4:] == (4, 0.0)  # terminal: no bootstrap
    assert ref[3][3] == pytest.approx(5.0) and ref[3][4:] == (4, 0.0)
    assert ref[5][3] == pytest.approx(1.9) and ref[5][4:] == (7, pytest.approx(0.81))  # truncated: bootstrap, 0.9^2
    assert ref[6][3] == pytest.approx(1.0) and ref[6][4:] == (7, pytest.approx(0.9))
    assert set(ref) == {0, 1, 2, 3, 5, 6}  # never 4 or 7 (episode ends) nor 8 (no step yet)
    # the buffer itself, on these exact numbers
    batch = rb.sample(200)
    first = frame_id(batch.observations) == 0
    assert first.any() and np.allclose(batch.returns[first], 2.62) and np.allclose(batch.discounts[first], 0.729)
    assert (frame_id(batch.next_observations[frame_id(batch.observations) == 3]) == 4).all()  # final obs, not 5


def test_window_is_not_sampled_until_written(dqn):
    rb = dqn.ReplayBuffer(32, (2,), n_step=4, gamma=0.99, rng=np.random.default_rng(0))
    rec = Recorder(rb)
    rec.start()
    for _ in range(3):
        rec.step(0.5)
    with pytest.raises(RuntimeError, match="no complete n-step window"):
        rb.sample(4)  # frames 0..3 written, a 4-step window needs frame 4
    rec.step(0.5)
    assert set(frame_id(rb.sample(50).observations).tolist()) == {0}
    rec.step(0.5, truncated=True)  # the end: every step of the episode has a complete (shorter) window
    rec.start()
    assert set(frame_id(rb.sample(300).observations).tolist()) == {0, 1, 2, 3, 4}
    check_samples(rb, rec, n=4, gamma=0.99)


@pytest.mark.parametrize("capacity", [13, 20, 37])
def test_random_episodes_across_circular_wrap(dqn, capacity):
    """Many short episodes (terminal and truncated, some of length 1) through a small memory: after every few
    steps each sample matches the reference, never an invalid slot, also right after the head wrapped."""
    n, gamma = 5, 0.8
    rng = np.random.default_rng(capacity)
    rb = dqn.ReplayBuffer(capacity, (2,), n_step=n, gamma=gamma, rng=np.random.default_rng(1))
    rec = Recorder(rb)
    rec.start()
    for step in range(600):
        end = rng.random()
        rec.step(float(rng.integers(-1, 2)), terminated=end < 0.08, truncated=0.08 <= end < 0.16)
        if rec.episodes[-1]["ended"]:
            rec.start()
        if step > 2 * n and step % 7 == 0:
            try:
                check_samples(rb, rec, n, gamma, draws=64)
            except RuntimeError:  # nothing complete in memory yet is allowed only if the reference agrees
                assert not rec.reference(n, gamma, rec.next_id - capacity)
    assert rb.frames_written > 10 * capacity


def test_capacity_must_exceed_the_window(dqn):
    with pytest.raises(ValueError):
        dqn.ReplayBuffer(5, (2,), n_step=4, gamma=0.9, rng=np.random.default_rng(0))


def test_add_needs_an_open_episode(dqn):
    rb = dqn.ReplayBuffer(16, (2,), n_step=2, gamma=0.9, rng=np.random.default_rng(0))
    with pytest.raises(RuntimeError):
        rb.add(0, 0.0, frame(1), False, False)
    rb.start_episode(frame(0))
    with pytest.raises(RuntimeError):
        rb.start_episode(frame(1))

@pytest.mark.parametrize("capacity", [9, 40])
def test_replay_buffer_state_dict_round_trip(dqn, capacity):
    """Every array, counter and the sampler's RNG survive torch.save / torch.load: the copy samples what the
    original samples and stays equal to it as both go on (capacity 9: wrapped; 40: partly filled)."""
    rng = np.random.default_rng(5)
    rb = dqn.ReplayBuffer(capacity, (2,), n_step=3, gamma=0.9, rng=np.random.default_rng(1))
    rec = Recorder(rb)
    rec.start()
    for _ in range(25):
        rec.step(float(rng.integers(-1, 2)), terminated=rng.random() < 0.1)
        if rec.episodes[-1]["ended"]:
            rec.start()
    rb.sample(4)  # the sampler's RNG has moved
    buffer = io.BytesIO()
    torch.save(rb.state_dict(), buffer)
    buffer.seek(0)
    copy_ = dqn.ReplayBuffer(capacity, (2,), n_step=3, gamma=0.9, rng=np.random.default_rng(99))
    copy_.start_episode(frame(7))  # whatever it held before is replaced
    copy_.load_state_dict(torch.load(buffer, weights_only=False))
    for name in dqn.ReplayBuffer.ARRAYS:
        assert np.array_equal(getattr(copy_, name), getattr(rb, name)), name
    assert (copy_.frames_written, copy_.in_episode) == (rb.frames_written, rb.in_episode)
    for step in range(12):  # the same steps into both: the same samples
        if step:
            for memory in (rb, copy_):
                if memory.in_episode:
                    memory.add(step % 4, 0.5, frame(500 + step), step % 5 == 0, False)
                else:
                    memory.start_episode(frame(600 + step))
        a, b = rb.sample(8), copy_.sample(8)
        for x, y in zip(a, b):
            assert np.array_equal(x, y)
    with pytest.raises(ValueError, match="capacity"):
        dqn.ReplayBuffer(capacity + 1, (2,), 3, 0.9, np.random.default_rng(0)).load_state_dict(rb.state_dict())


# ----------------------------------------------------------------------------------------------------------
# Schedules and metrics
# ----------------------------------------------------------------------------------------------------------
def test_epsilon_schedule(dqn):
    values = [dqn.linear_schedule(1.0, 0.1, 1_000_000, t) for t in (0, 250_000, 500_000, 1_000_000, 3_000_000)]
    assert values == pytest.approx([1.0, 0.775, 0.55, 0.1, 0.1])


def test_an_evaluation_at_a_switch_belongs_to_the_segment_before_it(dqn):
    assert [dqn.segment_of(s, 200, 4) for s in (1, 199, 200, 201, 400, 401, 800, 1000)] == [0, 0, 0, 1, 1, 2, 3, 3]


HISTORY = dict(  # segments of 200 steps; evaluations at 200, 400, ... are the last of the segment before
    eval_steps=[100, 200, 300, 400, 500, 600, 700, 800],
    eval_returns=[1.0, 1.0, -1.0, 1.0, 1.0, 1.0, 0.5, 1.0],
    eval_lengths=[3000, 900, 800, 1200, 1500, 999, 500, 4000],
    eval_episodes=[1, 1, 1, 1, 1, 0, 2, 1])


def test_steps_to_threshold_needs_the_right_box(dqn):
    # segment 0: 200 is its own (not 0 steps into segment 1); segment 1: 300 is short but reached the wrong
    # box (return -1), 400 is too long; segment 2: 600 completed no episode; segment 3: 700 -> 100
    assert dqn.steps_to_threshold(HISTORY, 200, 4, 800, 1000) == [200, None, None, 100]


def test_steps_to_threshold_length_only_is_the_papers_figure(dqn):
    assert dqn.steps_to_threshold(HISTORY, 200, 4, 800, 1000, length_only=True) == [200, 100, None, 100]


def test_steps_to_threshold_has_an_entry_per_segment_that_ran(dqn):
    ran = {key: values[:5] for key, values in HISTORY.items()}  # stopped at step 500, in segment 2
    assert dqn.steps_to_threshold(ran, 200, 4, 500, 1000, length_only=True) == [200, 100, None]
    assert dqn.steps_to_threshold(ran, 200, 4, 400, 1000) == [200, None]
    assert dqn.steps_to_threshold({key: [] for key in HISTORY}, 200, 4, 0, 1000) == []
    assert dqn.steps_to_threshold(HISTORY, 200, 1, 800, 1000) == [200]  # one task: one segment, however long


def test_progress_line_uses_the_rate_of_the_current_phase(dqn):
    progress = dqn.Progress(total=10_000, learning_starts=1000, step=0)
    t0 = progress.last
    line = progress.line(500, None, t0 + 1)  # random actions at 500 steps/s
    assert "SPS 500 learning starts in 0:00:01 " in line and line.endswith("last episodic return -")
    assert "nan" not in line
    progress.line(1000, -1.0, t0 + 2)
    assert "SPS - ETA -" in progress.line(1100, -1.0, t0 + 12)  # learning: its rate is not known yet
    line = progress.line(1200, 1.0, t0 + 22)  # 10 steps/s: 8800 steps left, 0:14:40
    assert line == "1200/10000 (12.0%) recent SPS 10 ETA 0:14:40 last episodic return 1.0"


# ----------------------------------------------------------------------------------------------------------
# Updates against hand computations (tiny networks, batches of tensors)
# ----------------------------------------------------------------------------------------------------------
OBS, ACTIONS, B = (8, 8, 3), 4, 32


def tiny_batch(module, seed):
    g = torch.Generator().manual_seed(seed)

    def pixels():
        return torch.randint(0, 256, (B, *OBS), generator=g, dtype=torch.uint8)

    discounts = torch.tensor([0.9, 0.0, 0.81, 0.729] * (B // 4))  # some terminal windows: no bootstrap
    return module.Batch(pixels(), torch.randint(0, ACTIONS, (B,), generator=g), torch.randn(B, generator=g), pixels(),
                        torch.randn(B, generator=g), pixels(), discounts)


def perturbed(net, seed):
    """A copy of `net` with other weights, so that its argmax differs from the online network's."""
    target = copy.deepcopy(net)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in sf_side(target):  # a recall's gain stays 0
            p.add_(torch.randn(p.shape, generator=g) * 0.3)
    return target


def tiny_q(module):
    torch.manual_seed(0)
    return module.QNetwork(OBS, ACTIONS, 8, 16, 2)


def tiny_sf(module):
    torch.manual_seed(0)
    net = with_recall(module, module.SFNetwork(OBS, ACTIONS, 8, 16), 8)
    return net, nn.Parameter(F.normalize(torch.rand(8), dim=0))


def encoder_by_hand(encoder, x):
    """ReLU(Linear(flatten(4 x ReLU(conv 3x3, strides 2, 1, 1, 1, padding 1)))) on pixels / 255, uint8 (B, H, W, C)
    in, from the modules' parameters."""
    h = x.permute(0, 3, 1, 2).float() / 255.0
    convs = [m for m in encoder.conv if isinstance(m, nn.Conv2d)]
    assert len(convs) == 4
    for conv, stride in zip(convs, (2, 1, 1, 1)):
        h = F.relu(F.conv2d(h, conv.weight, conv.bias, stride=stride, padding=1))
    return layers_by_hand(encoder.fc, ("linear", "relu"), h.flatten(1))


def q_by_hand(net, x):
    """tiny_q's Q(s, .): the encoder, 2 x (Linear -> ReLU), Linear(|A|)."""
    return layers_by_hand(net.head, ("linear", "relu") * 2 + ("linear",), encoder_by_hand(net.encoder, x))


def psi_by_hand(net, x, w):
    """psi(s, ., w) = L2 relu(L1 [rep(s), w]), (B, |A|, d) (the cross-attention recall left out: gain 0 adds
    nothing)."""
    rep = encoder_by_hand(net.encoder, x)
    psi = layers_by_hand(net.sf_head, ("linear", "relu", "linear"), torch.cat([rep, w.expand(len(rep), -1)], 1))
    return psi.view(len(x), ACTIONS, -1)


@pytest.mark.parametrize("name", DQN_FAMILY + DQN_SF_FAMILY)
def test_the_networks_compute_their_layers_in_the_documented_order(name):
    """Every four-rooms Q and SF network on random pixels against its layers applied by hand in their order."""
    module = load_script(name)
    data = tiny_batch(module, 0)
    with torch.no_grad():
        if name in DQN_FAMILY:
            q = tiny_q(module)
            torch.testing.assert_close(q.encoder(data.observations), encoder_by_hand(q.encoder, data.observations))
            torch.testing.assert_close(q(data.observations), q_by_hand(q, data.observations))
        else:
            net, w = tiny_sf(module)
            torch.testing.assert_close(net.sf(data.observations, w), psi_by_hand(net, data.observations, w))
            torch.testing.assert_close(net(data.observations, w), psi_by_hand(net, data.observations, w) @ w)
            torch.testing.assert_close(net.features(data.observations),
                                       F.normalize(encoder_by_hand(net.encoder, data.observations), dim=1))


def check_double_q(target, online_q, target_q, data):
    """target == R + gamma^k Q_target(s_{t+k}, argmax_a Q(s_{t+k}, a)), which a plain max target is not."""
    picked = target_q.gather(1, online_q.argmax(1, keepdim=True)).squeeze(1)
    double_q = data.returns + data.discounts * picked
    plain_max = data.returns + data.discounts * target_q.max(1).values
    assert (double_q - plain_max).abs().max() > 1e-3, "the test cannot tell double Q from a plain max"
    torch.testing.assert_close(target, double_q)


def test_dqn_td_target_is_double_q(dqn_like):
    dqn = dqn_like
    q = tiny_q(dqn)
    target_network, data = perturbed(q, 1), tiny_batch(dqn, 2)
    with torch.no_grad():
        online_q, target_q = (q_by_hand(net, data.bootstrap_observations) for net in (q, target_network))
    check_double_q(dqn.td_target(data, q, target_network), online_q, target_q, data)


def test_dqn_sf_td_target_is_double_q_through_psi_w(dqn_sf_like):
    dqn_sf = dqn_sf_like
    net, w = tiny_sf(dqn_sf)
    target_network, data = perturbed(net, 1), tiny_batch(dqn_sf, 2)
    with torch.no_grad():
        online_q, target_q = (psi_by_hand(n, data.bootstrap_observations, w) @ w for n in (net, target_network))
    check_double_q(dqn_sf.td_target(data, net, target_network, w.detach()), online_q, target_q, data)


def test_update_q_takes_one_step_on_half_the_squared_td_error(dqn_like):
    """loss = 0.5 mean (y - Q(s_t, a_t))^2 (Eq. 6's convention, also what is logged); with plain SGD the step
    is -lr times the hand gradient of that loss."""
    dqn = dqn_like
    q, data, y = tiny_q(dqn), tiny_batch(dqn, 3), torch.randn(B)
    hand = copy.deepcopy(q)
    chosen = q_by_hand(hand, data.observations)[torch.arange(B), data.actions]
    hand_loss = 0.5 * ((y - chosen) ** 2).mean()
    grads = torch.autograd.grad(hand_loss, list(hand.parameters()))
    before = [p.detach().clone() for p in q.parameters()]
    old_val, td_loss = dqn.update_q(data, y, q, torch.optim.SGD(q.parameters(), lr=0.1), *as_base(dqn, "update_q", q))
    torch.testing.assert_close(td_loss, hand_loss.detach())
    torch.testing.assert_close(old_val, chosen.detach())
    for p, p0, g in zip(q.parameters(), before, grads):
        torch.testing.assert_close(p.detach(), p0 - 0.1 * g)


def test_sf_losses_train_only_their_own_parameters(dqn_sf_like):
    """Every gradient that reaches a parameter, recorded by hooks: the SF network gets L_psi's (once; none from
    L_w, whose phi_bar is a stop-gradient) and w gets L_w's (once; none from L_psi, where w is a constant)."""
    dqn_sf = dqn_sf_like
    net, w = tiny_sf(dqn_sf)
    data, y = tiny_batch(dqn_sf, 4), torch.randn(B)
    hand = copy.deepcopy(net)
    chosen = (psi_by_hand(hand, data.observations, w.detach()) @ w.detach())[torch.arange(B), data.actions]
    psi_grads = torch.autograd.grad(0.5 * ((y - chosen) ** 2).mean(), sf_side(hand))
    seen = collections.defaultdict(list)
    named = [(n, p) for n, p in net.named_parameters() if not n.startswith("recall.")]
    for name, p in [*named, ("w", w)]:
        p.register_hook(lambda g, name=name: seen[name].append(g.clone()))
    w0 = w.detach().clone()

    dqn_sf.update_sf(data, y, net, w, torch.optim.SGD(sf_side(net), lr=0.1), *as_base(dqn_sf, "update_sf", net))
    reward_loss = dqn_sf.update_w(data, net, w, torch.optim.SGD([w], lr=0.1))

    for (name, _), g in zip(named, psi_grads):
        assert len(seen[name]) == 1, f"{name} got {len(seen[name])} gradients (L_w leaks into phi?)"
        torch.testing.assert_close(seen[name][0], g)
    with torch.no_grad():  # L_w on the features of the network after its own step, w before its step
        phi = F.normalize(encoder_by_hand(net.encoder, data.next_observations), dim=1)
        error = data.rewards - phi @ w0
    assert len(seen["w"]) == 1, f"w got {len(seen['w'])} gradients (L_psi leaks into w?)"
    torch.testing.assert_close(seen["w"][0], -(error[:, None] * phi).mean(0))
    torch.testing.assert_close(reward_loss, 0.5 * (error**2).mean())
    torch.testing.assert_close(w.detach(), w0 + 0.1 * (error[:, None] * phi).mean(0))


def chain_tensors(consolidation):
    """Every tensor of a consolidation's state, whatever its keys are called."""
    return [v for _, v in sorted(consolidation.state_dict().items()) if torch.is_tensor(v)]


@pytest.mark.parametrize("name", ["dqn_sc", "dqn_sf_sc"])
def test_sc_consolidation_step_comes_right_after_the_optimizer_step(name):
    """The script's update on one net against a hand sequence on a clone (Adam step, then the consolidation
    step, Algorithm 1; for SF, L_w after both): the same live parameters and the same chain after 3 updates.
    Consolidating before the gradient step gives other numbers."""
    module = load_script(name)
    sf = "sf" in name
    nets = [tiny_sf(module) if sf else (tiny_q(module), None) for _ in range(2)]
    state = []
    for net, w in nets:
        optimizers = [torch.optim.Adam(net.parameters(), lr=1e-2)] + ([torch.optim.Adam([w], lr=1e-2)] if sf else [])
        state.append((net, w, optimizers, Consolidation(list(net.parameters()), 4)))
    (net, w, (opt, *w_opt), cons), (hand, hand_w, (hand_opt, *hand_w_opt), hand_cons) = state
    for step in range(3):
        data, y = tiny_batch(module, 10 + step), torch.randn(B)
        if sf:
            module.update_sf(data, y, net, w, opt, cons)
            module.update_w(data, net, w, w_opt[0])
        else:
            module.update_q(data, y, net, opt, cons)
        chosen = (hand(data.observations, hand_w.detach()) if sf else hand(data.observations))
        loss = 0.5 * F.mse_loss(chosen[torch.arange(B), data.actions], y)
        hand_opt.zero_grad()
        loss.backward()
        hand_opt.step()
        hand_cons.step()
        if sf:
            with torch.no_grad():
                phi = F.normalize(hand.encoder(data.next_observations), dim=1)
            reward_loss = 0.5 * ((data.rewards - phi @ hand_w) ** 2).mean()
            hand_w_opt[0].zero_grad()
            reward_loss.backward()
            hand_w_opt[0].step()
    for p, q in zip(net.parameters(), hand.parameters()):
        torch.testing.assert_close(p, q)
    for a, b in zip(chain_tensors(cons), chain_tensors(hand_cons)):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(cons.distances(), hand_cons.distances())
    assert hand_cons.distances().max() > 0  # the chain has moved: the comparison means something


# ----------------------------------------------------------------------------------------------------------
# Arguments
# ----------------------------------------------------------------------------------------------------------
def tiny_args(module, **changes):
    tiny = dict(total_timesteps=400, steps_per_task=200, learning_starts=50, train_frequency=2, batch_size=8,
                buffer_size=1000, eval_frequency=200, eval_steps=50, obs_size=16)
    return module.Args(**{**tiny, **changes})


@pytest.mark.parametrize("name", SCRIPTS)
def test_validate_refuses_what_cannot_work(name):
    module = load_script(name)
    module.validate(tiny_args(module))
    bad = [(dict(batch_size=2000), "--batch-size .* <= --buffer-size"), (dict(checkpoint_frequency=-1), "checkpoint"),
           (dict(tasks=(1, 3)), "--tasks"), (dict(tasks=()), "--tasks"), (dict(learning_starts=5), "learning-starts"),
           (dict(learning_starts=400), "learning-starts"), (dict(env_id="cheetah"), "four rooms only"),
           (dict(buffer_size=8, batch_size=8), "buffer-size"), (dict(eval_steps=0), "eval-steps"),
           (dict(end_e=0.5, start_e=0.2), "epsilon"), (dict(obs_size=4), "obs-size")]
    bad += [(dict(hidden_layers=-1), "hidden-layers")] if hasattr(module.Args, "hidden_layers") else []
    bad += [(dict(num_consolidation_variables=1), "consolidation")] if name.endswith("_sc") else []
    bad += [(dict(track=True), "pip install wandb")] if importlib.util.find_spec("wandb") is None else []
    for changes, message in bad:
        with pytest.raises(ValueError, match=message):
            module.validate(tiny_args(module, **changes))


@pytest.mark.parametrize("name", SCRIPTS)
def test_drift_and_severity_choices_are_in_the_type(name):
    hints = typing.get_type_hints(load_script(name).Args)
    assert typing.get_args(hints["drift"]) == envs.DRIFTS
    assert typing.get_args(hints["severity"]) == tuple(envs.SEVERITIES)


@pytest.mark.parametrize("name", SCRIPTS)
def test_wandb_is_imported_only_when_tracking(name):
    source = inspect.getsource(load_script(name))
    lines = [i for i, line in enumerate(source.splitlines()) if "import wandb" in line]
    assert len(lines) == 1 and source.splitlines()[lines[0] - 1].strip() == "if args.track:"
    assert "wandb" not in sys.modules or importlib.util.find_spec("wandb") is not None


def test_sibling_update_functions_gain_only_the_consolidation(dqn, dqn_sf):
    for base, method, update in ((dqn, "dqn_sc", "update_q"), (dqn_sf, "dqn_sf_sc", "update_sf")):
        ours, theirs = inspect.signature(getattr(base, update)), inspect.signature(getattr(load_script(method), update))
        assert list(theirs.parameters) == [*ours.parameters, "consolidation"]


# ----------------------------------------------------------------------------------------------------------
# The scripts, run as a user runs them
# ----------------------------------------------------------------------------------------------------------
def flags(**changes):
    """A tiny run's flags (small networks too: the paper's widths are built in the paper-size test)."""
    options = {"total-timesteps": 400, "steps-per-task": 200, "learning-starts": 50, "train-frequency": 2,
               "batch-size": 8, "buffer-size": 1000, "eval-frequency": 200, "eval-steps": 50, "obs-size": 16,
               "feature-dim": 16, "hidden-dim": 32, **{key.replace("_", "-"): value for key, value in changes.items()}}
    return [item for key, value in options.items() for item in (f"--{key}", str(value))] + ["--no-progress"]


TINY = flags()  # 175 updates: losses are logged every 100
# episodes of at most 50 steps, so that checkpoints (at the first episode end after every 100 steps) come often;
# an evaluation every 100 steps, so that even the first checkpoint comes after one; 175 updates, the losses logged
# at the 100th (step 250), after the checkpoints the resume tests resume from
RESUMABLE = flags(total_timesteps=400, steps_per_task=200, max_episode_steps=50, checkpoint_frequency=100,
                  eval_frequency=100, eval_steps=50) + ["--save-model"]
SUMMARY_KEYS = {"status", "error", "final_eval_return", "auc", "sps", "wall_time_s", "global_step", "n_updates",
                "device", "losses", "physics_errors", "args", "eval_steps", "eval_returns", "eval_lengths",
                "eval_episodes", "eval_tasks", "steps_to_threshold", "steps_to_threshold_length"}
NUMBERS = ("final_eval_return", "auc", "global_step", "n_updates", "eval_steps", "eval_returns", "eval_lengths",
           "eval_episodes", "eval_tasks", "steps_to_threshold", "steps_to_threshold_length", "losses")
CURVES = ("losses/td_loss", "losses/reward_loss", "losses/q_values", "sf/w_norm", "consolidation/u9_distance",
          "charts/episodic_return", "drift/value", "eval/episodic_return")
DRIFT_OF = dict(zip(SCRIPTS, ("periodic", "nonperiodic", "ou", "none")))  # test_envs.py checks each drift itself


def expected_tags(name):
    tags = {"charts/episodic_return", "charts/episodic_length", "charts/SPS", "charts/epsilon", "charts/task",
            "losses/td_loss", "losses/q_values", "drift/value", "eval/episodic_return", "eval/episodic_length",
            "eval/auc"}
    if "sf" in name:
        tags |= {"losses/reward_loss", "sf/w_norm"}
    if name.endswith("sc"):
        tags |= {f"consolidation/u{k}_distance" for k in range(2, K + 1)}
    return tags


def finish(process, runs_dir, timeout=300):
    """Wait for a started script; returns (exit status, output, its one run folder)."""
    output, _ = process.communicate(timeout=timeout)
    dirs = run_dirs(runs_dir)
    assert len(dirs) == 1, (dirs, output[-3000:])
    return process.returncode, output, dirs[0]


def side_by_side(runs):
    """Start every run of `runs` ({runs_dir: (script, flags)}) at once; {runs_dir: (status, output, run folder)}."""
    processes = {runs_dir: start_script(script, args, runs_dir) for runs_dir, (script, args) in runs.items()}
    return {runs_dir: finish(process, runs_dir) for runs_dir, process in processes.items()}


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """Each script once, side by side, each under another drift kind."""
    root = tmp_path_factory.mktemp("smoke")
    done = side_by_side({root / name: (name, [*TINY, "--drift", DRIFT_OF[name]]) for name in SCRIPTS})
    return {name: done[root / name] for name in SCRIPTS}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted dqn_sf_sc.py run of RESUMABLE. The resume tests repeat its first part with the same seed
    in another process and must end with its numbers: that is the same-seed check too."""
    root = tmp_path_factory.mktemp("reference")
    status, output, run = side_by_side({root / "a": ("dqn_sf_sc", RESUMABLE)})[root / "a"]
    assert status == 0, output[-3000:]
    return run


def assert_same_numbers(run, other):
    assert_same_run(run, other, NUMBERS, CURVES)


@pytest.mark.slow
@pytest.mark.parametrize("name", SCRIPTS)
def test_smoke_run(name, smoke):
    """Exit 0, the start banner and the last line, every TB scalar and summary key present and finite, the task
    schedule in charts/task, and the evaluation at the switch (step 200) on the task trained before it."""
    status, output, run = smoke[name]
    assert status == 0, output[-3000:]
    assert f"{name}: fourrooms, drift {DRIFT_OF[name]} (severe), seed 1, device cpu, obs 16x16" in output
    assert "Traceback" not in output and "nan" not in output
    result = summary(run)
    assert output.rstrip().splitlines()[-1] == (f"done: final eval return {result['final_eval_return']:.1f}; "
                                                f"summary in {run / 'summary.json'}")
    assert SUMMARY_KEYS <= set(result), SUMMARY_KEYS - set(result)
    assert result["status"] == "ok" and result["error"] is None and result["device"] == "cpu"
    assert result["global_step"] == 400 and result["eval_steps"] == [200, 400] and result["eval_tasks"] == [1, 2]
    assert result["args"]["drift"] == DRIFT_OF[name]
    for key in ("final_eval_return", "auc", "sps", "wall_time_s"):
        assert math.isfinite(result[key]), (key, result[key])
    assert all(map(math.isfinite, result["eval_returns"] + result["eval_lengths"] + list(result["losses"].values())))
    assert set(result["losses"]) == {tag for tag in expected_tags(name) if tag.split("/")[0] in ("losses", "sf",
                                                                                                 "consolidation")}
    assert len(result["steps_to_threshold"]) == len(result["steps_to_threshold_length"]) == 2  # 2 segments ran
    assert not (run / "checkpoint.pt").exists()  # finished: nothing to resume
    tags = scalars(run)
    missing = expected_tags(name) - set(tags)
    assert not missing, f"{name}: missing TB scalars {sorted(missing)}"
    for tag, values in tags.items():
        assert values and all(math.isfinite(v) for _, v in values), tag
    task = dict(tags["charts/task"])
    assert {task[s] for s in task if s <= 200} == {1} and {task[s] for s in task if 200 < s <= 400} == {2}
    slip = [v for _, v in tags["drift/value"]]
    assert all(0 <= p <= 0.45 for p in slip) and (DRIFT_OF[name] != "none" or set(slip) == {0.0})


@pytest.mark.slow
def test_resume_after_sigkill_ends_with_the_same_numbers(reference, tmp_path, monkeypatch, capfd):
    """A run killed (SIGKILL) after its first checkpoint, resumed with --resume, ends exactly as the uninterrupted
    run: eval returns and lengths, steps to threshold, losses, chain distances, and the TensorBoard curves (what
    the killed run logged after its checkpoint is purged)."""
    process = start_script("dqn_sf_sc", RESUMABLE, tmp_path)
    while not run_dirs(tmp_path):
        time.sleep(0.02)
    (run,) = run_dirs(tmp_path)
    wait_for(run / "checkpoint.pt", process)
    process.kill()
    process.communicate()
    assert not (run / "summary.json").exists(), "the run finished before it was killed"
    step = torch.load(run / "checkpoint.pt", weights_only=False)["loop"]["global_step"]
    assert step < 400
    proc, dirs = run_script("dqn_sf_sc", ["--resume", run], tmp_path / "elsewhere")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stderr.splitlines()[0].endswith(f"; run folder {run}; resumed at step {step}")  # the banner
    assert dirs == [] and summary(run)["status"] == "ok"  # the run continues in its own folder
    assert_same_numbers(run, reference)
    capfd.readouterr()
    err = refused_in_process("dqn_sf_sc", ["--resume", run], tmp_path / "again", monkeypatch, capfd)
    assert err.strip().splitlines() == [f"error: --resume {run}: that run has already finished"]


@pytest.mark.slow
def test_ctrl_c_checkpoints_and_exits_130_and_the_run_resumes(reference, tmp_path):
    process = start_script("dqn_sf_sc", RESUMABLE, tmp_path)
    while not run_dirs(tmp_path):
        time.sleep(0.02)
    (run,) = run_dirs(tmp_path)
    wait_for(run / "checkpoint.pt", process)
    process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=120)
    assert process.returncode == 130, output[-3000:]
    assert "Traceback" not in output
    assert "stopping at the end of this step, with a checkpoint of it (Ctrl-C again to stop now)" in output
    step = torch.load(run / "checkpoint.pt", weights_only=False)["loop"]["global_step"]
    assert output.rstrip().splitlines()[-1] == (f"interrupted at step {step}; the checkpoint holds step {step}; "
                                                f"resume with: python algorithms/dqn_sf_sc.py --resume {run}")
    result = summary(run)
    assert result["status"] == "interrupted" and result["global_step"] == step < 400
    assert len(result["steps_to_threshold"]) == (1 if step <= 200 else 2)
    proc, _ = run_script("dqn_sf_sc", ["--resume", run], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert_same_numbers(run, reference)


@pytest.mark.slow
def test_save_model_writes_the_live_parameters_only(dqn_sf, reference):
    """dqn_sf_sc.py --save-model: the SF network's parameters and w, about 4 bytes a live parameter (the chain,
    K times as large, is only in checkpoints)."""
    path = reference / "dqn_sf_sc.pt"
    model = torch.load(path, weights_only=True)
    assert set(model) == {"sf_network", "w"}
    live = dqn_sf.SFNetwork((16, 16, 3), 4, 16, 32).state_dict()  # flags(): feature dim 16, hidden 32
    assert {k: v.shape for k, v in model["sf_network"].items()} == {k: v.shape for k, v in live.items()}
    assert model["w"].shape == (16,)
    count = sum(v.numel() for v in live.values()) + 16
    assert count * 4 <= path.stat().st_size < count * 4 * 1.02 + 20_000, (path.stat().st_size, count * 4)


BAD_INPUT = [
    (["--batch-size", "2000"], "error: --batch-size (2000) must be <= --buffer-size (1000)"),
    (["--obs-size", "0"], "error: --obs-size must be >= 8, got 0"),
    (["--total-timesteps", "4e2", "--learning-starts", "4e2"], "error: --learning-starts (400) must be in "
                                                                "[n_step (10), --total-timesteps (400))"),  # an int
    pytest.param(["--cudagraphs"], "error: --cudagraphs needs a CUDA device (and --cuda)",
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")),
]


def refused_in_process(name, argv, runs_dir, monkeypatch, capfd):
    """Run the script's main block in this process (runpy, as `python algorithms/X.py`), which must exit with
    status 2 before any work; returns its stderr."""
    with pytest.raises(SystemExit) as stopped:
        Script(name, monkeypatch).run([*argv, "--runs-dir", runs_dir])
    assert stopped.value.code == 2
    out, err = capfd.readouterr()
    assert out == "" and not runs_dir.exists()
    return err


@pytest.mark.parametrize("extra, message", BAD_INPUT)
def test_bad_input_is_one_line_and_exit_2(extra, message, tmp_path, monkeypatch, capfd):
    err = refused_in_process("dqn_sf_sc", [*TINY, *extra], tmp_path / "runs", monkeypatch, capfd)
    assert err.strip().splitlines() == [message], err


@pytest.mark.slow
def test_bad_input_is_one_line_and_exit_2_as_a_process(tmp_path):
    """As a user runs it: the process's exit status, and nothing else on its stderr (no import noise)."""
    extra, message = BAD_INPUT[0]
    proc, dirs = run_script("dqn_sf_sc", [*TINY, *extra], tmp_path / "runs")
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [message], proc.stderr
    assert dirs == [] and not (tmp_path / "runs").exists()


def test_a_choice_outside_the_type_is_refused_by_tyro(tmp_path, monkeypatch, capfd):
    err = refused_in_process("dqn", ["--drift", "sideways"], tmp_path / "runs", monkeypatch, capfd)
    assert "Traceback" not in err and "sideways" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_track_logs_to_wandb_offline(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    proc, dirs = run_script("dqn", [*TINY, "--track"], tmp_path / "runs")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert len(dirs) == 1 and list((tmp_path / "wandb").glob("offline-run-*"))


@pytest.mark.slow
def test_paper_sizes_on_a_cpu_warn_with_a_rough_duration(tmp_path, monkeypatch, capfd):
    """The warning comes before the first env step: the script's set-up in this process, stopped there."""
    until_the_loop("dqn", [*flags(total_timesteps=60, steps_per_task=60, obs_size=84, batch_size=32,
                                  train_frequency=16, eval_frequency=60, eval_steps=1, feature_dim=128, hidden_dim=256),
                           "--runs-dir", tmp_path], monkeypatch)
    (warning,) = [line for line in capfd.readouterr().err.splitlines() if line.startswith("warning:")]
    assert warning.startswith("warning: paper-scale networks on the CPU: roughly 0:00:")
