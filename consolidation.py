"""Synaptic consolidation (Benna & Fusi 2016) as a chain of K copies of a network's parameters.

Paper Section 4, "Learning Successor Features with Synaptic Consolidation": the chain's dynamics (Section 3.3,
Eqs. 8-10) stepped once after each gradient step of u_1 (Eq. 11), never through Adam (proof sketch, Appendix B).
Two geometries, one argument `chain` (docs/consolidation.md lists both side by side):

chain="authors" (default; the chain that produced the paper's numbers, the authors' code). Code indices:
beaker 0 = u_1 (the live params), beaker i = u_{i+1}. Capacities c_0 = 1, c_i = c1^i, c_K = c1^K (the leak's);
one flow g = 1 / scaling on every link (table "Simple SF with Synaptic Consolidation Hyperparameters": C_1 = 2,
capacity scaling factor 20, so g = 0.05 = 0.1 / c_1). One Gauss-Seidel sweep per update, each move
x <- x + clip(a (y - x)) with a = lr g / c (one lerp, x + a s (y - x), s the clip's scale):
  beaker 0 moves toward beaker 1 (a = lr g / c_1, masked);
  for i = 1..K-1: beaker i moves toward beaker i-1 (its NEW value; a = lr g / c_i), then toward beaker i+1
  (its old value; a = lr g / c_{i+1}, masked) if i < K-1, else toward 0 (the leak, a = lr g / c_K).
Timescales T_i = ceil(c_i / (g lr)) updates (20 c_i); the recall from beaker i+1 into beaker i is masked
(`recall_mask`) until the update count n (0 at the first step) passes T_i: mask_{i+1} = [T_i < n]. clip(d) =
d min(1, clip / (||d|| + 1e-6)), the L2 norm over the whole flattened move (`clip=None` or 0: off). The
hidden beakers may start as independently initialised networks (`init`); by default they start at u_1.

chain="paper": Appendix B's geometry with the table's values (K = 9, g_12 = 0.125, C_1 = 2, lr 1):
  C_k = C_1 2^(k-1),  g_{k,k+1} = g_12 2^-(k-1)  (g_{K,K+1} leaks into u_{K+1} = 0),  eta_k = lr * dt / C_k, dt = 1,
and one Jacobi step U <- U + L U of Eqs. 12-14 on U = [u_1^{t+1/2}; u_2^t; ...; u_K^t], every row from the old
values. L is tridiagonal, so L U is three diagonals times shifted rows: four vectorised ops over the whole
block (a loop over cache-sized column blocks ran up to 2x faster on an idle CPU but up to 10x slower on an
oversubscribed one). No masks, no clip.

Storage. u_1 is the live parameters: they are views into one flat buffer `live` (N,), in their own dtype, which
the optimizer updates in place; `net.state_dict()` therefore holds u_1 only. The slow variables u_2..u_K are
`hidden`, one (K-1, N) float64 block. float64, because at K = 9 the paper chain's per-step coefficient of u_9
is ~2e-6 (the authors' ~2e-4): in fp32, pulls below half an ulp of a weight round to zero (an all-fp32 paper
chain kept none of u_7's and u_8's change over 100 steps, and was 1.5-7 % off on u_1..u_8 after 100k). In
float64 every row's cumulative change over 100k steps at K = 9 matches an exact float64 chain to 3e-5, the rest
being u_1's own fp32 rounding (tests/test_consolidation.py). Each step computes in float64, reads u_1^{t+1/2}
from `live` and rounds u_1^{t+1} once into it. `exact=False` keeps u_2..u_K in the params' dtype and steps in
it: faster, wrong on the slow rows. `backflow=False` (cross-attention recall, docs/xattn.md): no move of u_1
by the chain (paper: row 0 of L zeroed; authors: no recall into beaker 0, as the authors' attention agent);
forward flow, the other recalls and the leak as before. The update count `update_step` is state: it sets the
masks, and state_dict() carries it, so a resumed run continues mid-mask bit for bit.

`fused=True` (the scripts' --compile) runs the same step as one compiled pass (torch.compile): each column's K
values are read once and written back in place. Paper chain: the four ops above read and write the block about
five times. Authors' chain: the clip needs each move's norm, which a one-pass sweep cannot know before it moves;
the fused step bounds every move's norm from the distances between neighbouring rows (u_1 to u_2 measured each
step, one cheap reduction; the others carried from step to step by the triangle inequality and re-measured when
the carried bound gets near the clip) and falls back to the plain move-by-move sweep only when a clip might
bind (with the scripts' networks it never does). The plain step's numbers to rounding (its lerp moves round once,
the compiled pass twice; tests/test_consolidation.py); the overhead is in benchmarks/consolidation_overhead.py
and docs/benchmarks.md. The first step compiles (seconds). The plain step is the reference.

Usage (the params must be on their final device and dtype first; the optimizer may be built before or after):
    net.to(device); cons = Consolidation(list(net.parameters()), num_variables=9)
    opt = torch.optim.Adam(net.parameters()); ...; loss.backward(); opt.step(); cons.step()
Anything that later re-points `p.data` (net.to(device), net.double(), load_state_dict(assign=True)) cuts the
link; step() then raises. net.load_state_dict, in-place ops and copy.deepcopy(net) are fine.
"""
import functools
import math

import torch

CHAINS = ("authors", "paper")
CLIP_EPS = 1e-6  # clip(d) = d * min(1, clip / (||d|| + CLIP_EPS)), as in the authors' code


def fused_step(live, diag, lower, upper, *rows):
    """Consolidation.step(fused=True), paper chain: the same step in one compiled pass over the chain, in place.
    With u_2..u_K as separate row inputs, the compiler emits one loop over the columns that reads each column's K
    values once and writes them back (u_1 into `live`); every term is from the old values (Jacobi) and summed as
    step() sums."""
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


def fused_authors_step(live, coef, *rows):
    """Consolidation.step(fused=True), authors' chain, no clip binding: the Gauss-Seidel sweep in one compiled
    pass, in place. coef (2K-1,): [a_0, f_1, r_1, ..., f_{K-1}, -leak]; each move is x + (y - x) a, as step()."""
    x = [live.to(rows[0].dtype), *rows]
    K = len(x)
    x[0] = x[0] + (x[1] - x[0]) * coef[0]  # recall into beaker 0 (masked: a_0 = 0)
    for i in range(1, K):
        x[i] = x[i] + (x[i - 1] - x[i]) * coef[2 * i - 1]  # forward, from beaker i-1's new value
        if i < K - 1:
            x[i] = x[i] + (x[i + 1] - x[i]) * coef[2 * i]  # recall, from beaker i+1's old value
        else:
            x[i] = x[i] + x[i] * coef[2 * i]  # leak toward 0: (0 - x) leak = x (-leak)
    for row, value in zip(rows, x[1:]):
        row.copy_(value)
    live.copy_(x[0])


def fused_sq_distances(live, *rows):
    """Squared L2 distances between neighbouring rows of [live; rows], and the last row's squared norm."""
    x = [live.to(rows[0].dtype), *rows]
    return torch.stack([(x[i + 1] - x[i]).square().sum() for i in range(len(x) - 1)] + [x[-1].square().sum()])


@functools.cache
def compiled(fn):
    """fn under torch.compile, built at the first Consolidation(fused=True) (importing the compiler is slow)."""
    return torch.compile(fn)


class Consolidation:
    """The chain u_1..u_K over `params`, flattened in parameter order (N entries per variable).

    live         (N,) u_1: the live parameters, flat, in their own dtype (the params are views into it)
    hidden       (K-1, N) float64 (the params' dtype if exact=False): u_2..u_K, one fixed tensor, writable in
                 place (`cons.hidden[0] = ...` sets u_2)
    rows()       (K, N) float64 copy of the whole chain, row 0 = live
    chain        "authors" or "paper"
    update_step  steps taken so far (the next step's n; sets the authors' recall masks)
    mask()       (K,) tensor of the params' dtype: 1 where variable k may be recalled at the next step
                 (mask[0] = 1; authors: mask[k] = [T_{k-1} < update_step]; all ones for the paper chain)
    timescales   (K,) float64, updates: authors T_k = ceil(c_k / (g lr)); paper C_k / (lr g_{k,k+1})
    C, g         (K,) float64: capacities and outflows of u_1..u_K (authors: c_0..c_{K-1}, all g = 1/scaling;
                 the leak's capacity c_K is C_leak); paper: C_1..C_K and g_{1,2}..g_{K,K+1}
    L, matrix    (K, K) float64 on the params' device: the step is U <- matrix U = U + L U (authors: the
                 sweep without clip, every mask open)
    fused        whether step() runs the compiled single pass
    fallbacks    authors' fused steps that ran the plain sweep because a clip might have bound
    step_matrix  (m) -> (K, K): one step without clip as a matrix, for the recall mask m
    """

    def __init__(self, params, num_variables=9, g12=0.125, c1=2.0, lr=1.0, exact=True, backflow=True, fused=False,
                 chain="authors", scaling=20.0, recall_mask=True, clip=10.0, init=None):
        self.params = list(params)
        K = num_variables
        if chain not in CHAINS:
            raise ValueError(f"chain must be one of {CHAINS}, got {chain!r}")
        if not isinstance(K, int) or K < 2:
            raise ValueError(f"num_variables must be an int >= 2 (K=1 is no consolidation), got {K!r}")
        for name, value in (("g12", g12), ("c1", c1), ("lr", lr), ("scaling", scaling)):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
        if clip is not None and not clip >= 0:
            raise ValueError(f"clip must be >= 0 (0 or None: off), got {clip!r}")
        if not self.params or len({(p.dtype, p.device) for p in self.params}) != 1:
            raise ValueError("params must be a non-empty list of tensors sharing one dtype and device")
        if len({id(p) for p in self.params}) != len(self.params):
            raise ValueError("params must not repeat a tensor (each gets its own slice of the chain)")
        self.num_variables, self.g12, self.c1, self.lr, self.exact = K, g12, c1, lr, exact
        self.chain, self.scaling, self.recall_mask, self.clip = chain, scaling, bool(recall_mask), clip or None
        self.backflow = backflow
        self.update_step = 0
        device = self.params[0].device
        chain_dtype = torch.float64 if exact else self.params[0].dtype  # of u_2..u_K and of the step

        k = torch.arange(K, dtype=torch.float64)
        if chain == "paper":
            self.C = c1 * 2.0**k  # capacities C_1..C_K (beaker sizes)
            self.g = g12 * 2.0**-k  # flows g_{1,2}..g_{K,K+1}; the last one is the leak
            self.timescales = self.C / (lr * self.g)
            eta = lr * 1.0 / self.C  # eta_k = lr * dt / C_k, dt = 1
            L = torch.zeros(K, K, dtype=torch.float64)
            idx = torch.arange(K)
            L[idx[1:], idx[:-1]] = eta[1:] * self.g[:-1]  # from u_{k-1}: eta_k g_{k-1,k}
            L[idx[:-1], idx[1:]] = eta[:-1] * self.g[:-1]  # from u_{k+1}: eta_k g_{k,k+1}
            L[idx, idx] = -(eta * self.g)  # outflow to u_{k+1}; for k = K this is the leak (Eq. 14)
            L[idx[1:], idx[1:]] -= L[idx[1:], idx[:-1]]  # outflow to u_{k-1} (no such term for k = 1, Eq. 12)
            if not backflow:  # u_1 moves only by its gradient steps; u_2..u_K as before (forward flow, leak)
                L[0] = 0.0
            matrix = torch.eye(K, dtype=torch.float64) + L
        else:
            caps = [1.0] + [float(c1) ** i for i in range(1, K + 1)]  # c_0 = 1, c_i = c1^i, c_K for the leak
            self.C, self.C_leak = torch.tensor(caps[:K], dtype=torch.float64), caps[K]
            flow = 1.0 / scaling  # g, one flow for every link
            self.g = torch.full((K,), flow, dtype=torch.float64)
            self.timescales = torch.tensor([math.ceil(c / (flow * lr)) for c in caps[:K]], dtype=torch.float64)
            self._recall_times = self.timescales[:-1].tolist()  # T_0..T_{K-2}, read at every step's mask
            # per-move coefficients lr g / c (the authors scale g / c by the consolidation lr)
            self._recall = [flow / caps[1] * lr * backflow] + [flow / caps[i + 1] * lr for i in range(1, K - 1)]
            self._forward = [flow / caps[i] * lr for i in range(1, K)]
            self._leak = flow / caps[K] * lr
            matrix = self.step_matrix()
            L = matrix - torch.eye(K, dtype=torch.float64)
        self.L, self.matrix = L.to(device), matrix.to(device)  # I + L, for readers and tests
        if chain == "paper":
            self._diag, self._lower, self._upper = (torch.diagonal(self.L, d).to(chain_dtype)[:, None]
                                                    for d in (0, -1, 1))

        numels = [p.numel() for p in self.params]
        with torch.no_grad():
            self.live = torch.cat([p.detach().reshape(-1) for p in self.params])  # u_1, the params' own dtype
            for p, v in zip(self.params, self.live.split(numels)):
                p.data = v.view_as(p)  # live param = view into `live`: the optimizer writes u_1^{t+1/2} there
            # row 0: u_1 during a step; rows 1..K-1: u_2..u_K, starting equal to the initial params (or `init`)
            self._u = self.live.to(chain_dtype).expand(K, -1).contiguous()
            self._out = torch.empty_like(self._u) if chain == "paper" else torch.empty_like(self._u[0])  # scratch
            if init is not None:
                if len(init) != K - 1:
                    raise ValueError(f"init must give the K-1 = {K - 1} hidden variables, got {len(init)}")
                for row, value in zip(self._u[1:], init):
                    flat = value.reshape(-1) if torch.is_tensor(value) else torch.cat([t.reshape(-1) for t in value])
                    if flat.numel() != self.live.numel():
                        raise ValueError(f"an init entry has {flat.numel()} values, the params {self.live.numel()}")
                    row.copy_(flat.detach())
        self.hidden = self._u[1:]
        self._ptrs = [p.data_ptr() for p in self.params]
        self._masks, self._bounds = {}, None  # per mask state: (mask tensor, coef tensor); carried distance bounds
        self._mask_now, self._mask_span = None, (0, 0)  # the current mask state and the update counts it holds for
        self._path = None  # bound on the length of the path u_2, ..., u_K, 0 (the clip check's first test)
        self._version = None  # hidden's version counter after the last step: a write since then resets the bounds
        self.fallbacks = 0  # authors' fused steps that ran the plain sweep because a clip might bind
        self.fused = fused
        self._urows = self._u.unbind(0)  # u_1..u_K, views made once (the plain sweep indexes them 3 times a move)
        self._rows = self._urows[1:]  # u_2..u_K as separate inputs: the compiler then fuses per column
        self._sq_distances = fused_sq_distances  # the clip's carried bounds, re-measured
        if fused:  # the same step as one compiled pass over the chain, in place
            self._fused_step = compiled(fused_step if chain == "paper" else fused_authors_step)
            if chain == "authors" and self.clip:
                self._sq_distances = compiled(fused_sq_distances)

    def step_matrix(self, m=None):
        """(K, K) float64 CPU: one step without clip as a matrix, U <- M U, for the recall mask m ((K,) of 0/1;
        default every recall open). The paper chain's is I + L whatever m."""
        K = self.num_variables
        if self.chain == "paper":
            return torch.eye(K, dtype=torch.float64) + self.L.cpu()
        m = [1.0] * K if m is None else [float(v) for v in m]
        M = torch.eye(K, dtype=torch.float64)

        def move(i, j, a):  # row i <- row i + a (row j - row i) (j None: toward 0), on the current rows
            M[i] = M[i] + a * ((M[j] if j is not None else 0.0) - M[i])
        move(0, 1, self._recall[0] * m[1])
        for i in range(1, K):
            move(i, i - 1, self._forward[i - 1])
            move(i, i + 1, self._recall[i] * m[i + 1]) if i < K - 1 else move(i, None, self._leak)
        return M

    def _mask_values(self):
        """(K,) python floats: the recall mask at the next step (update count n = update_step)."""
        if self.chain == "paper" or not self.recall_mask:
            return (1.0,) * self.num_variables
        return (1.0,) + tuple(float(t < self.update_step) for t in self._recall_times)

    def _mask_state(self):
        """(mask tensor, coefficient tensor, coefficient list, largest |coefficient|) for the current mask, cached
        per mask state; the state is looked up only when the update count leaves the span it holds for."""
        n, (first, end) = self.update_step, self._mask_span
        if first <= n < end:
            return self._mask_now
        m = self._mask_values()
        later = [t for t in self._recall_times if t >= n] if self.chain == "authors" and self.recall_mask else []
        self._mask_span = (n, int(min(later)) + 1 if later else math.inf)  # mask_{k+1} = [T_k < n] opens at T_k + 1
        if m not in self._masks:
            device, dtype = self.live.device, self._u.dtype
            coef = [self._recall[0] * m[1]] if self.chain == "authors" else []
            for i in range(1, self.num_variables if self.chain == "authors" else 0):
                coef.append(self._forward[i - 1])
                coef.append(self._recall[i] * m[i + 1] if i < self.num_variables - 1 else -self._leak)
            self._masks[m] = (torch.tensor(m, dtype=self.live.dtype, device=device),
                              torch.tensor(coef, dtype=dtype, device=device), coef, max(map(abs, coef), default=0.0))
        self._mask_now = self._masks[m]
        return self._mask_now

    def mask(self):
        """(K,) tensor (params' dtype and device): 1 where u_k may be recalled at the next step, mask[0] = 1."""
        return self._mask_state()[0].clone()

    @torch.compiler.disable  # called from a compiled update function, it runs as is (the fused path compiles itself)
    def step(self):  # no torch.no_grad: `live` and the rows never require grad (its decorator cost 5 us a step)
        """One consolidation step on [u_1^{t+1/2}; u_2^t; ...; u_K^t]; u_1^{t+1} lands in the live params."""
        if any(p.data_ptr() != ptr for p, ptr in zip(self.params, self._ptrs)):
            raise RuntimeError("a parameter no longer views Consolidation.live (was .data re-pointed, e.g. by "
                               "net.to(device)?); build Consolidation after the net is on its final device")
        if self.chain == "authors":
            self._authors_step()
        elif self.fused:
            self._fused_step(self.live, self._diag, self._lower, self._upper, *self._rows)
        else:
            u, out = self._u, self._out
            u[0].copy_(self.live)  # u_1^{t+1/2} as the optimizer left it (exact in float64 or the same dtype)
            # L U, every entry from the old U (Jacobi); the small flows are kept on their own scale, not u's:
            torch.mul(u, self._diag, out=out)  # -(eta_k g_{k-1,k} + eta_k g_{k,k+1}) u_k
            out[1:].addcmul_(u[:-1], self._lower)  # + eta_k g_{k-1,k} u_{k-1}  (none for k = 1, Eq. 12)
            out[:-1].addcmul_(u[1:], self._upper)  # + eta_k g_{k,k+1} u_{k+1}  (u_{K+1} = 0: leak, Eq. 14)
            u.add_(out)  # Eqs. 12-14
            self.live.copy_(u[0])  # u_1^{t+1}, rounded once into the live params
        self.update_step += 1

    def _authors_step(self):
        _, coef_t, coef, a_max = self._mask_state()
        # a clip that cannot bind scales every move by exactly 1, so it is skipped where the check costs no sync
        check = self.fused or self.live.device.type == "cpu"
        clip = self.clip and not (check and self._clip_cannot_bind(coef, a_max))
        if clip:
            self.fallbacks += self.fused
            self._bounds = None  # re-measured at the next step
        elif self.fused:
            self._fused_step(self.live, coef_t, *self._rows)
            self._version = self.hidden._version
            return
        u, d = self._urows, self._out
        u[0].copy_(self.live)  # u_1^{t+1/2}, in the chain's dtype

        def move(i, j, a):  # beaker i += clip(a (beaker j - beaker i)); j None: toward 0 (the leak)
            if a == 0.0:  # a masked recall: the authors skip it (a zero move)
                return
            if clip:  # clip(a d) = (a s) d, s = min(1, clip / (||a d|| + eps)): the scale joins the weight
                if j is None:
                    torch.mul(u[i], -a, out=d)
                else:
                    torch.sub(u[j], u[i], out=d).mul_(a)
                a = a * torch.clamp(self.clip / (torch.linalg.vector_norm(d) + CLIP_EPS), max=1.0)  # a, if s = 1
            if j is None:
                u[i].mul_(1.0 - a)  # toward 0: x + a (0 - x)
            else:
                u[i].lerp_(u[j], a)  # x + a (y - x), one pass over the row (a third of the memory traffic)
        K = self.num_variables
        move(0, 1, coef[0])  # recall into beaker 0
        for i in range(1, K):
            move(i, i - 1, coef[2 * i - 1])  # forward, from the new beaker i-1
            move(i, i + 1, coef[2 * i]) if i < K - 1 else move(i, None, self._leak)  # recall, or the leak
        self.live.copy_(u[0])  # u_1^{t+1}, rounded once into the live params
        self._version = self.hidden._version

    def _clip_cannot_bind(self, coef, a_max=math.inf):
        """Whether no move of this sweep can reach the clip, from bounds on the neighbouring rows' distances:
        D_0 = ||u_1 - u_2|| measured now, D_1..D_{K-2} and ||u_K|| carried (or measured when near the clip).
        First test: every move takes a beaker a share a <= 1 of the way toward its neighbour on the path u_1, u_2,
        ..., u_K, 0, so no move is longer than a_max times the path's length, and no move lengthens the path (the
        triangle inequality); the path is D_0 plus the hidden rows' part, carried from step to step. Where that
        test fails, each move is bounded on its own (a few dozen float operations in Python)."""
        K, thr = self.num_variables, (self.clip - CLIP_EPS) * (1 - 1e-6)  # margin for the norms' rounding
        d0 = torch.linalg.vector_norm(self._rows[0] - self.live).item()  # eager: 8 us, compiled 13 (its guards)
        fresh = self._version == self.hidden._version  # no one wrote u_2..u_K since the last step
        if self._path is not None and fresh and a_max <= 1.0 and a_max * (d0 + self._path) <= thr:
            self._path += d0  # the hidden part after the sweep is no longer than the whole path before it
            self._bounds = None  # the move-by-move bounds were not carried: measured when next needed
            return True
        for measured in (False, True):
            if measured or self._bounds is None or not fresh:
                dist = self._sq_distances(self.live, *self._rows).sqrt().tolist()
                bounds = dist[1:]
            else:
                bounds = self._bounds
            # P: bound on ||new beaker i-1 - old beaker i||; moves (norm bounds) and each beaker's displacement
            moves, disp = [coef[0] * d0], [coef[0] * d0]
            P = abs(1 - coef[0]) * d0
            for i in range(1, K):
                fwd = coef[2 * i - 1] * P
                Q = bounds[i - 1] + fwd  # ||beaker i after its forward move - old beaker i+1 (or 0)||
                second = abs(coef[2 * i]) * Q
                moves += [fwd, second]
                disp.append(fwd + second)
                P = abs(1 - abs(coef[2 * i])) * Q if i < K - 1 else 0.0
            if max(moves) <= thr:
                # after the sweep: ||x_i - x_{i+1}|| <= old + both displacements; ||x_{K-1}|| <= old + its own
                self._bounds = [b + disp[i] + (disp[i + 1] if i + 1 < K else 0.0)
                                for i, b in enumerate(bounds, 1)]
                self._path = sum(self._bounds)
                return True
            if measured:
                self._path = None
                return False
        return False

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
        """{"u": rows(), the (K, N) float64 chain with row 0 = the live params exactly, "update_step", and the
        settings}."""
        return {"u": self.rows(), "update_step": self.update_step, "chain": self.chain,
                "num_variables": self.num_variables, "g12": self.g12, "c1": self.c1, "lr": self.lr,
                "scaling": self.scaling, "recall_mask": self.recall_mask, "clip": self.clip}

    @torch.no_grad()
    def load_state_dict(self, d):
        """Restore the hidden rows, the live params (row 0) and the update count from state_dict(), bitwise. A
        state saved before the chain option (no "chain": the paper chain, no count) loads only into chain="paper"."""
        u = d["u"]
        chain = d.get("chain", "paper")
        if chain != self.chain:
            raise ValueError(f"this consolidation state is from chain={chain!r}"
                             f"{' (saved before the chain option)' if 'chain' not in d else ''}, "
                             f"this chain is {self.chain!r}")
        if tuple(u.shape) != tuple(self._u.shape):
            raise ValueError(f"state u has shape {tuple(u.shape)}, expected {tuple(self._u.shape)}")
        self.live.copy_(u[0])
        self.hidden.copy_(u[1:])
        self.update_step = int(d.get("update_step", 0))  # the paper chain's step does not depend on it
        self._bounds = self._path = None
