"""TD3 + synaptic consolidation of the critic (the paper's "TD3 + SC") on a drifting DeepMind Control body.

Synaptic consolidation (paper Section 4, Eqs. 12-14; docs/consolidation.md): every parameter of the critic is
the first of a chain of K variables; `consolidation.step()` runs right after each critic optimizer step. The
target critic is soft-updated from the live (u_1) parameters. Everything else is td3.py:

The paper's "TD3" is the state-based DDPG of Yarats et al. (2021) with twin Q heads (paper Appendix "Experimental
details: MuJoCo": "We broadly follow the same setup as Yarats et al. (2021)"): a critic trunk with two Q heads and a
clipped double-Q target on the n-step return, y = R^(k) + gamma^k min_i Q'_i(s', a'); the actor's action is the mean
of a TruncatedNormal (std 0.2); a' is a sample of the *current* actor with its noise clipped at 0.3. Unlike Fujimoto
et al.'s TD3 (2018) there is no target actor, no delay (the actor and the target critic update at every update),
exploration samples the policy's own distribution, and the actor maximises min(Q_1, Q_2) at a clipped sample.
Paper Section 5; tables "MuJoCo Environment Specific Parameters", "Simple SF with Synaptic Consolidation
Hyperparameters"; details in docs/continuous.md.

    python algorithms/td3_sc.py --env-id humanoid --drift ou
    python algorithms/td3_sc.py --env-id cheetah --hidden-dim 256 --batch-size 256 --total-timesteps 50000  # CPU
    python algorithms/td3_sc.py --resume runs/<run folder>  # continue an interrupted run from its checkpoint
"""
import copy
import dataclasses
import importlib.util
import json
import math
import os
import random
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim
from torch.func import functional_call, grad_and_value
from torch.utils.tensorboard import SummaryWriter

sys.path.append(str(Path(__file__).resolve().parent.parent))
try:  # the shared modules: a copied script needs them beside it
    import envs  # noqa: E402
    from consolidation import Consolidation  # noqa: E402
except ModuleNotFoundError as e:
    if e.name not in ("envs", "consolidation"):
        raise
    text = Path(__file__).read_text()  # every missing one at once, not one a try
    needs = [f"{name}.py" for name in ("envs", "consolidation") if importlib.util.find_spec(name) is None
             and (f"    import {name}  #" in text or f"    from {name} import" in text)]
    print(f"error: {Path(__file__).name} needs {', '.join(needs) or e.name + '.py'} beside it: copy "
          f"{'them' if len(needs) > 1 else 'it'} from the repository", file=sys.stderr)
    sys.exit(2)


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment (torch, numpy, random, the env's drift; eval env: seed + 100)"""
    torch_deterministic: bool = True
    """if toggled, deterministic torch algorithms (`torch.use_deterministic_algorithms`, cudnn, cuBLAS workspace)"""
    cuda: bool = True
    """if toggled, cuda will be enabled when available"""
    compile: bool = False
    """if toggled, each update as one compiled graph (opt-in fast path at small widths; compile time left out of SPS)"""
    cudagraphs: bool = False
    """if toggled, torch.compile the update functions and replay them as CUDA graphs ("reduce-overhead"; CUDA only)"""
    threads: int = 1
    """torch's CPU threads (0: torch's default, one a core: faster for a lone wide net; docs/benchmarks.md#threads)"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases (needs `pip install wandb`)"""
    wandb_project_name: str = "fast-slow-sf"
    """the wandb's project name"""
    wandb_entity: Optional[str] = None
    """the entity (team) of wandb's project"""
    save_model: bool = False
    """whether to save the live parameters into `{runs_dir}/{run_name}/{exp_name}.pt` at the end"""
    runs_dir: str = "runs"
    """folder that receives `{run_name}/` (TensorBoard events, summary.json, checkpoint, saved model)"""
    progress: bool = True
    """print a progress line to stderr about every 10 seconds"""
    checkpoint_frequency: int = 50_000
    """env steps between checkpoints (written at the first episode end after each multiple; 0: none)"""
    resume: Optional[str] = None
    """a run folder to continue from its checkpoint.pt, with that run's saved arguments"""

    # Environment (paper Appendix "Environments: Continuous Control in MuJoCo"; docs/envs.md)
    env_id: str = "humanoid"
    """cheetah, walker, quadruped, humanoid, or any dm_control `domain-task`"""
    drift: Literal["periodic", "nonperiodic", "ou", "none"] = "periodic"
    """drift process of the mass scale"""
    severity: Literal["mild", "moderate", "severe"] = "severe"
    """drift amplitude: 25 / 50 / 100 % of a_max"""
    a_max: float = 0.8
    """maximum relative mass change: the mass scale lies in [1 - severity * a_max, 1 + severity * a_max]"""
    drift_period: Optional[int] = None
    """period P (env steps) of the periodic / non-periodic drift; None = the env's default (250,000)"""
    episodes_per_change: int = 10
    """episodes between two changes of the mass scale"""

    # Algorithm (paper tables "MuJoCo Environment Specific Parameters", "Simple SF with SC Hyperparameters")
    total_timesteps: Optional[int] = None
    """total env steps; None = the paper budget for the body (2M; humanoid 3M)"""
    learning_rate: float = 1e-4
    """Adam learning rate of the actor and the critic"""
    buffer_size: int = int(1e6)
    """replay memory size (transitions)"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.01
    """target smoothing coefficient"""
    batch_size: int = 1024
    """minibatch size sampled from the replay memory"""
    hidden_dim: int = 1024
    """width of every hidden layer (actor and critic)"""
    init: Literal["orthogonal", "pytorch"] = "orthogonal"
    """initial weights: the authors' (every Linear orthogonal, biases 0) or PyTorch's default (docs/continuous.md)"""
    n_step: int = 3
    """n of the n-step returns (built at sampling time; never across an episode end)"""
    learning_starts: int = 5000
    """env steps of uniformly random actions before learning starts"""
    train_frequency: int = 2
    """env steps between gradient updates"""
    stddev: float = 0.2
    """std of the policy's TruncatedNormal around the actor's mean (DrQ-v2's stddev_schedule, here constant)"""
    stddev_clip: float = 0.3
    """clip of that noise in the target's and the actor loss's sampled actions (exploration samples unclipped)"""

    # Synaptic consolidation (paper Section 4, table "Simple SF with Synaptic Consolidation Hyperparameters")
    num_consolidation_variables: int = 9
    """K, the number of variables u_1..u_K of each consolidated parameter (u_1 is the live parameter)"""
    g12: float = 0.125
    """flow g_12 between u_1 and u_2; g_{k,k+1} = g12 * 2^-(k-1)"""
    c1: float = 2.0
    """capacity C_1 of u_1; C_k = c1 * 2^(k-1)"""
    consolidation_lr: float = 1.0
    """consolidation learning rate (scales every Euler step eta_k = lr / C_k; plain SGD-like, never Adam)"""
    chain: Literal["authors", "paper"] = "authors"
    """consolidation chain: the authors' code (default) or Appendix B's geometry (docs/consolidation.md)"""
    capacity_scaling: float = 20.0
    """authors' chain: the table's capacity scaling factor s; one flow g = 1/s, capacities c1^k, timescales s c1^k"""
    recall_mask: bool = True
    """authors' chain: no recall from u_{k+1} until the update count passes u_k's timescale (docs/consolidation.md)"""
    consolidation_clip: float = 10.0
    """authors' chain: each move of a variable is clipped to this L2 norm over the network (0: off)"""
    independent_init: bool = True
    """authors' chain: u_2..u_K start as independently initialised networks (else equal to u_1)"""

    # Evaluation
    eval_frequency: int = 10_000
    """env steps between evaluations (and one at the end)"""
    eval_episodes: int = 10
    """deterministic episodes per evaluation, under the training env's current drift"""


def paper_budget(env_id):
    return 3_000_000 if envs.BODIES.get(env_id, env_id).split("-")[0] == "humanoid" else 2_000_000


def validate(args):
    """Refuse bad input before any work (ValueError saying what is wrong)."""
    if args.threads < 0:
        raise ValueError(f"--threads must be >= 0 (0: torch's default), got {args.threads}")
    if args.env_id == envs.FOURROOMS:
        raise ValueError("this script is for the DeepMind Control bodies; four rooms has discrete actions")
    envs.check_env_id(args.env_id, fourrooms=False)
    positive = ["total_timesteps", "buffer_size", "batch_size", "hidden_dim", "n_step", "train_frequency",
                "eval_frequency", "eval_episodes", "learning_rate", "tau", "episodes_per_change"]
    positive += ["drift_period"] if args.drift_period is not None else []
    positive += ["g12", "c1", "consolidation_lr", "capacity_scaling"]
    if not args.consolidation_clip >= 0:
        raise ValueError(f"--consolidation-clip must be >= 0 (0: off), got {args.consolidation_clip}")
    if args.num_consolidation_variables < 2:
        raise ValueError(f"--num-consolidation-variables must be >= 2, got {args.num_consolidation_variables}")
    for name in positive:
        if not getattr(args, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    for name in ["learning_starts", "stddev", "stddev_clip", "checkpoint_frequency"]:
        if not getattr(args, name) >= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if not args.learning_starts < args.total_timesteps:
        raise ValueError(f"--learning-starts ({args.learning_starts}) must be < --total-timesteps "
                         f"({args.total_timesteps})")
    if args.batch_size > args.buffer_size:
        raise ValueError(f"--batch-size ({args.batch_size}) must be <= --buffer-size ({args.buffer_size})")
    if not (0 <= args.gamma <= 1 and args.tau <= 1 and 0 <= args.a_max < 1):
        raise ValueError("need 0 <= gamma <= 1, 0 < tau <= 1 and 0 <= a_max < 1")
    if args.cudagraphs and not (args.cuda and torch.cuda.is_available()):
        raise ValueError("--cudagraphs needs a CUDA device (and --cuda)")
    if args.track and importlib.util.find_spec("wandb") is None:
        raise ValueError("--track needs Weights and Biases: pip install wandb")


def fail(message):
    """Bad input: one line and exit status 2, before any work (no run folder, no traceback)."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def parse_args(argv=None):
    """Args from the command line, or with --resume the run's own, and its checkpoint (docs/runs.md#resuming).
    Bad input: a ValueError of one line, before any work."""
    args, checkpoint = envs.parse_cli(Args, sys.argv[1:] if argv is None else argv), None
    if args.resume is not None:  # continue that run with its own arguments
        run_dir = Path(args.resume)
        finished = run_dir / "summary.json"
        if not run_dir.is_dir():
            raise ValueError(f"--resume {args.resume}: " + ("give the run's folder (the one holding checkpoint.pt), "
                             "not a file" if run_dir.is_file() else "no such folder"))
        if finished.is_file() and json.loads(finished.read_text())["status"] == "ok":
            raise ValueError(f"--resume {args.resume}: that run has already finished")
        if not (run_dir / "checkpoint.pt").is_file():
            raise ValueError(f"--resume {args.resume}: no checkpoint.pt in that folder")
        checkpoint = torch.load(run_dir / "checkpoint.pt", weights_only=False)
        checkpoint["args"].setdefault("init", "pytorch")  # saved before --init: PyTorch's default init
        checkpoint["args"].setdefault("chain", "paper")  # saved before --chain: the paper chain
        args = Args(**{**checkpoint["args"], "progress": args.progress, "resume": args.resume})
    if args.total_timesteps is None:
        args.total_timesteps = paper_budget(args.env_id)
    validate(args)
    envs.check_writable(args.resume or args.runs_dir, "--resume" if args.resume else "--runs-dir")  # before any work
    return args, checkpoint


class ReplayBuffer:
    """Transitions in numpy ring arrays. n-step returns are built at sampling time from consecutive entries
    of one episode: a terminal stops the sum with no bootstrap; a truncation (or the newest entry) stops it
    and bootstraps from that entry's stored next_obs; the discount is gamma^k for the k steps actually used."""

    ARRAYS = ("obs", "next_obs", "actions", "rewards", "terminated", "ends")

    def __init__(self, size, obs_dim, act_dim, n_step, gamma, seed):
        self.obs, self.next_obs = np.zeros((size, obs_dim), np.float32), np.zeros((size, obs_dim), np.float32)
        self.actions, self.rewards = np.zeros((size, act_dim), np.float32), np.zeros(size, np.float32)
        self.terminated, self.ends = np.zeros(size, bool), np.zeros(size, bool)  # ends: terminated or truncated
        self.size, self.n_step, self.gamma, self.rng = size, n_step, gamma, np.random.default_rng(seed)
        self.pos, self.full = 0, False

    def __len__(self):
        return self.size if self.full else self.pos

    def add(self, obs, next_obs, action, reward, terminated, truncated):
        i = self.pos
        self.obs[i], self.next_obs[i], self.actions[i], self.rewards[i] = obs, next_obs, action, reward
        self.terminated[i], self.ends[i] = terminated, terminated or truncated
        self.pos, self.full = (i + 1) % self.size, self.full or i + 1 == self.size

    def sample(self, batch_size):
        idx = self.rng.integers(0, len(self), batch_size)
        newest = (self.pos - 1) % self.size
        returns, discounts = np.zeros(batch_size, np.float32), np.ones(batch_size, np.float32)
        last, alive, bootstrap = idx.copy(), np.ones(batch_size, bool), np.ones(batch_size, bool)
        for k in range(self.n_step):
            j = (idx + k) % self.size
            returns += alive * discounts * self.rewards[j]  # discounts = gamma^k while alive
            last = np.where(alive, j, last)
            bootstrap &= ~(alive & self.terminated[j])
            discounts = np.where(alive, discounts * self.gamma, discounts)
            alive &= ~self.ends[j] & (j != newest)  # never read past an episode end or the write head
        return dict(obs=self.obs[idx], actions=self.actions[idx], returns=returns, next_obs=self.next_obs[last],
                    discounts=discounts * bootstrap, rewards=self.rewards[idx], next_obs_1=self.next_obs[idx])

    def state_dict(self):
        """The filled part of the arrays (as tensors: torch.save writes them without a copy) and the sampler."""
        n = len(self)
        arrays = {name: torch.from_numpy(getattr(self, name)[:n]) for name in self.ARRAYS}
        return {**arrays, "pos": self.pos, "full": self.full, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state):
        for name in self.ARRAYS:
            getattr(self, name)[: len(state[name])] = state[name].numpy()
        self.pos, self.full, self.rng.bit_generator.state = state["pos"], state["full"], state["rng"]

def weight_init(net, init):
    """init "orthogonal": the authors' utils.weight_init, every nn.Linear weight orthogonal (gain 1) and its bias 0,
    LayerNorm left at weight 1, bias 0; "pytorch": PyTorch's default init, untouched. Returns net."""
    for module in net.modules():
        if init == "orthogonal" and isinstance(module, nn.Linear):
            nn.init.orthogonal_(module.weight)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
    return net


class Critic(nn.Module):
    """Twin Q heads on one trunk (Yarats et al. 2021, states): [obs, a] -> Linear -> LayerNorm -> Tanh, then
    each head Linear -> ReLU -> Linear(1)."""

    def __init__(self, obs_dim, act_dim, hidden_dim):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(obs_dim + act_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.Tanh())
        self.heads = nn.ModuleList([nn.Sequential(nn.Linear(hidden_dim, hidden_dim), nn.ReLU(),
                                                  nn.Linear(hidden_dim, 1)) for _ in range(2)])

    def forward(self, x, a):
        """(Q_1(s, a), Q_2(s, a))."""
        h = self.trunk(torch.cat([x, a], 1))
        return tuple(head(h).squeeze(-1) for head in self.heads)


class Actor(nn.Module):
    """The policy's mean in [-1, 1] (the bodies' action space): Linear -> LayerNorm -> Tanh -> Linear -> ReLU ->
    Linear -> tanh (Yarats et al. 2021); the policy is TruncatedNormal(mean, --stddev)."""

    def __init__(self, in_dim, act_dim, hidden_dim):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.Tanh())
        self.policy = nn.Sequential(nn.Linear(hidden_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, act_dim))

    def forward(self, x):
        return torch.tanh(self.policy(self.trunk(x)))


class TruncatedNormal:
    """N(mean, std^2) whose samples are clamped into [low + eps, high - eps] (Yarats et al. 2021's policy). The clamp
    is straight-through: it changes the sample's value, not its gradient (d sample / d mean = 1 everywhere)."""

    def __init__(self, mean, std, low=-1.0, high=1.0, eps=1e-6):
        self.mean, self.std, self.low, self.high, self.eps = mean, std, low, high, eps

    def sample(self, clip=None):
        """mean + noise, noise = std * N(0, 1) clamped to [-clip, clip] if `clip`; then the straight-through clamp."""
        noise = torch.randn_like(self.mean) * self.std
        if clip is not None:
            noise = noise.clamp(-clip, clip)
        x = self.mean + noise
        return x - x.detach() + x.detach().clamp(self.low + self.eps, self.high - self.eps)


def td_target(data, actor, qf_target, stddev, stddev_clip):
    """The clipped double-Q target on the n-step return, the next action sampled from the current actor (no target
    actor): y = R^(k) + gamma^k min_i Q'_i(s_{t+k}, a'),  a' ~ TruncatedNormal(pi(s_{t+k}), stddev), noise clipped."""
    with torch.no_grad():
        next_actions = TruncatedNormal(actor(data["next_obs"]), stddev).sample(clip=stddev_clip)
        qf1_next_target, qf2_next_target = qf_target(data["next_obs"], next_actions)
        min_qf_next_target = torch.min(qf1_next_target, qf2_next_target)
        return data["returns"] + data["discounts"] * min_qf_next_target


def critic_loss(data, next_q_value, qf):
    """mse(Q_1, y) + mse(Q_2, y) (paper Eq. 6 with Q in place of psi^T w; the authors' loss has no factor 0.5), and
    what the loop logs: (Q_1, mse_1, mse_2)."""
    qf1_a_values, qf2_a_values = qf(data["obs"], data["actions"])
    qf1_loss = F.mse_loss(qf1_a_values, next_q_value)
    qf2_loss = F.mse_loss(qf2_a_values, next_q_value)
    return qf1_loss + qf2_loss, (qf1_a_values.detach(), qf1_loss.detach(), qf2_loss.detach())


def update_critics(data, next_q_value, qf, q_optimizer, consolidation):
    """One Adam step on critic_loss."""
    qf_loss, logged = critic_loss(data, next_q_value, qf)
    q_optimizer.zero_grad()
    qf_loss.backward()
    q_optimizer.step()
    consolidation.step()  # Euler step, Eqs. 12-14, on [u_1^(t+1/2); u_2 .. u_K]: after the gradient step
    return logged


def actor_loss_of(data, actor, qf, stddev, stddev_clip):
    """-min_i Q_i(s, a), a a clipped sample of the policy at s (straight-through: the gradient reaches the mean)."""
    actions = TruncatedNormal(actor(data["obs"]), stddev).sample(clip=stddev_clip)
    actor_loss = -torch.min(*qf(data["obs"], actions)).mean()
    return actor_loss, actor_loss.detach()


def update_actor(data, actor, qf, stddev, stddev_clip, actor_optimizer):
    """One Adam step of the actor on actor_loss_of; the critic's gradients are cleared before its next step."""
    actor_loss, logged = actor_loss_of(data, actor, qf, stddev, stddev_clip)
    actor_optimizer.zero_grad()
    actor_loss.backward(inputs=[p for p in actor.parameters() if p.requires_grad])  # none for the critic's weights
    actor_optimizer.step()
    return logged


class Functional:
    """--compile: `module` called on its parameters as plain tensors, and Adam's step as foreach ops on `optimizer`'s
    own state, so that a whole update (forward, backward by torch.func, Adam) traces as one graph
    (docs/benchmarks.md#one-graph-an-update-under---compile). The tensors are the module's parameters and the
    optimizer's state, updated in place: checkpoints and the rest of the loop see the module and its optimizer as
    ever. Built after whatever moves the parameters' storage (Consolidation), and again after the module changes (an
    injection). torch.optim.Adam's arithmetic (no weight decay), in another order than its fused kernel: the same
    numbers to rounding."""

    def __init__(self, module, optimizer=None):
        self.module, self.optimizer = module, optimizer
        self.params = {n: p.detach() for n, p in module.named_parameters()}  # the same storage: in place is theirs
        self.trained = {n: (p, self.params[n]) for n, p in module.named_parameters() if p.requires_grad}

    def __call__(self, *inputs):
        return functional_call(self.module, self.params, inputs)

    def grad(self, loss_fn):
        """(gradient, logged) of loss_fn(module) -> (loss, logged) in the trained parameters, the module called on
        the traced parameters."""
        params, trained = self.params, {n: x for n, (_, x) in self.trained.items()}
        grads, (_, logged) = grad_and_value(
            lambda t: loss_fn(lambda *x: functional_call(self.module, {**params, **t}, x)), has_aux=True)(trained)
        return list(grads.values()), logged

    def adam(self, grads):
        """One Adam step of the trained parameters along `grads` (the order of `grad`'s)."""
        trained, state = self.trained.values(), self.optimizer.state
        for p, x in trained:  # Adam's state as its first step makes it
            if p not in state:
                state[p] = dict(step=torch.tensor(0.0), exp_avg=torch.zeros_like(x), exp_avg_sq=torch.zeros_like(x))
        states, params = [state[p] for p, _ in trained], [x for _, x in trained]
        group = self.optimizer.param_groups[0]
        beta1, beta2 = group["betas"]
        m, v, steps = ([s[k] for s in states] for k in ("exp_avg", "exp_avg_sq", "step"))
        torch._foreach_add_(steps, 1)
        torch._foreach_lerp_(m, grads, 1 - beta1)
        torch._foreach_mul_(v, beta2)
        torch._foreach_addcmul_(v, grads, grads, 1 - beta2)
        for p, m_k, v_k, step in zip(params, m, v, steps):  # each its own step count (an injected head's starts later)
            step = step.double()  # the bias corrections in double, as Adam's Python floats
            denom = (v_k.sqrt() / torch.sqrt(1 - beta2**step)).add_(group["eps"])
            p.sub_(m_k / denom * (group["lr"] / (1 - beta1**step)))


def one_graph_updates(actor, qf, qf_target, q_optimizer, actor_optimizer, args):
    """--compile: the loop's update (td_target, update_critics; update_actor, soft_update) as two functions of the
    batch written for torch.func, the same losses; each compiles to one graph."""
    fa, fq = Functional(actor, actor_optimizer), Functional(qf, q_optimizer)

    def critic_step(data):
        next_q_value = td_target(data, fa, qf_target, args.stddev, args.stddev_clip)
        grads, logged = fq.grad(lambda qf: critic_loss(data, next_q_value, qf))
        fq.adam(grads)
        return logged

    def actor_step(data):
        grads, actor_loss = fa.grad(lambda actor: actor_loss_of(data, actor, fq, args.stddev, args.stddev_clip))
        fa.adam(grads)
        soft_update(qf, qf_target, args.tau)
        return actor_loss

    return critic_step, actor_step


class Compiled:
    """`fn` under torch.compile, LeanRL's fast path (docs/benchmarks.md#compiled-updates): the same function, the
    script otherwise unchanged. torch.compile compiles at the first calls (the optimizer's step again once its
    state exists), so the wall time of each function's first `warmup` calls is kept in `seconds`, left out of SPS."""

    def __init__(self, fn, cudagraphs=False, warmup=3, fullgraph=False):
        torch._inductor.config.fallback_random = True  # the plain path's random numbers, not inductor's own
        self.fn = torch.compile(fn, mode="reduce-overhead" if cudagraphs else None, fullgraph=fullgraph)
        self.warmup, self.seconds = warmup, 0.0

    def __call__(self, *args):
        if not self.warmup:
            return self.fn(*args)
        tic = time.time()
        out = self.fn(*args)
        self.warmup, self.seconds = self.warmup - 1, self.seconds + time.time() - tic
        return out


def soft_update(net, target, tau):
    with torch.no_grad():  # one foreach call: the per-tensor lerp_'s numbers, with less Python
        torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), tau)


def evaluate(policy, eval_env, copies):
    """Mean return of one deterministic episode in each of `copies`, started as eval_env would start them one after
    another (held at the training drift) and stepped side by side: one batched policy forward a step."""
    obs, returns = envs.start_episodes(eval_env, copies), np.zeros(len(copies))
    running = np.ones(len(copies), bool)
    while running.any():
        actions = policy(obs)  # every row, finished or not: the batch, and so its rounding, stays the same
        for i in np.flatnonzero(running):
            obs[i], reward, terminated, truncated, _ = copies[i].step(actions[i])
            returns[i], running[i] = returns[i] + reward, not (terminated or truncated)
    envs.end_episodes(eval_env, copies)
    return float(np.mean(returns))


def write_summary(path, summary):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2, default=str))


def save_checkpoint(path, state):
    """torch.save to a temporary file, then an atomic rename: a crash mid-write keeps the previous checkpoint."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def hms(seconds):
    seconds = int(seconds)
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


class Progress:
    """A progress line about every 10 s. Its rate (and the ETA) is measured over the last few minutes of the
    current phase only: the random-action phase before learning starts runs many times faster than training."""

    def __init__(self, total, learning_starts, step=0, interval=10.0):
        self.total, self.learning_starts, self.interval, self.last = total, learning_starts, interval, time.time()
        self.marks = deque([(self.last, step)], maxlen=30)  # (time, step), one per line: ~5 minutes

    def line(self, step, last_return, now):
        learning = step > self.learning_starts
        if self.marks and (self.marks[0][1] > self.learning_starts) != learning:
            self.marks.clear()  # a new phase: its rate starts from here
        self.marks.append((now, step))
        (t0, s0), episode = self.marks[0], "-" if last_return is None else f"{last_return:.1f}"
        rate = (step - s0) / (now - t0) if now > t0 else None
        if rate is None or rate <= 0:
            sps, eta = "-", "ETA -"
        elif learning:
            sps, eta = f"{rate:.0f}", f"ETA {hms((self.total - step) / rate)}"
        else:
            sps, eta = f"{rate:.0f}", f"learning starts in {hms((self.learning_starts - step) / rate)}"
        return (f"{step}/{self.total} ({100 * step / self.total:.1f}%) recent SPS {sps} {eta} "
                f"last episodic return {episode}")

    def __call__(self, step, last_return):
        now = time.time()
        if now - self.last >= self.interval:
            self.last = now
            print(self.line(step, last_return, now), file=sys.stderr, flush=True)


if __name__ == "__main__":
    try:
        args, checkpoint = parse_args()
    except ValueError as e:
        fail(e)
    if checkpoint:
        run_name, run_dir = checkpoint["run_name"], Path(args.resume)
    else:
        run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
        run_dir = Path(args.runs_dir) / run_name
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                   config=vars(args), name=run_name, id=run_name, resume="allow", save_code=True)
    # a resumed run drops what the interrupted one logged after its checkpoint
    writer = SummaryWriter(str(run_dir), purge_step=checkpoint["loop"]["global_step"] + 1 if checkpoint else None)
    if not checkpoint:
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n%s" % (
            "\n".join([f"|{key}|{value}|" for key, value in vars(args).items()])))

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    if args.torch_deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # cuBLAS reproducibility; before CUDA starts
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.use_deterministic_algorithms(args.torch_deterministic)
    if args.threads:  # torch's default, a thread a core, oversubscribes a machine that runs anything else
        torch.set_num_threads(args.threads)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    eval_steps, eval_returns, losses, status, error, env, eval_env = [], [], {}, "ok", None, None, None
    eval_copies = []  # built with the eval env
    global_step, n_updates, actor_loss, eval_time, last_return, start_step = 0, 0, None, 0.0, None, 0
    start_time, stop_requested, saved_step = time.time(), False, None  # saved_step: the checkpoint's step
    compiled, compile_time = [], 0.0  # --compile: the compiled functions; seconds compiling before a --resume

    def request_stop(signum, frame):
        global stop_requested
        stop_requested = True
        signal.signal(signal.SIGINT, signal.default_int_handler)  # a second Ctrl-C stops at once
        print("\nstopping at the end of this step, with a checkpoint of it (Ctrl-C again to stop now)",
              file=sys.stderr, flush=True)

    signal.signal(signal.SIGINT, request_stop)
    try:
        env_kwargs = dict(a_max=args.a_max, episodes_per_change=args.episodes_per_change)
        if args.drift_period is not None:
            env_kwargs["period"] = args.drift_period
        env = envs.make_env(args.env_id, args.drift, args.severity, args.seed, **env_kwargs)
        eval_env = envs.make_env(args.env_id, args.drift, args.severity, args.seed + 100, **env_kwargs)
        eval_copies = [envs.make_env(args.env_id, args.drift, args.severity, args.seed + 100, **env_kwargs)
                       for _ in range(args.eval_episodes)]  # eval_env's episodes, stepped side by side
        env.action_space.seed(args.seed)
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]

        actor = weight_init(Actor(obs_dim, act_dim, args.hidden_dim), args.init).to(device)
        qf = weight_init(Critic(obs_dim, act_dim, args.hidden_dim), args.init).to(device)
        qf_target = copy.deepcopy(qf)  # the target critic only: the target action comes from the live actor
        # fused Adam: one kernel a step (docs/benchmarks.md#small-widths); a compiled update traces its own
        adam = dict(fused=not (args.compile or args.cudagraphs), capturable=args.cudagraphs)
        q_optimizer = optim.Adam(list(qf.parameters()), lr=args.learning_rate, **adam)
        actor_optimizer = optim.Adam(list(actor.parameters()), lr=args.learning_rate, **adam)
        init = ([list(weight_init(Critic(obs_dim, act_dim, args.hidden_dim), args.init).parameters())
                 for _ in range(args.num_consolidation_variables - 1)]
                if args.chain == "authors" and args.independent_init else None)  # u_2..u_K: fresh critics
        consolidation = Consolidation(list(qf.parameters()),  # the whole critic; after the deepcopy
                                      args.num_consolidation_variables, args.g12, args.c1, args.consolidation_lr,
                                      fused=args.compile,  # --compile: the chain step as one compiled pass
                                      chain=args.chain, scaling=args.capacity_scaling, recall_mask=args.recall_mask,
                                      clip=args.consolidation_clip, init=init)
        rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, args.n_step, args.gamma, args.seed)
        stateful = dict(actor=actor, qf=qf, qf_target=qf_target, q_optimizer=q_optimizer,
                        actor_optimizer=actor_optimizer, rb=rb)
        if args.cudagraphs:  # the same update functions, compiled (the plain ones are the reference)
            td_target, update_critics, update_actor = compiled = [
                Compiled(fn, args.cudagraphs) for fn in (td_target, update_critics, update_actor)]
        one_graph = args.compile and not args.cudagraphs
        if one_graph:  # one graph each: the critic's update with its target; the actor's with the soft update
            critic_step, actor_step = compiled = [Compiled(fn, fullgraph=True) for fn in one_graph_updates(
                actor, qf, qf_target, q_optimizer, actor_optimizer, args)]
        stateful["consolidation"] = consolidation  # the whole chain, u_2..u_K included

        def policy(obs):
            with torch.no_grad():
                return actor(torch.as_tensor(obs, device=device)).cpu().numpy()  # a batch of observations

        sizes = [f"hidden {args.hidden_dim}", f"batch {args.batch_size}"]
        sizes.append(f"K {args.num_consolidation_variables} ({args.chain} chain)")
        print(f"{args.exp_name}: {args.env_id}, drift {args.drift} ({args.severity}), seed {args.seed}, "
              f"device {device}, {', '.join(sizes)}, {args.total_timesteps} steps; run folder {run_dir}"
              + (f"; resumed at step {checkpoint['loop']['global_step']}" if checkpoint else ""),
              file=sys.stderr, flush=True)
        if device.type == "cpu" and max(args.hidden_dim, args.batch_size) >= 1024:  # the paper's sizes
            x, a, tic = torch.ones(args.batch_size, obs_dim), torch.ones(args.batch_size, act_dim), time.time()
            for _ in range(3):
                torch.stack(qf(x, a)).sum().backward()
            qf.zero_grad()  # ~2 such timed passes an update (the critic's step, and the actor's through the critic)
            updates = (args.total_timesteps - args.learning_starts) / args.train_frequency
            estimate = (time.time() - tic) / 3 * 2 * updates
            print(f"warning: paper-scale networks on the CPU: roughly {hms(estimate)} for {args.total_timesteps} "
                  f"steps; for a CPU run try --hidden-dim 256 --batch-size 256 --total-timesteps 50000",
                  file=sys.stderr)

        if checkpoint:  # everything as it was at the end of the checkpoint's step, the running episode included
            for name, obj in stateful.items():
                obj.load_state_dict(checkpoint[name])
            env.unwrapped.load_state_dict(checkpoint["env"])
            eval_env.unwrapped.load_state_dict(checkpoint["eval_env"])
            (start_step, n_updates, actor_loss, last_return, eval_steps, eval_returns, losses, eval_time,
             compile_time, elapsed) = (checkpoint["loop"][k] for k in (
                 "global_step", "n_updates", "actor_loss", "last_return", "eval_steps", "eval_returns", "losses",
                 "eval_time", "compile_time", "elapsed"))
            start_time, rng = time.time() - elapsed, checkpoint["rng"]
            random.setstate(rng["python"])
            np.random.set_state(rng["numpy"])
            torch.set_rng_state(rng["torch"])
            if rng["cuda"] is not None:
                torch.cuda.set_rng_state_all(rng["cuda"])
            obs, episode_return, episode_length = (checkpoint["loop"][k] for k in ("obs", "episode_return",
                                                                                  "episode_length"))
            saved_step = start_step
        else:
            obs, info = env.reset(seed=args.seed)
            eval_env.reset(seed=args.seed + 100)
            episode_return, episode_length = 0.0, 0
        every = args.checkpoint_frequency or math.inf  # a checkpoint at the first episode end after each multiple
        next_checkpoint = checkpoint["loop"]["next_checkpoint"] if checkpoint else every  # Ctrl-C's skips none
        checkpoint_due = False
        progress = Progress(args.total_timesteps, args.learning_starts, start_step)
        for global_step in range(start_step + 1, args.total_timesteps + 1):
            # ALGO LOGIC: put action logic here
            if global_step <= args.learning_starts:
                action = env.action_space.sample()
            else:
                with torch.no_grad():
                    mean = actor(torch.as_tensor(obs, device=device)[None])[0]
                    action = TruncatedNormal(mean, args.stddev).sample().cpu().numpy()  # no clip of the noise

            next_obs, reward, terminated, truncated, info = env.step(action)
            rb.add(obs, next_obs, action, reward, terminated, truncated)
            obs, episode_return, episode_length = next_obs, episode_return + reward, episode_length + 1
            if terminated or truncated:
                if not args.progress:
                    print(f"global_step={global_step}, episodic_return={episode_return:.1f}")
                writer.add_scalar("charts/episodic_return", episode_return, global_step)
                writer.add_scalar("charts/episodic_length", episode_length, global_step)
                writer.add_scalar("drift/value", info["drift"], global_step)
                last_return, episode_return, episode_length = episode_return, 0.0, 0
                checkpoint_due = global_step >= next_checkpoint
                obs, info = env.reset()
            elif global_step % 100 == 0:
                writer.add_scalar("drift/value", info["drift"], global_step)

            # ALGO LOGIC: training.
            if global_step > args.learning_starts and global_step % args.train_frequency == 0:
                data = {k: torch.as_tensor(v, device=device) for k, v in rb.sample(args.batch_size).items()}
                n_updates += 1
                if one_graph:  # the same update as the four lines below, each half one compiled graph
                    qf1_a_values, qf1_loss, qf2_loss = critic_step(data)
                    consolidation.step()  # Eqs. 12-14, after the gradient step (--compile: its own compiled pass)
                    actor_loss = actor_step(data)  # no delay
                else:
                    next_q_value = td_target(data, actor, qf_target, args.stddev, args.stddev_clip)
                    qf1_a_values, qf1_loss, qf2_loss = update_critics(data, next_q_value, qf, q_optimizer,
                                                                      consolidation)

                    actor_loss = update_actor(data, actor, qf, args.stddev, args.stddev_clip, actor_optimizer)
                    soft_update(qf, qf_target, args.tau)

                if n_updates % 100 == 0:
                    logged = {"losses/qf1_values": qf1_a_values.mean(), "losses/qf1_loss": qf1_loss,
                              "losses/qf2_loss": qf2_loss, "losses/qf_loss": (qf1_loss + qf2_loss) / 2.0}
                    if actor_loss is not None:
                        logged["losses/actor_loss"] = actor_loss
                    logged.update({f"consolidation/u{k}_distance": d
                                   for k, d in enumerate(consolidation.distances(), 2)})
                    for tag, value in logged.items():
                        if not torch.isfinite(value):
                            raise RuntimeError(f"non-finite {tag} at step {global_step}: {value.item()}")
                        losses[tag] = value.item()
                        writer.add_scalar(tag, losses[tag], global_step)
                    not_training = eval_time + compile_time + sum(fn.seconds for fn in compiled)
                    sps = int(global_step / (time.time() - start_time - not_training))
                    writer.add_scalar("charts/SPS", sps, global_step)

            if global_step % args.eval_frequency == 0 or global_step == args.total_timesteps:
                eval_start = time.time()
                envs.match_drift(eval_env, env)
                eval_returns.append(evaluate(policy, eval_env, eval_copies))
                eval_steps.append(global_step)
                writer.add_scalar("eval/episodic_return", eval_returns[-1], global_step)
                writer.add_scalar("eval/auc", float(np.trapezoid(eval_returns, eval_steps)), global_step)
                eval_time += time.time() - eval_start

            if checkpoint_due or stop_requested:  # a periodic one at an episode's end, Ctrl-C's at any step
                next_checkpoint = (global_step // every + 1) * every if checkpoint_due else next_checkpoint
                writer.flush()  # what was logged up to here is kept; a resumed run purges only later steps
                save_checkpoint(run_dir / "checkpoint.pt", dict(
                    args=dataclasses.asdict(args), run_name=run_name,
                    **{name: obj.state_dict() for name, obj in stateful.items()},
                    env=env.unwrapped.state_dict(), eval_env=eval_env.unwrapped.state_dict(),
                    rng=dict(python=random.getstate(), numpy=np.random.get_state(), torch=torch.get_rng_state(),
                             cuda=torch.cuda.get_rng_state_all() if device.type == "cuda" else None),
                    loop=dict(global_step=global_step, n_updates=n_updates, actor_loss=actor_loss,
                              last_return=last_return, eval_steps=eval_steps, eval_returns=eval_returns, losses=losses,
                              obs=obs, episode_return=episode_return, episode_length=episode_length,
                              next_checkpoint=next_checkpoint,
                              eval_time=eval_time, compile_time=compile_time + sum(fn.seconds for fn in compiled),
                              elapsed=time.time() - start_time)))
                checkpoint_due, saved_step = False, global_step
                if stop_requested:
                    status = "interrupted"
                    break
            if args.progress:
                progress(global_step, last_return)

        if args.save_model and status == "ok":  # the live parameters (a copy: no view into anything larger)
            model = {name: {k: v.clone() for k, v in net.state_dict().items()}
                     for name, net in (("actor", actor), ("qf", qf))}
            torch.save(model, run_dir / f"{args.exp_name}.pt")
            print(f"model saved to {run_dir / f'{args.exp_name}.pt'}", file=sys.stderr)
    except KeyboardInterrupt:  # a second Ctrl-C: stop now; the last checkpoint (if any) stays
        status = "interrupted"
    except BaseException as e:
        status, error = "failed", f"{type(e).__name__}: {e}"
        raise
    finally:
        wall_time, compiling = time.time() - start_time, compile_time + sum(fn.seconds for fn in compiled)
        write_summary(run_dir / "summary.json", dict(
            status=status, error=error, final_eval_return=eval_returns[-1] if eval_returns else None,
            auc=float(np.trapezoid(eval_returns, eval_steps)) if eval_returns else None,
            sps=global_step / max(wall_time - eval_time - compiling, 1e-9), wall_time_s=wall_time,
            eval_time_s=eval_time, compile_time_s=compiling,
            global_step=global_step, n_updates=n_updates, device=str(device), losses=losses,
            physics_errors=env.unwrapped.physics_errors if env else 0,
            eval_physics_errors=eval_env.unwrapped.physics_errors if eval_env else 0,
            eval_steps=eval_steps, eval_returns=eval_returns, args=dataclasses.asdict(args)))
        writer.close()
        for opened in (env, eval_env, *eval_copies):
            if opened is not None:
                opened.close()
    if status == "interrupted":
        where = (f"the checkpoint holds step {saved_step}; resume with: python {sys.argv[0]} --resume {run_dir}"
                 if saved_step is not None else "no checkpoint was written yet")
        print(f"interrupted at step {global_step}; {where}", file=sys.stderr)
        sys.exit(130)
    (run_dir / "checkpoint.pt").unlink(missing_ok=True)  # finished: nothing to resume
    final = "-" if not eval_returns else f"{eval_returns[-1]:.1f}"
    print(f"done: final eval return {final}; summary in {run_dir / 'summary.json'}", file=sys.stderr)
