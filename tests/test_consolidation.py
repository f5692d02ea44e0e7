"""Tests for consolidation.py (paper Section 4, Eqs. 12-14; SPEC section 5)."""
import copy
import io
import os
import sys

import pytest
import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from consolidation import Consolidation  # noqa: E402


def flat(net):
    return torch.cat([p.detach().reshape(-1) for p in net.parameters()])


def test_step_matches_hand_computed_euler_step_k3():
    # C = (2, 4, 8), g = (0.125, 0.0625, 0.03125), eta = (0.5, 0.25, 0.125); u_1 = the live param [1, 0].
    p = torch.tensor([1.0, 0.0])
    c = Consolidation([p], num_variables=3)
    c.u[1] = torch.tensor([0.0, 2.0])  # u_2
    c.u[2] = torch.tensor([4.0, -8.0])  # u_3
    c.step()
    # column 0, (u1, u2, u3) = (1, 0, 4):
    #   Eq. 12: 1 + 0.5*0.125*(0 - 1)                          = 0.9375
    #   Eq. 13: 0 + 0.25*(0.125*(1 - 0) + 0.0625*(4 - 0))     = 0.09375
    #   Eq. 14: 4 + 0.125*(0.0625*(0 - 4) - 0.03125*4)         = 3.953125
    # column 1, (u1, u2, u3) = (0, 2, -8):
    #   Eq. 12: 0 + 0.0625*2 = 0.125;  Eq. 13: 2 + 0.25*(0.125*(-2) + 0.0625*(-10)) = 1.78125
    #   Eq. 14: -8 + 0.125*(0.0625*10 + 0.03125*8) = -7.890625
    expected = torch.tensor([[0.9375, 0.125], [0.09375, 1.78125], [3.953125, -7.890625]])
    assert torch.equal(c.u, expected)
    assert torch.equal(p, expected[0])  # u_1^{t+1} written back into the live param


def test_matrix_is_tridiagonal_with_paper_rates_and_lr_scaling():
    c = Consolidation([torch.zeros(2)], num_variables=3)
    assert torch.allclose(c.C, torch.tensor([2.0, 4.0, 8.0], dtype=torch.float64))
    assert torch.allclose(c.g, torch.tensor([0.125, 0.0625, 0.03125], dtype=torch.float64))
    expected_L = torch.tensor([
        [-0.0625, 0.0625, 0.0],  # eta_1 g_12, no k-1 term
        [0.03125, -0.046875, 0.015625],  # eta_2 g_12, -(eta_2 g_12 + eta_2 g_23), eta_2 g_23
        [0.0, 0.0078125, -0.01171875],  # eta_3 g_23, -(eta_3 g_23 + eta_3 g_34 leak)
    ])
    assert torch.equal(c.L, expected_L)
    assert torch.equal(c.matrix, torch.eye(3) + expected_L)
    half = Consolidation([torch.zeros(2)], num_variables=3, lr=0.5)
    assert torch.equal(half.L, 0.5 * expected_L)

    c9 = Consolidation([torch.zeros(1)], num_variables=9)
    M = c9.matrix
    assert torch.equal(torch.triu(M, 2), torch.zeros(9, 9)) and torch.equal(torch.tril(M, -2), torch.zeros(9, 9))
    # rows of L sum to 0 (pure exchange) except the last, which loses eta_K g_{K,K+1} = (1/512)(0.125/256)
    row_sums = c9.L.sum(1)
    assert torch.allclose(row_sums[:-1], torch.zeros(8), atol=1e-9)
    assert row_sums[-1].item() == pytest.approx(-(1 / 512) * (0.125 / 256), rel=1e-6)


@pytest.mark.parametrize("opt_name", ["sgd", "adam"])
@pytest.mark.parametrize("optimizer_first", [False, True])
def test_gradient_step_on_live_params_is_seen_as_u1_half(opt_name, optimizer_first):
    torch.manual_seed(0)
    net = nn.Linear(3, 2)
    make_opt = (lambda: torch.optim.SGD(net.parameters(), lr=0.1)) if opt_name == "sgd" else (
        lambda: torch.optim.Adam(net.parameters(), lr=0.01))
    if optimizer_first:
        opt = make_opt()
        c = Consolidation(list(net.parameters()), num_variables=4)
    else:
        c = Consolidation(list(net.parameters()), num_variables=4)
        opt = make_opt()
    x, y = torch.randn(16, 3), torch.randn(16, 2)
    for _ in range(3):
        before = c.u.clone()
        opt.zero_grad()
        ((net(x) - y) ** 2).mean().backward()
        opt.step()
        u1_half = flat(net)
        assert not torch.equal(u1_half, before[0])  # the optimizer moved u_1 ...
        assert torch.equal(c.u[0], u1_half)  # ... and the block sees it (views, no copy)
        assert torch.equal(c.u[1:], before[1:])
        expected = c.matrix @ torch.cat([u1_half[None], before[1:]])
        c.step()
        assert torch.allclose(c.u, expected, atol=1e-6)
        assert torch.equal(flat(net), c.u[0])  # live params are u_1^{t+1}


def test_step_input_reaches_slower_variables_later_and_smaller():
    K = 6
    p = torch.zeros(1)
    c = Consolidation([p], num_variables=K)
    hist = []
    for _ in range(1500):
        p.fill_(1.0)  # hold u_1^{t+1/2} = 1 (a step input), everything else starts at 0
        c.step()
        hist.append(c.u[:, 0].clone())
    hist = torch.stack(hist)  # (T, K)
    assert (hist[:, :-1] >= hist[:, 1:]).all()  # at every time, slower variables are smaller
    first = [int((hist[:, k] > 1e-3).nonzero()[0]) for k in range(K)]
    assert all(a < b for a, b in zip(first[1:], first[2:])), first  # u_2 .. u_K cross 1e-3 strictly later


def test_step_input_steady_state_k3():
    # held u_1 = 1: steady flow J through g_12, g_23 and the leak g_34: u_k = J sum_{j>=k} 1/g_j,
    # 1/g = (8, 16, 32) -> u_2 = 48/56 = 6/7, u_3 = 32/56 = 4/7.
    p = torch.zeros(1, dtype=torch.float64)
    c = Consolidation([p], num_variables=3)
    for _ in range(8000):
        p.fill_(1.0)
        c.step()
    assert c.u[1, 0].item() == pytest.approx(6 / 7, abs=1e-6)
    assert c.u[2, 0].item() == pytest.approx(4 / 7, abs=1e-6)


def test_leak_drains_the_chain_monotonically():
    p = torch.ones(1)
    c = Consolidation([p], num_variables=3)  # all variables start at 1, nothing drives u_1
    C = c.C.float()
    totals = []
    for _ in range(5000):
        c.step()
        totals.append(float(C @ c.u[:, 0]))
    assert all(a > b for a, b in zip(totals, totals[1:]))
    assert c.u[-1, 0].item() < 1e-3 and c.u.abs().max().item() < 1e-3


def test_only_the_leak_changes_the_capacity_weighted_total():
    # sum_k C_k u_k changes by exactly -lr * g_{K,K+1} u_K * dt per step (interior flows cancel).
    torch.manual_seed(0)
    for K, lr in ((3, 1.0), (9, 1.0), (9, 0.5)):
        p = torch.randn(5, dtype=torch.float64)
        c = Consolidation([p], num_variables=K, lr=lr)
        c.u[1:] = torch.randn(K - 1, 5, dtype=torch.float64)
        for _ in range(10):
            total_before, uK = c.C @ c.u, c.u[-1].clone()
            c.step()
            assert torch.allclose(c.C @ c.u - total_before, -lr * c.g[-1] * uK, atol=1e-12)


def test_state_dict_round_trip():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
    c = Consolidation(list(net.parameters()), num_variables=6)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    for _ in range(5):
        opt.zero_grad()
        net(torch.randn(8, 3)).pow(2).sum().backward()
        opt.step()
        c.step()
    sd = c.state_dict()
    buf = io.BytesIO()
    torch.save(sd, buf)
    buf.seek(0)
    c.step()  # the saved state is a snapshot, not a view of the live block
    assert not torch.equal(sd["u"], c.u)

    net2 = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
    c2 = Consolidation(list(net2.parameters()), num_variables=6)
    c2.load_state_dict(torch.load(buf))
    assert torch.equal(c2.u, sd["u"])
    assert torch.equal(flat(net2), sd["u"][0])  # live params restored from u_1
    with pytest.raises(ValueError):
        Consolidation([torch.zeros(3)], num_variables=3).load_state_dict(sd)


def test_net_load_state_dict_and_deepcopy_keep_working():
    torch.manual_seed(0)
    net, other = nn.Linear(3, 2), nn.Linear(3, 2)
    c = Consolidation(list(net.parameters()), num_variables=3)
    net.load_state_dict(other.state_dict())  # in-place copy into the views
    assert torch.equal(c.u[0], flat(other))
    target = copy.deepcopy(net)  # a target net gets its own storage
    c.u[1:] = 0.0
    c.step()
    assert torch.equal(flat(target), flat(other)) and not torch.equal(flat(net), flat(other))
    net.double()  # re-points .data: the link is cut, step must refuse rather than silently drift
    with pytest.raises(RuntimeError):
        c.step()


@pytest.mark.parametrize("K", [3, 6, 9])
def test_shapes(K):
    net = nn.Linear(4, 3)
    c = Consolidation(list(net.parameters()), num_variables=K)
    assert c.u.shape == (K, 15) and c.matrix.shape == (K, K) and c.C.shape == (K,) and c.g.shape == (K,)
    assert c.distances().shape == (K - 1,)
    assert torch.equal(c.distances(), torch.zeros(K - 1))  # hidden rows start equal to the initial params
    with torch.no_grad():
        net.bias += 1.0
    assert torch.allclose(c.distances(), torch.full((K - 1,), 3**0.5))


@pytest.mark.parametrize("kwargs", [dict(num_variables=1), dict(num_variables=0), dict(num_variables=2.5),
                                    dict(g12=0.0), dict(g12=-0.1), dict(c1=0.0), dict(c1=-2.0),
                                    dict(lr=0.0), dict(lr=-1.0)])
def test_invalid_args_raise(kwargs):
    with pytest.raises(ValueError):
        Consolidation([torch.zeros(2)], **kwargs)


def test_empty_or_mixed_params_raise():
    with pytest.raises(ValueError):
        Consolidation([])
    with pytest.raises(ValueError):
        Consolidation([torch.zeros(2), torch.zeros(2, dtype=torch.float64)])
    shared = torch.zeros(2)
    with pytest.raises(ValueError):
        Consolidation([shared, shared])


def test_multiple_params_rows_follow_parameter_order():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 2))
    params = list(net.parameters())
    init = [p.detach().clone() for p in params]
    c = Consolidation(params, num_variables=3)
    assert c.u.shape == (3, 12 + 4 + 8 + 2)
    offsets = [0, 12, 16, 24, 26]
    for k in range(3):
        for p0, a, b in zip(init, offsets, offsets[1:]):
            assert torch.equal(c.u[k, a:b], p0.reshape(-1))
    with torch.no_grad():
        net[2].weight[1, 3] = 7.0  # the 8th entry of the third tensor
    assert c.u[0, 16 + 7].item() == 7.0 and torch.equal(c.u[1], torch.cat([p.reshape(-1) for p in init]))
    out = net(torch.randn(5, 3))  # forward and backward still work through the views
    out.sum().backward()
    assert all(p.grad is not None and p.grad.shape == p.shape for p in params)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(5, 8), nn.ReLU(), nn.Linear(8, 3))
    net_gpu = copy.deepcopy(net).cuda()
    c_cpu = Consolidation(list(net.parameters()), num_variables=9)
    c_gpu = Consolidation(list(net_gpu.parameters()), num_variables=9)
    assert c_gpu.u.is_cuda and c_gpu.matrix.is_cuda
    for c in (c_cpu, c_gpu):
        c.u[1:] = torch.linspace(-1, 1, c.u.shape[1], device=c.u.device)
    for _ in range(20):
        c_cpu.step()
        c_gpu.step()
    assert torch.allclose(c_gpu.u.cpu(), c_cpu.u, atol=1e-6)
    assert torch.allclose(flat(net_gpu).cpu(), c_cpu.u[0], atol=1e-6)
    assert c_gpu.distances().is_cuda
