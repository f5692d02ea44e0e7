"""Synaptic consolidation (Benna & Fusi 2016) as a chain of K copies of a network's parameters.

Paper Section 4, "Learning Successor Features with Synaptic Consolidation": the Euler step (Eqs. 12-14) of the
chain's dynamics (Section 3.3, Eqs. 8-10), run after each gradient step of u_1 (Eq. 11). Values from the table
"Simple SF with Synaptic Consolidation Hyperparameters" (K = 9, g_12 = 0.125, C_1 = 2, consolidation learning
rate 1), never through Adam (proof sketch, Appendix B); along the chain (docs/consolidation.md):
  C_k = C_1 2^(k-1),  g_{k,k+1} = g_12 2^-(k-1)  (g_{K,K+1} leaks into u_{K+1} = 0),  eta_k = lr * dt / C_k, dt = 1.

Storage. u_1 is the live parameters: they are views into one flat buffer `live` (N,), in their own dtype, which
the optimizer updates in place; `net.state_dict()` therefore holds u_1 only. The slow variables u_2..u_K are
`hidden`, one (K-1, N) float64 block. float64, because at K = 9 the per-step coefficient of u_9 is ~2e-6: in
fp32, pulls below half an ulp of a weight round to zero (an all-fp32 chain kept none of u_7's and u_8's change
over 100 steps, and was 1.5-7 % off on u_1..u_8 after 100k). In float64 every row's cumulative change over
100k steps at K = 9 matches an exact float64 chain to 3e-5, the rest being u_1's own fp32 rounding
(tests/test_consolidation.py). The price, on a CPU: the step takes about 2x as long as in fp32, and about
as long as a batch-256 gradient update of the humanoid SF side (benchmarks/consolidation_overhead.py).
`exact=False` keeps u_2..u_K in the params' dtype, the chain as it was before: faster, wrong on the slow rows.

One `step()` is U <- U + L U on U = [u_1^{t+1/2}; u_2^t; ...; u_K^t], every row from the old values (Jacobi,
as Eqs. 12-14 are written), in the dtype of u_2..u_K: u_1^{t+1/2} is read from `live`, and u_1^{t+1} is
rounded once into it.
L is tridiagonal, so L U is three diagonals times shifted rows: four vectorised ops over the whole block, no
loop over variables or parameters (a loop over cache-sized column blocks ran up to 2x faster on an idle CPU
but up to 10x slower on an oversubscribed one). The step reads only the three diagonals of L, taken in
__init__: `backflow=False` zeroes row 0 of L before they are taken, a chain with forward flow and leak but no
pull of u_2 on u_1 (for cross-attention recall, docs/xattn.md).

`fused=True` (the scripts' --compile) runs the same step as one compiled pass (`fused_step` under torch.compile):
each column's K values are read once and written back in place, where the four ops above read and write the
block about five times. Same numbers as the plain step (bitwise on this CPU; tests/test_consolidation.py); at the
paper's humanoid size it takes about a third of a copy of the chain, the plain step 3-4 copies
(benchmarks/consolidation_overhead.py). The first step compiles (seconds). The plain step is the reference.

Usage (the params must be on their final device and dtype first; the optimizer may be built before or after):
    net.to(device); cons = Consolidation(list(net.parameters()), num_variables=9)
    opt = torch.optim.Adam(net.parameters()); ...; loss.backward(); opt.step(); cons.step()
Anything that later re-points `p.data` (net.to(device), net.double(), load_state_dict(assign=True)) cuts the
link; step() then raises. net.load_state_dict, in-place ops and copy.deepcopy(net) are fine.
"""
import functools

import torch


def fused_step(live, diag, lower, upper, *rows):
    """Consolidation.step(fused=True): the same step in one compiled pass over the chain, in place. With u_2..u_K
    as separate row inputs, the compiler emits one loop over the columns that reads each column's K values once
    and writes them back (u_1 into `live`); every term is from the old values (Jacobi) and summed as step() sums."""
    u, new = [live.to(rows[0].dtype), *rows], []
    for k in range(len(u)):  # Eqs. 12-14
        flow = diag[k] * u[k]
        if k > 0:
            flow = flow + lower[k - 1] * u[k - 1]
        if k < len(u) - 1:
            flow = flow + upper[k] * u[k + 1]
        new.append(u[k] + flow)
    for row, value in zip(rows, new[1:]):
        row.copy_(value)
    live.copy_(new[0])


@functools.cache
def compiled_fused_step():
    """fused_step under torch.compile, built at the first Consolidation(fused=True) (importing the compiler is slow)."""
    return torch.compile(fused_step)


class Consolidation:
    """The chain u_1..u_K over `params`, flattened in parameter order (N entries per variable).

    live       (N,) u_1: the live parameters, flat, in their own dtype (the params are views into it)
    hidden     (K-1, N) float64 (the params' dtype if exact=False): u_2..u_K, one fixed tensor, writable in
               place (`cons.hidden[0] = ...` sets u_2)
    rows()     (K, N) float64 copy of the whole chain, row 0 = live
    fused      whether step() runs the compiled single pass (fused_step)
    L, matrix  (K, K) float64 on the params' device: L of the step, and I + L
    C, g       (K,) float64: capacities C_1..C_K and flows g_{1,2}..g_{K,K+1}
    """

    def __init__(self, params, num_variables=9, g12=0.125, c1=2.0, lr=1.0, exact=True, backflow=True, fused=False):
        self.params = list(params)
        K = num_variables
        if not isinstance(K, int) or K < 2:
            raise ValueError(f"num_variables must be an int >= 2 (K=1 is no consolidation), got {K!r}")
        for name, value in (("g12", g12), ("c1", c1), ("lr", lr)):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
        if not self.params or len({(p.dtype, p.device) for p in self.params}) != 1:
            raise ValueError("params must be a non-empty list of tensors sharing one dtype and device")
        if len({id(p) for p in self.params}) != len(self.params):
            raise ValueError("params must not repeat a tensor (each gets its own slice of the chain)")
        self.num_variables, self.g12, self.c1, self.lr, self.exact = K, g12, c1, lr, exact
        self.backflow = backflow
        device = self.params[0].device
        chain_dtype = torch.float64 if exact else self.params[0].dtype  # of u_2..u_K and of the step

        k = torch.arange(K, dtype=torch.float64)
        self.C = c1 * 2.0**k  # capacities C_1..C_K (beaker sizes)
        self.g = g12 * 2.0**-k  # flows g_{1,2}..g_{K,K+1}; the last one is the leak
        eta = lr * 1.0 / self.C  # eta_k = lr * dt / C_k, dt = 1
        L = torch.zeros(K, K, dtype=torch.float64)
        idx = torch.arange(K)
        L[idx[1:], idx[:-1]] = eta[1:] * self.g[:-1]  # from u_{k-1}: eta_k g_{k-1,k}
        L[idx[:-1], idx[1:]] = eta[:-1] * self.g[:-1]  # from u_{k+1}: eta_k g_{k,k+1}
        L[idx, idx] = -(eta * self.g)  # outflow to u_{k+1}; for k = K this is the leak (Eq. 14)
        L[idx[1:], idx[1:]] -= L[idx[1:], idx[:-1]]  # outflow to u_{k-1} (no such term for k = 1, Eq. 12)
        if not backflow:  # u_1 moves only by its gradient steps; u_2..u_K as before (forward flow, leak)
            L[0] = 0.0
        self.L = L.to(device)
        self.matrix = torch.eye(K, dtype=torch.float64, device=device) + self.L  # I + L, for readers and tests
        self._diag, self._lower, self._upper = (torch.diagonal(self.L, d).to(chain_dtype)[:, None]
                                                for d in (0, -1, 1))

        numels = [p.numel() for p in self.params]
        with torch.no_grad():
            self.live = torch.cat([p.detach().reshape(-1) for p in self.params])  # u_1, the params' own dtype
            for p, v in zip(self.params, self.live.split(numels)):
                p.data = v.view_as(p)  # live param = view into `live`: the optimizer writes u_1^{t+1/2} there
            # row 0: u_1 during a step; rows 1..K-1: u_2..u_K, starting equal to the initial params
            self._u = self.live.to(chain_dtype).expand(K, -1).contiguous()
            self._out = torch.empty_like(self._u)  # preallocated L U
        self.hidden = self._u[1:]
        self._ptrs = [p.data_ptr() for p in self.params]
        self.fused = fused
        if fused:  # the same step as one compiled pass over the chain, in place (see _fused_step)
            self._rows = self.hidden.unbind(0)  # u_2..u_K as separate inputs: the compiler then fuses per column
            self._fused_step = compiled_fused_step()

    @torch.compiler.disable  # called from a compiled update function, it runs as is (the fused path compiles itself)
    @torch.no_grad()
    def step(self):
        """One Euler step of Eqs. 12-14 on [u_1^{t+1/2}; u_2^t; ...; u_K^t]; u_1^{t+1} lands in the live params."""
        if any(p.data_ptr() != ptr for p, ptr in zip(self.params, self._ptrs)):
            raise RuntimeError("a parameter no longer views Consolidation.live (was .data re-pointed, e.g. by "
                               "net.to(device)?); build Consolidation after the net is on its final device")
        if self.fused:
            self._fused_step(self.live, self._diag, self._lower, self._upper, *self._rows)
            return
        u, out = self._u, self._out
        u[0].copy_(self.live)  # u_1^{t+1/2} as the optimizer left it (exact in float64 or the same dtype)
        # L U, every entry from the old U (Jacobi); the small flows are kept on their own scale, not u's:
        torch.mul(u, self._diag, out=out)  # -(eta_k g_{k-1,k} + eta_k g_{k,k+1}) u_k
        out[1:].addcmul_(u[:-1], self._lower)  # + eta_k g_{k-1,k} u_{k-1}  (none for k = 1, Eq. 12)
        out[:-1].addcmul_(u[1:], self._upper)  # + eta_k g_{k,k+1} u_{k+1}  (u_{K+1} = 0: leak, Eq. 14)
        u.add_(out)  # Eqs. 12-14
        self.live.copy_(u[0])  # u_1^{t+1}, rounded once into the live params

    def rows(self):
        """(K, N) float64 copy of the chain: row 0 is u_1 (the live params, exactly), rows 1..K-1 are u_2..u_K."""
        return torch.cat([self.live[None].to(torch.float64), self.hidden.to(torch.float64)])

    @torch.no_grad()
    def distances(self):
        """(K-1,) float64 L2 distances of u_2..u_K to u_1 (logged as consolidation/u{k}_distance)."""
        u1 = self._u[0]
        u1.copy_(self.live)  # row 0 is scratch between steps
        # a row at a time, no (K, N) temporary
        return torch.stack([torch.linalg.vector_norm(h - u1, dtype=torch.float64) for h in self.hidden])

    def state_dict(self):
        """{"u": rows(), the (K, N) float64 chain with row 0 = the live params exactly, and the four settings}."""
        return {"u": self.rows(), "num_variables": self.num_variables, "g12": self.g12, "c1": self.c1,
                "lr": self.lr}

    @torch.no_grad()
    def load_state_dict(self, d):
        """Restore the hidden rows and the live params (row 0) from state_dict(), bitwise."""
        u = d["u"]
        if tuple(u.shape) != tuple(self._u.shape):
            raise ValueError(f"state u has shape {tuple(u.shape)}, expected {tuple(self._u.shape)}")
        self.live.copy_(u[0])
        self.hidden.copy_(u[1:])
