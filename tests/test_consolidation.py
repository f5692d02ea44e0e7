"""Tests for consolidation.py (paper Section 4, Eqs. 12-14; docs/consolidation.md)."""
import copy
import functools
import io
import math
import os
import sys

import numpy as np
import pytest
import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from consolidation import Consolidation  # noqa: E402

Paper = functools.partial(Consolidation, chain="paper")  # the tests written for Appendix B's chain


def flat(net):
    return torch.cat([p.detach().reshape(-1) for p in net.parameters()])


class ReferenceChain:
    """Eqs. 12-14 written out per variable, in float64 numpy, on a (K, N) array r (row 0 = u_1)."""

    def __init__(self, r, g12=0.125, c1=2.0, lr=1.0):
        K = r.shape[0]
        self.r = r.astype(np.float64)
        self.g = g12 * 2.0 ** -np.arange(K)[:, None]  # g_{k,k+1}, the last one the leak
        self.eta = lr / (c1 * 2.0 ** np.arange(K)[:, None])  # eta_k = lr dt / C_k
        self.inc = np.empty_like(self.r)

    def step(self):
        r, inc = self.r, self.inc
        flow = self.g[:-1] * (r[1:] - r[:-1])  # g_{k,k+1} (u_{k+1} - u_k), k = 1..K-1, from the old values
        inc[:-1] = flow  # into u_k from u_{k+1}
        inc[-1] = -self.g[-1] * r[-1]  # the leak g_{K,K+1} (0 - u_K), Eq. 14
        inc[1:] -= flow  # out of u_{k+1} into u_k
        r += self.eta * inc


def test_step_matches_hand_computed_euler_step_k3():
    # C = (2, 4, 8), g = (0.125, 0.0625, 0.03125), eta = (0.5, 0.25, 0.125); u_1 = the live param [1, 0].
    p = torch.tensor([1.0, 0.0])
    c = Paper([p], num_variables=3)
    c.hidden[0] = torch.tensor([0.0, 2.0])  # u_2
    c.hidden[1] = torch.tensor([4.0, -8.0])  # u_3
    c.step()
    # column 0, (u1, u2, u3) = (1, 0, 4):
    #   Eq. 12: 1 + 0.5*0.125*(0 - 1)                          = 0.9375
    #   Eq. 13: 0 + 0.25*(0.125*(1 - 0) + 0.0625*(4 - 0))     = 0.09375
    #   Eq. 14: 4 + 0.125*(0.0625*(0 - 4) - 0.03125*4)         = 3.953125
    # column 1, (u1, u2, u3) = (0, 2, -8):
    #   Eq. 12: 0 + 0.0625*2 = 0.125;  Eq. 13: 2 + 0.25*(0.125*(-2) + 0.0625*(-10)) = 1.78125
    #   Eq. 14: -8 + 0.125*(0.0625*10 + 0.03125*8) = -7.890625
    expected = torch.tensor([[0.9375, 0.125], [0.09375, 1.78125], [3.953125, -7.890625]], dtype=torch.float64)
    assert c.rows().dtype == torch.float64 and torch.equal(c.rows(), expected)
    assert p.dtype == torch.float32 and torch.equal(p, expected[0].float())  # u_1^{t+1} in the live param


def test_no_backflow_leaves_u1_to_its_gradient_and_moves_u2_to_uK_as_before():
    # The K = 3 example above with backflow=False: row 0 of L is zero, so Eq. 12 loses its pull of u_2 on u_1;
    # u_2 (forward flow from u_1, backflow from u_3) and u_3 (leak) take the same values as with backflow.
    p = torch.tensor([1.0, 0.0])
    c = Paper([p], num_variables=3, backflow=False)
    c.hidden[0] = torch.tensor([0.0, 2.0])  # u_2
    c.hidden[1] = torch.tensor([4.0, -8.0])  # u_3
    c.step()
    # column 0, (1, 0, 4): u_1 stays 1 (not 0.9375); Eq. 13: 0.09375; Eq. 14: 3.953125
    # column 1, (0, 2, -8): u_1 stays 0 (not 0.125); Eq. 13: 1.78125; Eq. 14: -7.890625
    expected = torch.tensor([[1.0, 0.0], [0.09375, 1.78125], [3.953125, -7.890625]], dtype=torch.float64)
    assert torch.equal(c.rows(), expected) and torch.equal(p, expected[0].float())
    assert torch.equal(c.L[0], torch.zeros(3, dtype=torch.float64))
    assert torch.equal(c.L[1:], Paper([torch.zeros(2)], num_variables=3).L[1:])  # rows 2..K unchanged
    p.add_(0.5)  # a gradient step of u_1: the chain step keeps it bitwise, the slow rows follow it
    c.step()
    assert torch.equal(p, torch.tensor([1.5, 0.5])) and c.hidden[0, 0] > 0.09375


def test_matrix_is_tridiagonal_with_paper_rates_and_lr_scaling():
    c = Paper([torch.zeros(2)], num_variables=3)
    assert torch.equal(c.C, torch.tensor([2.0, 4.0, 8.0], dtype=torch.float64))
    assert torch.equal(c.g, torch.tensor([0.125, 0.0625, 0.03125], dtype=torch.float64))
    expected_L = torch.tensor([
        [-0.0625, 0.0625, 0.0],  # eta_1 g_12, no k-1 term
        [0.03125, -0.046875, 0.015625],  # eta_2 g_12, -(eta_2 g_12 + eta_2 g_23), eta_2 g_23
        [0.0, 0.0078125, -0.01171875],  # eta_3 g_23, -(eta_3 g_23 + eta_3 g_34 leak)
    ], dtype=torch.float64)
    assert c.L.dtype == c.matrix.dtype == torch.float64  # the step runs in float64 whatever the params' dtype
    assert torch.equal(c.L, expected_L)
    assert torch.equal(c.matrix, torch.eye(3, dtype=torch.float64) + expected_L)
    half = Paper([torch.zeros(2)], num_variables=3, lr=0.5)
    assert torch.equal(half.L, 0.5 * expected_L)

    c9 = Paper([torch.zeros(1)], num_variables=9)
    M = c9.matrix
    zeros = torch.zeros(9, 9, dtype=torch.float64)
    assert torch.equal(torch.triu(M, 2), zeros) and torch.equal(torch.tril(M, -2), zeros)
    # rows of L sum to 0 (pure exchange) except the last, which loses eta_K g_{K,K+1} = (1/512)(0.125/256)
    row_sums = c9.L.sum(1)
    assert torch.allclose(row_sums[:-1], torch.zeros(8, dtype=torch.float64), rtol=0, atol=1e-15)
    assert row_sums[-1].item() == pytest.approx(-(1 / 512) * (0.125 / 256), rel=1e-12)


def test_100k_steps_at_k9_match_an_exact_float64_chain():
    """In fp32 the slow rows' pulls (coefficient ~2e-6 at K = 9) round away. 64 fp32 weights of size ~0.05, u_1
    pushed by a random step of ~1e-4 every step (as an optimizer does); the same steps drive a float64 chain
    written out from Eqs. 12-14. Every row's cumulative change must match it to 0.1 % (measured: <= 2.4e-5,
    u_1's own fp32 rounding; with the whole chain in fp32, u_1..u_8 were 1.5-7 % off)."""
    K, N, T = 9, 64, 100_000
    gen = torch.Generator().manual_seed(0)
    w0 = torch.rand(N, generator=gen) * 0.2 - 0.1
    pushes = torch.randn(T, N, generator=gen) * 1e-4
    p = w0.clone()
    c = Paper([p], num_variables=K)
    ref = ReferenceChain(np.tile(w0.numpy(), (K, 1)))
    start, ref_start = c.rows().numpy(), ref.r.copy()
    for push, push64 in zip(pushes.unbind(), pushes.double().numpy()):
        p.add_(push)  # the optimizer's in-place fp32 step of u_1
        c.step()
        ref.r[0] += push64
        ref.step()
    change, ref_change = c.rows().numpy() - start, ref.r - ref_start
    assert np.abs(ref.r).max() < 0.2  # weight-like values throughout
    assert (np.linalg.norm(ref_change, axis=1) > 1e-4).all()  # every row did move
    rel_err = np.linalg.norm(change - ref_change, axis=1) / np.linalg.norm(ref_change, axis=1)
    assert (rel_err < 1e-3).all(), rel_err


def test_slow_rows_keep_sub_fp32_ulp_pulls():
    # 100 steps at K = 9: u_7 and u_8 move by less than half an fp32 ulp of their weight per step; their
    # changes must still add up (the whole chain in fp32 left them exactly where they started).
    K = 9
    gen = torch.Generator().manual_seed(1)
    w0 = torch.rand(64, generator=gen) * 0.2 - 0.1
    p = w0.clone()
    c = Paper([p], num_variables=K)
    ref = ReferenceChain(np.tile(w0.numpy(), (K, 1)))
    start, ref_start = c.rows().numpy(), ref.r.copy()
    for _ in range(100):
        push = torch.randn(64, generator=gen) * 1e-3
        p.add_(push)
        c.step()
        ref.r[0] += push.double().numpy()
        ref.step()
    change, ref_change = c.rows().numpy() - start, ref.r - ref_start
    half_ulp = np.spacing(np.abs(w0.numpy())).astype(np.float64) / 2
    assert (np.abs(ref_change[6:8]) / 100 < half_ulp).all()  # tiny changes per step ...
    rel_err = np.linalg.norm(change - ref_change, axis=1) / np.linalg.norm(ref_change, axis=1)
    assert (rel_err < 1e-3).all(), rel_err  # ... kept all the same


def test_exact_false_is_the_all_fp32_chain():
    # exact=False: u_2..u_K in the params' dtype, bitwise the fp32 (K, N) step U <- U + L U of before, which
    # leaves u_7 and u_8 where they started in the 100-step run above
    K = 9
    gen = torch.Generator().manual_seed(1)
    w0 = torch.rand(64, generator=gen) * 0.2 - 0.1
    p = w0.clone()
    c = Paper([p], num_variables=K, exact=False)
    assert c.hidden.dtype == torch.float32 and c.rows().dtype == c.distances().dtype == torch.float64
    U = w0.expand(K, -1).clone()  # the old all-fp32 block, row 0 = u_1
    diag, lower, upper = (torch.diagonal(c.L, d).float()[:, None] for d in (0, -1, 1))
    for _ in range(100):
        push = torch.randn(64, generator=gen) * 1e-3
        p.add_(push)
        c.step()
        U[0].add_(push)
        LU = U * diag
        LU[1:] += U[:-1] * lower
        LU[:-1] += U[1:] * upper
        U += LU
    assert torch.equal(c.rows(), U.double()) and torch.equal(p, U[0])
    assert torch.equal(c.hidden[5:7], w0.expand(2, -1))  # u_7, u_8: every pull rounded away


@pytest.mark.parametrize("opt_name", ["sgd", "adam"])
@pytest.mark.parametrize("optimizer_first", [False, True])
def test_gradient_step_on_live_params_is_seen_as_u1_half(opt_name, optimizer_first):
    torch.manual_seed(0)
    net = nn.Linear(3, 2)
    make_opt = (lambda: torch.optim.SGD(net.parameters(), lr=0.1)) if opt_name == "sgd" else (
        lambda: torch.optim.Adam(net.parameters(), lr=0.01))
    if optimizer_first:
        opt = make_opt()
        c = Paper(list(net.parameters()), num_variables=4)
    else:
        c = Paper(list(net.parameters()), num_variables=4)
        opt = make_opt()
    x, y = torch.randn(16, 3), torch.randn(16, 2)
    for _ in range(3):
        before = c.rows()
        opt.zero_grad()
        ((net(x) - y) ** 2).mean().backward()
        opt.step()
        u1_half = flat(net)
        assert not torch.equal(u1_half.double(), before[0])  # the optimizer moved u_1 ...
        assert torch.equal(c.live, u1_half) and torch.equal(c.rows()[0], u1_half.double())  # ... in place
        assert torch.equal(c.rows()[1:], before[1:])
        expected = c.matrix @ torch.cat([u1_half.double()[None], before[1:]])
        c.step()
        torch.testing.assert_close(c.hidden, expected[1:], rtol=1e-15, atol=1e-15)  # float64 rows
        torch.testing.assert_close(flat(net), expected[0].float(), rtol=0, atol=0)  # u_1^{t+1}, rounded once


def test_step_input_reaches_slower_variables_later_and_smaller():
    K = 6
    p = torch.zeros(1)
    c = Paper([p], num_variables=K)
    hist = []
    for _ in range(1500):
        p.fill_(1.0)  # hold u_1^{t+1/2} = 1 (a step input), everything else starts at 0
        c.step()
        hist.append(c.rows()[:, 0])
    hist = torch.stack(hist)  # (T, K)
    assert (hist[:, :-1] >= hist[:, 1:]).all()  # at every time, slower variables are smaller
    first = [int((hist[:, k] > 1e-3).nonzero()[0]) for k in range(K)]
    assert all(a < b for a, b in zip(first[1:], first[2:])), first  # u_2 .. u_K cross 1e-3 strictly later


def test_step_input_steady_state_k3():
    # held u_1 = 1: steady flow J through g_12, g_23 and the leak g_34: u_k = J sum_{j>=k} 1/g_j,
    # 1/g = (8, 16, 32) -> u_2 = 48/56 = 6/7, u_3 = 32/56 = 4/7.
    p = torch.zeros(1, dtype=torch.float64)
    c = Paper([p], num_variables=3)
    for _ in range(8000):
        p.fill_(1.0)
        c.step()
    assert c.hidden[0, 0].item() == pytest.approx(6 / 7, abs=1e-6)
    assert c.hidden[1, 0].item() == pytest.approx(4 / 7, abs=1e-6)


def test_leak_drains_the_chain_monotonically():
    p = torch.ones(1)
    c = Paper([p], num_variables=3)  # all variables start at 1, nothing drives u_1
    totals = []
    for _ in range(5000):
        c.step()
        totals.append(float(c.C @ c.rows()[:, 0]))
    assert all(a > b for a, b in zip(totals, totals[1:]))
    assert c.hidden[-1, 0].item() < 1e-3 and c.rows().abs().max().item() < 1e-3


def test_only_the_leak_changes_the_capacity_weighted_total():
    # sum_k C_k u_k changes by exactly -lr * g_{K,K+1} u_K * dt per step (interior flows cancel).
    torch.manual_seed(0)
    for K, lr in ((3, 1.0), (9, 1.0), (9, 0.5)):
        p = torch.randn(5, dtype=torch.float64)
        c = Paper([p], num_variables=K, lr=lr)
        c.hidden[:] = torch.randn(K - 1, 5, dtype=torch.float64)
        for _ in range(10):
            total_before, uK = c.C @ c.rows(), c.hidden[-1].clone()
            c.step()
            assert torch.allclose(c.C @ c.rows() - total_before, -lr * c.g[-1] * uK, rtol=0, atol=1e-12)


@pytest.mark.parametrize("exact", [True, False])
def test_state_dict_round_trip_is_bitwise_and_restores_the_live_params(exact):
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
    c = Paper(list(net.parameters()), num_variables=6, exact=exact)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    for _ in range(5):
        opt.zero_grad()
        net(torch.randn(8, 3)).pow(2).sum().backward()
        opt.step()
        c.step()
    sd = c.state_dict()
    assert set(sd) == {"u", "num_variables", "g12", "c1", "lr", "update_step", "chain", "scaling", "recall_mask",
                       "clip"}
    assert sd["u"].dtype == torch.float64 and sd["u"].shape == (6, 26)
    assert torch.equal(sd["u"][0], flat(net).double())  # row 0: the live params, exactly
    if exact:  # the hidden rows use float64's extra bits
        assert not torch.equal(sd["u"][1:], sd["u"][1:].float().double())
    buf = io.BytesIO()
    torch.save(sd, buf)
    buf.seek(0)
    c.step()  # the saved state is a snapshot, not a view of the live chain
    assert not torch.equal(sd["u"], c.rows())

    net2 = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
    c2 = Paper(list(net2.parameters()), num_variables=6, exact=exact)
    assert not torch.equal(flat(net2), flat(net))
    c2.load_state_dict(torch.load(buf, weights_only=True))
    assert torch.equal(c2.rows(), sd["u"])  # bitwise, hidden rows included
    assert torch.equal(c2.state_dict()["u"], sd["u"])
    assert torch.equal(flat(net2), sd["u"][0].float())  # live params restored from u_1
    c2.step()  # and still linked: the step moves the live params
    assert not torch.equal(flat(net2), sd["u"][0].float())
    with pytest.raises(ValueError):
        Paper([torch.zeros(3)], num_variables=3).load_state_dict(sd)


def test_net_state_dict_holds_only_the_live_params():
    # torch.save stores a view's whole storage: the live params must not be views into the (K, N) chain
    net = nn.Sequential(nn.Linear(64, 64), nn.Linear(64, 64))
    c = Paper(list(net.parameters()), num_variables=9)
    c.step()
    nbytes = 4 * c.live.numel()
    buf = io.BytesIO()
    torch.save(net.state_dict(), buf)
    assert nbytes < len(buf.getvalue()) < nbytes + 8192  # the chain would be 9 x 2 x as much
    for p in net.parameters():
        assert p.untyped_storage().data_ptr() == c.live.untyped_storage().data_ptr()
        assert p.untyped_storage().nbytes() == nbytes


def test_net_load_state_dict_and_deepcopy_keep_working():
    torch.manual_seed(0)
    net, other = nn.Linear(3, 2), nn.Linear(3, 2)
    c = Paper(list(net.parameters()), num_variables=3)
    net.load_state_dict(other.state_dict())  # in-place copy into the views
    assert torch.equal(c.live, flat(other)) and torch.equal(c.rows()[0], flat(other).double())
    target = copy.deepcopy(net)  # a target net gets its own storage
    c.hidden[:] = 0.0
    c.step()
    assert torch.equal(flat(target), flat(other)) and not torch.equal(flat(net), flat(other))
    net.double()  # re-points .data: the link is cut, step must refuse rather than silently drift
    with pytest.raises(RuntimeError):
        c.step()


@pytest.mark.parametrize("K", [3, 6, 9])
def test_shapes(K):
    net = nn.Linear(4, 3)
    c = Paper(list(net.parameters()), num_variables=K)
    assert c.rows().shape == (K, 15) and c.rows().dtype == torch.float64
    assert c.hidden.shape == (K - 1, 15) and c.hidden.dtype == torch.float64
    assert c.live.shape == (15,) and c.live.dtype == torch.float32
    assert c.matrix.shape == (K, K) and c.C.shape == (K,) and c.g.shape == (K,)
    assert c.distances().shape == (K - 1,) and c.distances().dtype == torch.float64
    assert torch.equal(c.distances(), torch.zeros(K - 1, dtype=torch.float64))  # hidden rows start at the init
    with torch.no_grad():
        net.bias += 1.0
    torch.testing.assert_close(c.distances(), torch.full((K - 1,), 3**0.5, dtype=torch.float64))
    u = c.rows()
    u[1:] = 5.0  # rows() is a copy
    assert torch.equal(c.hidden, c.rows()[1:]) and not torch.equal(c.hidden, u[1:])


@pytest.mark.parametrize("kwargs", [dict(num_variables=1), dict(num_variables=0), dict(num_variables=2.5),
                                    dict(g12=0.0), dict(g12=-0.1), dict(c1=0.0), dict(c1=-2.0),
                                    dict(lr=0.0), dict(lr=-1.0)])
def test_invalid_args_raise(kwargs):
    with pytest.raises(ValueError):
        Paper([torch.zeros(2)], **kwargs)


def test_empty_or_mixed_params_raise():
    with pytest.raises(ValueError):
        Paper([])
    with pytest.raises(ValueError):
        Paper([torch.zeros(2), torch.zeros(2, dtype=torch.float64)])
    shared = torch.zeros(2)
    with pytest.raises(ValueError):
        Paper([shared, shared])


def test_multiple_params_rows_follow_parameter_order():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 2))
    params = list(net.parameters())
    init = [p.detach().clone() for p in params]
    c = Paper(params, num_variables=3)
    assert c.rows().shape == (3, 12 + 4 + 8 + 2)
    offsets = [0, 12, 16, 24, 26]
    for k in range(3):
        for p0, a, b in zip(init, offsets, offsets[1:]):
            assert torch.equal(c.rows()[k, a:b], p0.reshape(-1).double())
    with torch.no_grad():
        net[2].weight[1, 3] = 7.0  # the 8th entry of the third tensor
    assert c.live[16 + 7].item() == 7.0
    assert torch.equal(c.hidden[0], torch.cat([p.reshape(-1) for p in init]).double())
    out = net(torch.randn(5, 3))  # forward and backward still work through the views
    out.sum().backward()
    assert all(p.grad is not None and p.grad.shape == p.shape for p in params)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(5, 8), nn.ReLU(), nn.Linear(8, 3))
    net_gpu = copy.deepcopy(net).cuda()
    c_cpu = Paper(list(net.parameters()), num_variables=9)
    c_gpu = Paper(list(net_gpu.parameters()), num_variables=9)
    assert c_gpu.hidden.is_cuda and c_gpu.live.is_cuda and c_gpu.matrix.is_cuda
    for c in (c_cpu, c_gpu):
        c.hidden[:] = torch.linspace(-1, 1, c.hidden.shape[1], dtype=torch.float64, device=c.hidden.device)
    for _ in range(20):
        c_cpu.step()
        c_gpu.step()
    torch.testing.assert_close(c_gpu.rows().cpu(), c_cpu.rows(), rtol=0, atol=1e-12)
    torch.testing.assert_close(flat(net_gpu).cpu(), c_cpu.live, rtol=0, atol=1e-6)
    assert c_gpu.distances().is_cuda


@pytest.mark.slow  # compiles (seconds), in process
def test_fused_step_equals_the_plain_step_and_runs_inside_a_compiled_update():
    """fused=True (one compiled pass, in place) gives step()'s numbers over many steps, for short and long chains,
    both storages, with and without backflow, after load_state_dict, and when called from a compiled function."""
    torch.manual_seed(0)
    for K, exact, backflow in [(9, True, True), (9, True, False), (3, False, True)]:
        nets = [nn.Sequential(nn.Linear(7, 5), nn.Linear(5, 3)) for _ in range(2)]
        nets[1].load_state_dict(nets[0].state_dict())
        plain, fused = (Paper(list(net.parameters()), K, exact=exact, backflow=backflow, fused=f)
                        for net, f in zip(nets, (False, True)))
        version = fused.hidden._version
        for t in range(300):
            if t == 100:  # a restored chain keeps fusing (the rows it steps are views of `hidden`)
                fused.load_state_dict(plain.state_dict())
            pull = [torch.randn_like(p) for p in nets[0].parameters()]
            for net in nets:
                with torch.no_grad():
                    for p, g in zip(net.parameters(), pull):
                        p.add_(0.1 * g)
            plain.step()
            fused.step()
        assert fused.hidden._version > version  # in place, seen by readers that watch the version (cross-attention)
        torch.testing.assert_close(fused.rows(), plain.rows(), rtol=1e-12, atol=1e-14)
        assert not torch.equal(plain.rows()[0], plain.rows()[-1])  # the chain moved

    nets = [nn.Linear(4, 3) for _ in range(2)]
    nets[1].load_state_dict(nets[0].state_dict())
    chains = [Paper(list(net.parameters()), 3, fused=f) for net, f in zip(nets, (False, True))]
    opts = [torch.optim.SGD(net.parameters(), lr=0.1) for net in nets]

    def update(net, opt, cons, x):  # the SC scripts' shape: a gradient step, then the chain step
        loss = net(x).square().sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        cons.step()
        return loss.detach()

    compiled = torch.compile(update)
    for _ in range(5):
        x = torch.randn(8, 4)
        update(nets[0], opts[0], chains[0], x)
        compiled(nets[1], opts[1], chains[1], x)
    torch.testing.assert_close(chains[1].rows(), chains[0].rows(), rtol=1e-6, atol=1e-7)
    assert not torch.equal(chains[0].rows()[0], chains[0].rows()[1])


# ---------------------------------------------------------------------------------------------------------------
# The authors' chain (chain="authors", the default; docs/consolidation.md)
# ---------------------------------------------------------------------------------------------------------------
def authors_sweep(r, n, c1=2.0, s=20.0, lr=1.0, masks=True, clip=10.0, backflow=True):
    """One update of the authors' chain, written from its description, in float64 numpy on r (K, N), in place:
    beakers 0..K-1, capacities 1, c1, c1^2, ..., c1^K (the last for the leak), one flow 1/s; timescale of beaker
    i = ceil(20 c_i); the recall from beaker i+1 into beaker i waits until the update count n passes it."""
    K = r.shape[0]
    cap = [1.0] + [c1**i for i in range(1, K + 1)]
    g = 1.0 / s

    def recall_open(i):  # from beaker i+1 into beaker i
        return not masks or math.ceil(cap[i] / (g * lr)) < n

    def move(i, target, a):
        d = (target - r[i]) * a
        if clip:
            d = d * min(1.0, clip / (np.sqrt(np.sum(d * d)) + 1e-6))
        r[i] += d

    if backflow and recall_open(0):
        move(0, r[1], g / cap[1] * lr)
    for i in range(1, K):
        move(i, r[i - 1], g / cap[i] * lr)  # r[i - 1] is already this update's value
        if i < K - 1:
            if recall_open(i):
                move(i, r[i + 1], g / cap[i + 1] * lr)  # r[i + 1] not yet
        else:
            move(i, 0.0, g / cap[K] * lr)  # the leak


def run_both(K, steps, push, seed=0, init_scale=0.3, **kw):
    """The chain on a small net and the reference above, driven by the same fp32 pushes of u_1 (an optimizer's
    steps), from independently drawn hidden rows. Returns (chain, reference rows, live fp32 of the reference)."""
    gen = torch.Generator().manual_seed(seed)
    net = nn.Sequential(nn.Linear(4, 5), nn.Tanh(), nn.Linear(5, 3))
    N = sum(p.numel() for p in net.parameters())
    init = [init_scale * torch.randn(N, generator=gen, dtype=torch.float64) for _ in range(K - 1)]
    names = dict(c1="c1", s="scaling", lr="lr", masks="recall_mask", clip="clip", backflow="backflow")
    c = Consolidation(list(net.parameters()), K, init=init, **{names[k]: v for k, v in kw.items()})
    live32 = flat(net).numpy().copy()
    r = np.stack([live32.astype(np.float64)] + [t.numpy() for t in init])
    for n in range(steps):
        p = (torch.randn(N, generator=gen) * push).numpy()
        with torch.no_grad():
            c.live.add_(torch.from_numpy(p))
        live32 = live32 + p  # the same fp32 add
        r[0] = live32.astype(np.float64)
        authors_sweep(r, n, **kw)
        live32 = r[0].astype(np.float32)
        c.step()
    return c, r, live32


@pytest.mark.parametrize("K, kw", [(9, {}), (4, dict(backflow=False)), (5, dict(c1=3.0, s=10.0, lr=0.5)),
                                   (6, dict(masks=False, clip=None))])
def test_authors_chain_matches_its_reference_over_thousands_of_steps(K, kw):
    """3,000 updates with random pushes of u_1 between them (every mask opens at K = 9: T_7 = 2,560): the reference
    sweep, the live params bitwise and the float64 hidden rows to rounding (each move is one lerp, rounded once,
    where the reference rounds d = y - x, a d and x + a d; no clip binds here)."""
    c, r, live32 = run_both(K, 3000, 1e-2, **kw)
    assert c.update_step == 3000 and c.mask().tolist() == [1.0] * K
    assert np.array_equal(c.live.numpy(), live32)
    np.testing.assert_allclose(c.hidden.numpy(), r[1:], rtol=0, atol=1e-13)  # measured: up to 2.3e-14
    assert (np.abs(np.diff(r, axis=0)).max(axis=1) > 1e-4).all()  # the rows still differ (independent init)


def test_authors_timescales_and_masks_switch_on_exactly_at_them():
    c = Consolidation([torch.zeros(3)], 9)
    # T_i = ceil(c_i / (g lr)) = 20 c_i, c_i = 1, 2, 4, ..., 256
    assert c.timescales.tolist() == [20, 40, 80, 160, 320, 640, 1280, 2560, 5120]
    assert c.C.tolist() == [1, 2, 4, 8, 16, 32, 64, 128, 256] and c.C_leak == 512
    opens = {}
    for n in range(2600):
        assert c.update_step == n
        m = c.mask().tolist()
        for k in range(1, 9):
            if m[k] and k not in opens:
                opens[k] = n
        assert m[0] == 1.0 and all(a >= b for a, b in zip(m, m[1:]))  # faster variables open first
        c.step()
    # mask_k = [T_{k-1} < n]: the first update to recall from variable k is n = T_{k-1} + 1
    assert opens == {k: 20 * 2 ** (k - 1) + 1 for k in range(1, 9)}
    assert Consolidation([torch.zeros(3)], 9, recall_mask=False).mask().tolist() == [1.0] * 9
    assert Paper([torch.zeros(3)], 9).mask().tolist() == [1.0] * 9


def test_authors_recall_into_u1_starts_at_update_21():
    """Behaviour of the mask on u_1: with u_2 away from u_1, no pull until the update count passes T_0 = 20."""
    p = torch.zeros(2)
    c = Consolidation([p], 3, init=[torch.ones(2), torch.ones(2)])
    for n in range(21):  # n = 0..20: mask_1 = [20 < n] = 0
        c.step()
        assert torch.equal(p, torch.zeros(2)), n
    c.step()  # n = 21: p += (u_2 - p) g / c_1 with u_2 = 0.975^21 (21 forward moves toward u_1 = 0, no recall)
    assert p.tolist() == [pytest.approx(0.025 * 0.975**21, rel=1e-7)] * 2


def test_authors_clip_binds_on_a_huge_push_as_the_reference():
    """A push of 1e3 per entry makes the moves toward u_1 hundreds in L2 norm: each is clipped to 10."""
    K = 5
    c, r, live32 = run_both(K, 50, 1e3, seed=3)
    torch.testing.assert_close(c.hidden, torch.from_numpy(r[1:]), rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(c.live, torch.from_numpy(live32), rtol=1e-6, atol=1e-6)
    fresh = Consolidation([torch.zeros(400, dtype=torch.float64)], 3)  # n = 0: every recall masked
    fresh.live.add_(1e3)
    fresh.step()  # u_2 moves toward u_1 by 0.025 * 1e3 * sqrt(400) = 500 unclipped: clipped to 10
    assert torch.linalg.vector_norm(fresh.hidden[0]).item() == pytest.approx(10.0, rel=1e-6)
    assert torch.equal(fresh.live, torch.full((400,), 1e3, dtype=torch.float64))  # recall into u_1 masked
    unclipped = Consolidation([torch.zeros(2)], K, clip=None)
    assert unclipped.clip is None and Consolidation([torch.zeros(2)], K, clip=0).clip is None


def test_authors_resume_mid_mask_is_bitwise_the_uninterrupted_run():
    """state_dict at update 30 (mask_2 opens at 41), torch.save/load, a fresh chain (other init), 30 more updates:
    the same chain and live params as the uninterrupted run, bit for bit, and the same masks on the way."""
    K, gen = 6, torch.Generator().manual_seed(5)
    nets = [nn.Linear(3, 4) for _ in range(2)]
    nets[1].load_state_dict(nets[0].state_dict())
    a = Consolidation(list(nets[0].parameters()), K, init=[torch.randn(16, generator=gen) for _ in range(K - 1)])
    pushes = torch.randn(60, 16, generator=gen) * 1e-2
    for t in range(30):
        a.live.add_(pushes[t])
        a.step()
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = Consolidation(list(nets[1].parameters()), K)  # hidden rows start at u_1: only the state can restore them
    b.load_state_dict(torch.load(buf, weights_only=True))
    assert b.update_step == 30 and torch.equal(b.rows(), a.rows()) and torch.equal(b.mask(), a.mask())
    for t in range(30, 60):
        for c in (a, b):
            c.live.add_(pushes[t])
            c.step()
        assert torch.equal(b.mask(), a.mask())
    assert torch.equal(b.rows(), a.rows()) and torch.equal(flat(nets[1]), flat(nets[0]))
    assert a.mask().tolist() == [1, 1, 1, 0, 0, 0]  # 60 > T_0, T_1 = 20, 40; T_2 = 80 not yet


def test_chain_states_do_not_cross():
    sd = Consolidation([torch.zeros(3)], 3).state_dict()
    assert sd["chain"] == "authors" and sd["update_step"] == 0
    with pytest.raises(ValueError, match="chain"):
        Paper([torch.zeros(3)], 3).load_state_dict(sd)
    old = {k: v for k, v in Paper([torch.ones(3)], 3).state_dict().items() if k not in ("chain", "update_step")}
    with pytest.raises(ValueError, match="before the chain option"):  # a checkpoint from before the option
        Consolidation([torch.zeros(3)], 3).load_state_dict(old)
    p = Paper([torch.zeros(3)], 3)
    p.load_state_dict(old)
    assert p.update_step == 0 and torch.equal(p.rows(), torch.ones(3, 3, dtype=torch.float64))
    with pytest.raises(ValueError):
        Consolidation([torch.zeros(2)], 3, chain="jacobi")


def test_independent_init_sets_the_hidden_rows():
    torch.manual_seed(0)
    net, others = nn.Linear(3, 2), [nn.Linear(3, 2) for _ in range(3)]
    c = Consolidation(list(net.parameters()), 4, init=[list(o.parameters()) for o in others])
    for row, o in zip(c.hidden, others):
        assert torch.equal(row, flat(o).double()) and not torch.equal(row, flat(net).double())
    assert torch.equal(c.live, flat(net)) and (c.distances() > 0).all()
    assert torch.equal(Consolidation(list(nn.Linear(3, 2).parameters()), 4).distances(), torch.zeros(3,
                                                                                          dtype=torch.float64))
    with pytest.raises(ValueError):
        Consolidation(list(net.parameters()), 4, init=[list(o.parameters()) for o in others[:2]])
    with pytest.raises(ValueError):
        Consolidation(list(net.parameters()), 4, init=[torch.zeros(5)] * 3)


def test_authors_step_is_its_matrix_without_clip():
    """The sweep without clip is linear: its matrix, applied to the rows, is one step (every mask open)."""
    gen = torch.Generator().manual_seed(2)
    p = torch.randn(7, dtype=torch.float64, generator=gen)
    c = Consolidation([p], 9, recall_mask=False, init=[torch.randn(7, dtype=torch.float64, generator=gen)
                                                         for _ in range(8)])
    expected = c.matrix @ c.rows()
    c.step()
    torch.testing.assert_close(c.rows(), expected, rtol=1e-13, atol=1e-15)
    assert (torch.diagonal(c.matrix) < 1).all() and (torch.diagonal(c.matrix) > 0.95).all()


@pytest.mark.slow  # compiles (seconds), in process
def test_authors_fused_step_equals_the_plain_step_clip_binding_or_not():
    """fused=True on the authors' chain: the compiled sweep with its clip bound, and the plain sweep when the bound
    says a clip might bind. Over 300 updates (masks opening), a huge push at update 150 and back at 151 (clips
    bind, the fused step falls back), a state restored at 200, with and without backflow: the plain step's numbers
    (to rounding: the compiled sweep does not fuse a multiply-add as the plain one's lerp does)."""
    for K, backflow, exact in [(9, True, True), (5, False, True), (4, True, False)]:
        gen = torch.Generator().manual_seed(K)
        nets = [nn.Sequential(nn.Linear(7, 5), nn.Linear(5, 3)) for _ in range(2)]
        nets[1].load_state_dict(nets[0].state_dict())
        N = sum(p.numel() for p in nets[0].parameters())
        init = [0.3 * torch.randn(N, generator=gen) for _ in range(K - 1)]
        plain, fused = (Consolidation(list(net.parameters()), K, exact=exact, backflow=backflow, fused=f, init=init)
                        for net, f in zip(nets, (False, True)))
        for t in range(300):
            if t == 200:
                fused.load_state_dict(plain.state_dict())
            push = torch.randn(N, generator=gen) * 1e-2 + {150: 1e3, 151: -1e3}.get(t, 0.0)  # a huge push and back
            if t == 150:
                assert fused.fallbacks == 0
            for c in (plain, fused):
                c.live.add_(push)
                c.step()
            if exact:  # the compiled sweep rounds a d and x + a d apart, the plain one's lerp once
                torch.testing.assert_close(fused.rows(), plain.rows(), rtol=1e-13, atol=1e-13, msg=str(t))
            else:
                torch.testing.assert_close(fused.rows(), plain.rows(), rtol=1e-5, atol=1e-6)
        assert 1 <= fused.fallbacks <= 3, fused.fallbacks  # only at the huge push
        assert torch.equal(fused.mask(), plain.mask()) and fused.mask()[:3].tolist() == [1.0] * 3  # T_1 = 40
    # a clip that only a forward move reaches (every recall masked at n = 0): u_1 = u_2 = 100, u_3 = u_4 = 0, so
    # u_3 moves toward u_2 by 0.0125 * 100 * sqrt(100) = 12.5: its bound must come through u_2's, not be measured
    init = [torch.full((100,), 100.0), torch.zeros(100), torch.zeros(100)]
    chains = [Consolidation([torch.full((100,), 100.0, dtype=torch.float64)], 4, fused=f, init=init)
              for f in (False, True)]
    for c in chains:
        c.step()
    assert torch.equal(chains[1].rows(), chains[0].rows()) and chains[1].fallbacks == 1
    assert torch.linalg.vector_norm(chains[0].hidden[1]).item() == pytest.approx(10.0, rel=1e-6)


def test_authors_plain_step_skips_only_a_clip_that_cannot_bind():
    """The plain sweep leaves out the clip's norms where the fused step's bounds say no move can reach the clip
    (it would scale each move by exactly 1): bit for bit the sweep that clips every move, over 300 updates with
    the masks opening and a huge push and back (the clip binds there, and the bounds must say so)."""
    K, gen = 9, torch.Generator().manual_seed(4)
    nets = [nn.Sequential(nn.Linear(7, 5), nn.Linear(5, 3)) for _ in range(2)]
    nets[1].load_state_dict(nets[0].state_dict())
    N = sum(p.numel() for p in nets[0].parameters())
    init = [0.3 * torch.randn(N, generator=gen) for _ in range(K - 1)]
    skipping, clipping = (Consolidation(list(net.parameters()), K, init=init) for net in nets)
    clipping._clip_cannot_bind = lambda coef, a_max: False  # every move measured and clipped, as the reference
    bound_check, skipped, measured = skipping._clip_cannot_bind, [], []
    skipping._clip_cannot_bind = lambda coef, a_max: skipped.append(bound_check(coef, a_max)) or skipped[-1]
    sq_distances = skipping._sq_distances
    skipping._sq_distances = lambda *rows: measured.append(len(skipped)) or sq_distances(*rows)
    for t in range(300):
        push = torch.randn(N, generator=gen) * 1e-2 + {150: 1e3, 151: -1e3}.get(t, 0.0)
        for c in (skipping, clipping):
            c.live.add_(push)
            c.step()
        assert torch.equal(skipping.rows(), clipping.rows()), t
        if skipping._path is not None:  # the carried path bound holds: u_2, ..., u_K, 0 is no longer than it
            rows = skipping.rows()[1:]
            path = sum(torch.linalg.vector_norm(rows[i + 1] - rows[i]).item() for i in range(K - 2))
            assert path + torch.linalg.vector_norm(rows[-1]).item() <= skipping._path * (1 + 1e-12), t
    assert not skipped[150] and sum(skipped) >= 290, (skipped[148:154], sum(skipped))  # skipped but at the push
    # the path test spares the row distances but at the first step, around the push, and as its bound grows
    assert measured[0] == 0 and 150 in measured and len(measured) <= 10, measured
    assert torch.equal(flat(nets[0]), flat(nets[1]))


def test_the_mask_state_follows_the_update_count_both_ways():
    """The cached mask holds for the span of update counts it is valid for, and a state loaded from an earlier
    count (a resume) gets that count's mask, not the cached later one."""
    K = 9
    a, fresh = Consolidation([torch.zeros(4)], K), Consolidation([torch.zeros(4)], K)
    masks = {}
    for n in range(5200):
        masks[n] = a.mask()
        a.step()
    assert masks[20].tolist() == [1.0] + [0.0] * 8 and masks[21].tolist() == [1.0, 1.0] + [0.0] * 7
    assert masks[2561].tolist() == [1.0] * K and a._mask_span == (2561, math.inf)  # T_7 = 2,560: the last
    for n in (30, 0, 2561, 40, 41):
        a.load_state_dict({**a.state_dict(), "update_step": n})
        fresh.update_step = n
        assert torch.equal(a.mask(), masks[n]) and torch.equal(fresh.mask(), masks[n]), n
