"""Synaptic consolidation (Benna & Fusi 2016) as a chain of K parameter copies.

Paper Section 4, "Learning Successor Features with Synaptic Consolidation", Eqs. 12-14 (the Euler form of
Eqs. 8-10), parameters from the paper's hyper-parameter table and Appendix B (SPEC section 5):
  C_k = C_1 2^(k-1),  g_{k,k+1} = g_12 2^-(k-1)  (g_{K,K+1} leaks into u_{K+1} = 0),  eta_k = lr * dt / C_k, dt = 1.

All K variables live in one (K, N) block `u`; row 0 is u_1 and the live parameters are views into it, so the
optimizer's in-place step writes u_1^{t+1/2} straight into the block. One call of `step()` is then
U <- (I + L) U, all rows from the old values at once (Jacobi, SPEC DECISION "one op"). L is tridiagonal, so
L U is three diagonals times (shifted) whole blocks: four vectorised ops over all K x N entries, no Python
loop over variables or parameters. (A dense K x K matmul computes the same thing but, with K <= 9, runs
2x slower than this on a CPU.)

Usage (the order of the optimizer does not matter; the params must be on their final device first):
    net.to(device); cons = Consolidation(list(net.parameters()), num_variables=9)
    opt = torch.optim.Adam(net.parameters()); ...; loss.backward(); opt.step(); cons.step()
Anything that later re-points `p.data` (net.to(device), load_state_dict(assign=True)) cuts the link; step()
then raises. net.load_state_dict / in-place ops / copy.deepcopy(net) are fine.
"""
import torch


class Consolidation:
    def __init__(self, params, num_variables=9, g12=0.125, c1=2.0, lr=1.0):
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
            raise ValueError("params must not repeat a tensor (each gets its own slice of u)")
        self.num_variables, self.g12, self.c1, self.lr = K, g12, c1, lr
        dtype, device = self.params[0].dtype, self.params[0].device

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
        self.L = L.to(dtype=dtype, device=device)
        self.matrix = torch.eye(K, dtype=dtype, device=device) + self.L  # I + L, for readers and tests
        self._diag, self._lower, self._upper = (torch.diagonal(self.L, d).clone()[:, None] for d in (0, -1, 1))

        numels = [p.numel() for p in self.params]
        with torch.no_grad():
            flat = torch.cat([p.detach().reshape(-1) for p in self.params])
            self.u = flat.expand(K, -1).contiguous()  # hidden variables start equal to the initial params
            self._out = torch.empty_like(self.u)  # preallocated result buffer of the fused update
            for p, row0 in zip(self.params, self.u[0].split(numels)):
                p.data = row0.view_as(p)  # live param = view into u_1: the optimizer writes u_1^{t+1/2}
        self._ptrs = [p.data_ptr() for p in self.params]

    @torch.no_grad()
    def step(self):
        """One Euler step of Eqs. 12-14 on [u_1^{t+1/2}; u_2^t; ...; u_K^t]; u_1^{t+1} lands in the live params."""
        if any(p.data_ptr() != ptr for p, ptr in zip(self.params, self._ptrs)):
            raise RuntimeError("a parameter no longer views Consolidation.u (was .data re-pointed, e.g. by "
                               "net.to(device)?); build Consolidation after the net is on its final device")
        # L U, every entry from the old U (Jacobi); the small flows are kept on their own scale, not u's:
        torch.mul(self.u, self._diag, out=self._out)  # -(eta_k g_{k-1,k} + eta_k g_{k,k+1}) u_k
        self._out[1:].addcmul_(self.u[:-1], self._lower)  # + eta_k g_{k-1,k} u_{k-1}  (none for k = 1, Eq. 12)
        self._out[:-1].addcmul_(self.u[1:], self._upper)  # + eta_k g_{k,k+1} u_{k+1}  (u_{K+1} = 0: leak, Eq. 14)
        self.u.add_(self._out)  # Eqs. 12-14; in place, so the live param views see u_1^{t+1}

    @torch.no_grad()
    def distances(self):
        """(K-1,) L2 distance of each slow variable u_2..u_K to u_1 (logged as consolidation/u{k}_distance)."""
        return torch.linalg.vector_norm(self.u[1:] - self.u[:1], dim=1)

    def state_dict(self):
        return {"u": self.u.clone(), "num_variables": self.num_variables, "g12": self.g12, "c1": self.c1,
                "lr": self.lr}

    @torch.no_grad()
    def load_state_dict(self, d):
        if tuple(d["u"].shape) != tuple(self.u.shape):
            raise ValueError(f"state u has shape {tuple(d['u'].shape)}, expected {tuple(self.u.shape)}")
        self.u.copy_(d["u"])  # row 0 is the live params, so they are restored too
