"""Simple SF + online EWC of the SF network (the paper's "SF + EWC") on slippery 3D four rooms.

Online EWC of the whole SF network, encoder and SF head, not w (paper Appendix "Elastic Weight Consolidation";
docs/ewc.md): every L_psi update adds (lambda / 2) sum_i F_i (theta_i - theta*_i)^2 to its TD loss; every
--ewc-interval env steps F <- gamma F + g^2 (g: that update's L_psi gradient), theta* <- theta. The rest is dqn_sf.py:

The SF agent of the paper's four-rooms experiments (Section 5, "What should be stabilized"; Section 3.2,
Eqs. 4-7; Appendix "Agents"), over the task schedule T1, T2, T1, T2 (5M env steps each; task 2 reverses the
rewards of task 1). The env owns the schedule and the drift; this script reads info["drift"] and info["task"].
Details, metrics and deviations: docs/fourrooms.md.

    Q(s, a, w) = psi(s, a, w)^T w,  phi_bar(s) = rep(s) / |rep(s)| (stop-gradient), w a learned vector.
    L_w   = 0.5 (r_{t+1} - phi_bar(s_{t+1})^T w)^2          (Eq. 5: trains w only)
    L_psi = 0.5 (y - psi(s_t, a_t, w)^T w)^2                (Eq. 6: trains psi only)
    y = sum_{j<k} gamma^j r_{t+j+1} + gamma^k psi_target(s_{t+k}, a', w)^T w,  a' = argmax_b Q(s_{t+k}, b, w),
    k = min(n, steps to the episode end); no bootstrap when the episode terminated within the k steps.

    python algorithms/dqn_sf_ewc.py --drift periodic --severity severe --seed 1  # paper scale: 20M steps, a GPU
    python algorithms/dqn_sf_ewc.py --total-timesteps 400 --steps-per-task 200 --learning-starts 50 \
        --train-frequency 2 --batch-size 8 --buffer-size 1000 --eval-frequency 200 --eval-steps 50 \
        --obs-size 16  # a CPU check
    python algorithms/dqn_sf_ewc.py --resume runs/<run folder>  # continue an interrupted run from its checkpoint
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
from typing import Literal, NamedTuple, Optional

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.tensorboard import SummaryWriter

sys.path.append(str(Path(__file__).resolve().parent.parent))
try:  # the shared modules: a copied script needs them beside it
    import envs  # noqa: E402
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
    """seed of the experiment (torch, numpy, random, the env's drift and slips; eval env: seed + 100)"""
    torch_deterministic: bool = True
    """if toggled, deterministic torch algorithms (`torch.use_deterministic_algorithms`, cudnn, cuBLAS workspace)"""
    cuda: bool = True
    """if toggled, cuda will be enabled when available"""
    compile: bool = False
    """if toggled, torch.compile the update functions (opt-in fast path; its compile time is left out of SPS)"""
    cudagraphs: bool = False
    """if toggled, also replay the compiled updates as CUDA graphs (mode "reduce-overhead"; CUDA only)"""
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
    checkpoint_frequency: int = 1_000_000
    """env steps between checkpoints (written at the first episode end after each multiple; 0: none)"""
    resume: Optional[str] = None
    """a run folder to continue from its checkpoint.pt, with that run's saved arguments"""

    # Environment (paper Appendix "Environments: Slippery 3D Four Rooms", table "3D Slippery Four Rooms
    # Environment Specific Parameters"; docs/envs.md)
    env_id: str = "fourrooms"
    """the environment id: only `fourrooms` (slippery 3D four rooms) for this script"""
    drift: Literal["periodic", "nonperiodic", "ou", "none"] = "periodic"
    """drift process of the slip probability"""
    severity: Literal["mild", "moderate", "severe"] = "severe"
    """drift amplitude: 25 / 50 / 100 % of max_slip"""
    tasks: tuple[int, ...] = (1, 2, 1, 2)
    """the task schedule (1: green +1 / yellow -1, 2: reversed); e.g. `--tasks 1` for task 1 only"""
    steps_per_task: int = 5_000_000
    """env steps of each task segment of the schedule"""
    max_slip: float = 0.45
    """the largest slip probability (at severe); slip p_t lies in [0, max_slip * severity]"""
    obs_size: int = 84
    """height and width of the rendered RGB observation (the paper: 84)"""
    max_episode_steps: int = 4000
    """episodes truncate after this many steps"""

    # Algorithm (paper table "3D Slippery Four Rooms Environment Specific Parameters"; docs/fourrooms.md)
    total_timesteps: Optional[int] = None
    """total env steps of the run; None: len(tasks) * steps_per_task"""
    learning_rate: float = 1e-4
    """the learning rate of the SF network's Adam optimizer (encoder + SF head)"""
    w_learning_rate: float = 1e-3
    """the learning rate of w's Adam optimizer (paper table "3D Slippery Four Rooms ...": task learning rate)"""
    buffer_size: int = 100_000
    """replay memory size in frames (one frame a slot; each episode end takes one slot without a transition)"""
    gamma: float = 0.99
    """the discount factor gamma"""
    n_step: int = 10
    """n of the n-step returns"""
    target_network_frequency: int = 1000
    """env steps between hard copies of the Q network into the target network"""
    batch_size: int = 32
    """the batch size of sample from the replay memory"""
    start_e: float = 1.0
    """the starting epsilon for exploration"""
    end_e: float = 0.1
    """the ending epsilon for exploration"""
    exploration_steps: int = 1_000_000
    """env steps over which epsilon decays linearly from start_e to end_e"""
    learning_starts: int = 5000
    """env steps before learning starts"""
    train_frequency: int = 16
    """env steps between gradient updates"""
    feature_dim: int = 128
    """width of the encoder's output layer rep = ReLU(Linear(feature_dim)): the dimension of phi, psi and w"""
    hidden_dim: int = 256
    """width of the hidden layer of the SF head [rep, w] -> hidden_dim -> |A| * feature_dim"""
    init: Literal["lecun", "pytorch"] = "lecun"
    """initial weights: the authors' (flax's default, LeCun normal, biases 0) or PyTorch's (docs/fourrooms.md)"""

    # Online EWC (paper Appendix "Elastic Weight Consolidation"; docs/ewc.md)
    ewc_lambda: float = 10.0
    """lambda of the penalty (lambda / 2) sum_i F_i (theta_i - theta*_i)^2 (the authors' four-rooms yaml; paper: 25)"""
    ewc_interval: int = 10_000
    """env steps between Fisher updates (F <- decay F + g^2, theta* <- theta); a multiple of --train-frequency"""
    ewc_decay: float = 0.9
    """decay gamma of the online Fisher, F <- gamma F + g^2 (Schwarz et al. 2018; authors' four-rooms yaml)"""

    # Evaluation (docs/fourrooms.md, "Metrics")
    eval_frequency: int = 100_000
    """env steps between evaluations (one more at the end of training)"""
    eval_steps: int = 20_000
    """env steps of each evaluation"""
    eval_epsilon: float = 0.1
    """epsilon of the evaluation policy"""
    good_episode_length: int = 1000
    """steps_to_threshold: first evaluation of a segment with mean episode length below this (and return > 0)"""


def validate(args):
    """Refuse bad input before any work (ValueError saying what is wrong)."""
    if args.threads < 0:
        raise ValueError(f"--threads must be >= 0 (0: torch's default), got {args.threads}")
    envs.check_env_id(args.env_id)
    if args.env_id != envs.FOURROOMS:
        raise ValueError(f"this script runs slippery four rooms only (--env-id {envs.FOURROOMS}), got {args.env_id!r}")
    if not args.tasks or any(task not in (1, 2) for task in args.tasks):
        raise ValueError(f"--tasks must be a non-empty sequence of 1 and 2, got {args.tasks}")
    positive = ["total_timesteps", "steps_per_task", "buffer_size", "n_step", "target_network_frequency", "batch_size",
                "exploration_steps", "train_frequency", "feature_dim", "hidden_dim", "eval_frequency", "eval_steps",
                "max_episode_steps", "good_episode_length", "learning_rate", "w_learning_rate"]
    positive += ["ewc_lambda", "ewc_interval"]
    for name in positive:
        if not getattr(args, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    for name in ["checkpoint_frequency"]:
        if not getattr(args, name) >= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if not args.n_step <= args.learning_starts < args.total_timesteps:  # n steps: a first complete window
        raise ValueError(f"--learning-starts ({args.learning_starts}) must be in [n_step ({args.n_step}), "
                         f"--total-timesteps ({args.total_timesteps}))")
    if args.buffer_size < args.n_step + 2:
        raise ValueError(f"--buffer-size must be >= n_step + 2 = {args.n_step + 2}, got {args.buffer_size}")
    if args.batch_size > args.buffer_size:
        raise ValueError(f"--batch-size ({args.batch_size}) must be <= --buffer-size ({args.buffer_size})")
    if args.ewc_interval % args.train_frequency != 0 or not 0 <= args.ewc_decay <= 1:
        raise ValueError("--ewc-interval must be a multiple of --train-frequency, and --ewc-decay in [0, 1]")
    if not 0 < args.gamma <= 1:
        raise ValueError(f"--gamma must be in (0, 1], got {args.gamma}")
    if not 0 <= args.end_e <= args.start_e <= 1 or not 0 <= args.eval_epsilon <= 1:
        raise ValueError("epsilons must satisfy 0 <= end_e <= start_e <= 1 and 0 <= eval_epsilon <= 1")
    if not 0 <= args.max_slip <= 1:
        raise ValueError(f"--max-slip must be in [0, 1], got {args.max_slip}")
    if args.obs_size < 8:
        raise ValueError(f"--obs-size must be >= 8, got {args.obs_size}")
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
        args = Args(**{**checkpoint["args"], "progress": args.progress, "resume": args.resume})
    if args.total_timesteps is None:
        args.total_timesteps = len(args.tasks) * args.steps_per_task
    validate(args)
    envs.check_writable(args.resume or args.runs_dir, "--resume" if args.resume else "--runs-dir")  # before any work
    return args, checkpoint


# ----------------------------------------------------------------------------------------------------------
# Replay memory for pixels: uint8, each frame stored once, n-step returns computed at sampling
# ----------------------------------------------------------------------------------------------------------
class Batch(NamedTuple):
    observations: np.ndarray  # S_t, uint8 (B, H, W, C)
    actions: np.ndarray  # A_t, the action the agent chose (not the slipped one the env executed)
    rewards: np.ndarray  # R_{t+1}
    next_observations: np.ndarray  # S_{t+1}
    returns: np.ndarray  # sum_{j<k} gamma^j R_{t+j+1}, k = min(n, steps to the end of the episode)
    bootstrap_observations: np.ndarray  # S_{t+k}
    discounts: np.ndarray  # gamma^k, or 0 where the episode terminated within the k steps


class ReplayBuffer:
    """Slot i holds a frame and, once the agent acted on it, that step (action, reward, terminated, ended);
    the frame the step led to is in slot i + 1 (mod capacity), so each frame is stored once. An episode's
    final observation takes a slot with no step (never sampled) and the next reset observation the slot
    after it. `capacity` counts slots: the memory holds capacity minus (episode ends in it) transitions.
    A slot can be sampled once its k-step window (k = n, fewer where the episode ends first) is written;
    slots are overwritten oldest first, so a window is never half old, half new."""

    ARRAYS = ("frames", "actions", "rewards", "acted", "terminated", "ended", "written")

    def __init__(self, capacity, obs_shape, n_step, gamma, rng):
        if capacity < n_step + 2:
            raise ValueError(f"capacity must be >= n_step + 2, got {capacity} for n_step {n_step}")
        self.capacity, self.n_step, self.rng = capacity, n_step, rng
        self.frames = np.zeros((capacity, *obs_shape), dtype=np.uint8)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.acted = np.zeros(capacity, dtype=bool)  # the slot has a step (False: an episode's last frame)
        self.terminated = np.zeros(capacity, dtype=bool)  # that step terminated the episode
        self.ended = np.zeros(capacity, dtype=bool)  # that step ended the episode (terminated or truncated)
        self.written = np.full(capacity, -1, dtype=np.int64)  # running number of the frame in the slot
        self.frames_written = 0  # the next frame goes to slot frames_written % capacity
        self.in_episode = False
        self.discount_powers = (gamma ** np.arange(n_step + 1)).astype(np.float32)

    def _write_frame(self, obs):
        i = self.frames_written % self.capacity
        self.frames[i], self.written[i] = obs, self.frames_written
        self.acted[i] = self.terminated[i] = self.ended[i] = False
        self.frames_written += 1

    def start_episode(self, obs):
        """Store the first observation of an episode."""
        if self.in_episode:
            raise RuntimeError("start_episode called inside an episode: end it with add(..., terminated or truncated)")
        self._write_frame(obs)
        self.in_episode = True

    def add(self, action, reward, next_obs, terminated, truncated):
        """Store the step taken from the latest frame and the frame it led to."""
        if not self.in_episode:
            raise RuntimeError("add called before start_episode")
        i = (self.frames_written - 1) % self.capacity
        self.actions[i], self.rewards[i], self.acted[i] = action, reward, True
        self.terminated[i], self.ended[i] = terminated, terminated or truncated
        self._write_frame(next_obs)
        self.in_episode = not (terminated or truncated)

    def _windows(self, idx):
        """The n slots from each index, the number k of steps used and whether each index can be sampled."""
        window = (idx[:, None] + np.arange(self.n_step)) % self.capacity
        ended = self.ended[window]
        k = np.where(ended.any(1), ended.argmax(1) + 1, self.n_step)  # up to the first episode end
        # Flags read past the newest frame are stale, but any k they give fails the written check.
        valid = self.acted[idx] & (self.written[idx] + k <= self.frames_written - 1)
        return window, k, valid

    def _sample_indices(self, batch_size):
        size = min(self.frames_written, self.capacity)
        idx = self.rng.integers(0, size, batch_size)
        for _ in range(64):  # rejection: invalid slots are a few n near the newest frame and episode ends
            _, _, valid = self._windows(idx)
            if valid.all():
                return idx
            idx[~valid] = self.rng.integers(0, size, int((~valid).sum()))
        candidates = np.flatnonzero(self._windows(np.arange(size))[2])
        if len(candidates) == 0:
            raise RuntimeError("the replay memory holds no complete n-step window yet")
        return self.rng.choice(candidates, batch_size)

    def sample(self, batch_size):
        idx = self._sample_indices(batch_size)
        window, k, _ = self._windows(idx)
        used = np.arange(self.n_step) < k[:, None]
        returns = (self.rewards[window] * self.discount_powers[: self.n_step] * used).sum(1, dtype=np.float32)
        terminated = self.terminated[window[np.arange(batch_size), k - 1]]
        discounts = np.where(terminated, 0.0, self.discount_powers[k]).astype(np.float32)
        return Batch(self.frames[idx], self.actions[idx], self.rewards[idx], self.frames[(idx + 1) % self.capacity],
                     returns, self.frames[(idx + k) % self.capacity], discounts)

    def state_dict(self):
        """The filled slots (as tensors sharing the arrays' memory: torch.save writes them without a copy, so
        save before the next add), the counters and the sampler's RNG."""
        size = min(self.frames_written, self.capacity)
        arrays = {name: torch.from_numpy(getattr(self, name)[:size]) for name in self.ARRAYS}
        return {**arrays, "capacity": self.capacity, "n_step": self.n_step, "frames_written": self.frames_written,
                "in_episode": self.in_episode, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state):
        if (state["capacity"], state["n_step"]) != (self.capacity, self.n_step):
            raise ValueError(f"state of a memory with capacity {state['capacity']} and n_step {state['n_step']}, "
                             f"this one has {self.capacity} and {self.n_step}")
        size = len(state["frames"])
        for name in self.ARRAYS:
            getattr(self, name)[:size] = state[name].numpy()
        self.written[size:], self.acted[size:], self.ended[size:] = -1, False, False  # never written
        self.frames_written, self.in_episode = state["frames_written"], state["in_episode"]
        self.rng.bit_generator.state = state["rng"]


# ----------------------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------------------
def weight_init(net, init):
    """init "lecun": the authors' init (flax's default), every nn.Linear and nn.Conv2d weight LeCun normal (a normal
    truncated at 2 std, variance 1 / fan_in, as jax's lecun_normal) and its bias 0; "pytorch": PyTorch's default
    init, untouched. Returns net."""
    for module in net.modules():
        if init == "lecun" and isinstance(module, (nn.Linear, nn.Conv2d)):
            std = (1 / module.weight[0].numel()) ** 0.5 / 0.87962566103423978  # the truncation's variance correction
            nn.init.trunc_normal_(module.weight, std=std, a=-2 * std, b=2 * std)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
    return net


class Encoder(nn.Module):
    """4 x (32 filters, 3x3; strides 2, 1, 1, 1; padding 1 as the authors' SAME) on pixels / 255, then
    rep = ReLU(Linear(feature_dim)) (docs/fourrooms.md, "Implementation details")."""

    def __init__(self, obs_shape, feature_dim):
        super().__init__()
        channels = obs_shape[-1]
        self.conv = nn.Sequential(
            nn.Conv2d(channels, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1, padding=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1, padding=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1, padding=1), nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            conv_dim = self.conv(torch.zeros(1, channels, *obs_shape[:2])).shape[1]
        self.fc = nn.Sequential(nn.Linear(conv_dim, feature_dim), nn.ReLU())

    def forward(self, x):  # x: uint8 (B, H, W, C)
        return self.fc(self.conv(x.permute(0, 3, 1, 2).float() / 255.0))


class SFNetwork(nn.Module):
    """Simple SF, four rooms (docs/fourrooms.md, "Implementation details"): rep = encoder(s);
    psi(s, ., w) = head([rep, w]) with head = Linear(hidden_dim) -> ReLU -> Linear(|A| d);
    Q(s, ., w) = psi(s, ., w)^T w; phi_bar = rep / |rep|."""

    def __init__(self, obs_shape, n_actions, feature_dim, hidden_dim):
        super().__init__()
        self.n_actions, self.feature_dim = n_actions, feature_dim
        self.encoder = Encoder(obs_shape, feature_dim)
        self.sf_head = nn.Sequential(nn.Linear(2 * feature_dim, hidden_dim), nn.ReLU(),
                                     nn.Linear(hidden_dim, n_actions * feature_dim))

    def sf(self, x, w):
        """psi(s, ., w): (B, |A|, d)."""
        rep = self.encoder(x)
        psi = self.sf_head(torch.cat([rep, w.expand(len(rep), -1)], 1))
        return psi.view(-1, self.n_actions, self.feature_dim)

    def forward(self, x, w):
        """Q(s, ., w) = psi(s, ., w)^T w: (B, |A|)."""
        return self.sf(x, w) @ w

    @torch.no_grad()
    def features(self, x):
        """phi_bar(s) = rep(s) / |rep(s)|, the basis features, with no gradient (the stop-gradient of Eq. 5)."""
        return F.normalize(self.encoder(x), dim=1)


def linear_schedule(start_e: float, end_e: float, duration: int, t: int):
    slope = (end_e - start_e) / duration
    return max(slope * t + start_e, end_e)


class EWC:
    """Online EWC (paper Appendix "Elastic Weight Consolidation"; Schwarz et al. 2018) of `params`, flat: a diagonal
    Fisher F and an anchor theta*, F <- decay F + g^2 and theta* <- theta every `interval` env steps (update_fisher)."""

    def __init__(self, params, lam, interval, decay):
        self.params, self.lam, self.interval, self.decay = list(params), lam, interval, decay
        self.anchor = nn.utils.parameters_to_vector(self.params).detach().clone()
        self.fisher = torch.zeros_like(self.anchor)  # F = 0: the penalty is 0 until the first Fisher update

    def due(self, step):
        return step % self.interval == 0  # env step `step` updates the Fisher

    def penalty(self):
        """(lambda / 2) sum_i F_i (theta_i - theta*_i)^2 at the live parameters (logged; its gradient is below)."""
        return 0.5 * self.lam * (self.fisher * (nn.utils.parameters_to_vector(self.params) - self.anchor) ** 2).sum()

    @torch.no_grad()
    def add_penalty_grad(self, grads=None):
        """p.grad (or grads) += lambda F (theta - theta*): the penalty's gradient, one pass a parameter (autograd: 4x
        the time)."""
        sizes = [p.numel() for p in self.params]
        grads = [p.grad for p in self.params] if grads is None else grads
        for p, g, f, a in zip(self.params, grads, self.fisher.split(sizes), self.anchor.split(sizes)):
            g.addcmul_(f.view_as(p), p - a.view_as(p), value=self.lam)

    @torch.no_grad()
    def update_fisher(self, grads):
        """F <- decay F + g^2, theta* <- theta (the parameters g was taken at)."""
        g = nn.utils.parameters_to_vector(grads)
        self.fisher, self.anchor = self.decay * self.fisher + g * g, nn.utils.parameters_to_vector(self.params)

    def state_dict(self):
        return {"fisher": self.fisher.clone(), "anchor": self.anchor.clone()}

    def load_state_dict(self, state):
        self.fisher, self.anchor = state["fisher"].to(self.anchor), state["anchor"].to(self.anchor)


def td_target(data, sf_network, target_network, w):
    """Double Q on the n-step return through Q = psi^T w (w a constant here): the online network picks a', the
    target network rates it, y = R^(k) + gamma^k psi_target(s_{t+k}, a', w)^T w (gamma^k = 0 after a terminal)."""
    with torch.no_grad():
        next_actions = sf_network(data.bootstrap_observations, w).argmax(1, keepdim=True)
        target_q = target_network(data.bootstrap_observations, w).gather(1, next_actions).squeeze(1)
        return data.returns + data.discounts * target_q


def update_sf(data, next_q_value, sf_network, w, optimizer, ewc, step):
    """One Adam step of the SF network (encoder + SF head) on L_psi = 0.5 (y - psi(s_t, a_t, w)^T w)^2 (Eq. 6);
    w is a constant in it (input and readout): L_psi trains psi only."""
    old_val = sf_network(data.observations, w.detach()).gather(1, data.actions[:, None]).squeeze(1)
    loss = 0.5 * F.mse_loss(old_val, next_q_value)

    optimizer.zero_grad()
    loss.backward()
    g = [p.grad.clone() for p in ewc.params] if ewc.due(step) else None  # the TD loss's own gradient at theta_t
    ewc.add_penalty_grad()  # with the F and anchor of before this update: p.grad is now that of L_TD + penalty
    if g is not None:
        ewc.update_fisher(g)  # F <- gamma F + g^2, theta* <- theta_t: g and theta* from before the step
    optimizer.step()
    return old_val.detach(), loss.detach()


def update_w(data, sf_network, w, w_optimizer):
    """One Adam step of w on L_w = 0.5 (R_{t+1} - phi_bar(S_{t+1})^T w)^2 (Eq. 5), on the stop-gradient basis
    features of the network as it is after its own step: L_w trains w only."""
    phi = sf_network.features(data.next_observations)
    reward_loss = 0.5 * ((data.rewards - phi @ w) ** 2).mean()
    w_optimizer.zero_grad()
    reward_loss.backward()
    w_optimizer.step()
    return reward_loss.detach()


class Compiled:
    """`fn` under torch.compile, LeanRL's fast path (docs/benchmarks.md#compiled-updates): the same function, the
    script otherwise unchanged. torch.compile compiles at the first calls (the optimizer's step again once its
    state exists), so the wall time of each function's first `warmup` calls is kept in `seconds`, left out of SPS."""

    def __init__(self, fn, cudagraphs=False, warmup=3):
        torch._inductor.config.fallback_random = True  # the plain path's random numbers, not inductor's own
        self.fn = torch.compile(fn, mode="reduce-overhead" if cudagraphs else None)
        self.warmup, self.seconds = warmup, 0.0

    def __call__(self, *args):
        if not self.warmup:
            return self.fn(*args)
        tic = time.time()
        out = self.fn(*args)
        self.warmup, self.seconds = self.warmup - 1, self.seconds + time.time() - tic
        return out


def segment_of(step, steps_per_task, num_segments):
    """The task segment of the schedule that env step `step` (1-based) belongs to. An evaluation after step
    k * steps_per_task runs the policy trained on segment k - 1 (on its task), so it belongs to segment k - 1."""
    return min((step - 1) // steps_per_task, num_segments - 1)


def evaluate(q_values, eval_env, train_env, task, steps, epsilon, rng, device):
    """Run the epsilon-greedy policy for `steps` env steps on `task` under the training env's current slip
    value, held fixed (the training drift does not advance). Returns the mean return and length over the
    episodes completed in the window (the unfinished last one is dropped; if none completed, the unfinished
    one is reported) and the number completed."""
    state = envs.match_drift(eval_env, train_env)
    eval_env.get_wrapper_attr("hold")(state["drift"], task)  # at a switch: the task the policy was trained on
    obs, _ = eval_env.reset()
    returns, lengths, episode_return, episode_length = [], [], 0.0, 0
    for step in range(steps):
        if rng.random() < epsilon:
            action = int(rng.integers(eval_env.action_space.n))
        else:
            with torch.no_grad():
                action = int(q_values(torch.as_tensor(obs[None], device=device)).argmax(1).item())
        obs, reward, terminated, truncated, _ = eval_env.step(action)
        episode_return, episode_length = episode_return + reward, episode_length + 1
        if terminated or truncated:
            returns.append(episode_return)
            lengths.append(episode_length)
            episode_return, episode_length = 0.0, 0
            if step < steps - 1:
                obs, _ = eval_env.reset()
    completed = len(returns)
    if completed == 0:
        returns, lengths = [episode_return], [episode_length]
    return float(np.mean(returns)), float(np.mean(lengths)), completed


def steps_to_threshold(history, steps_per_task, num_segments, last_step, threshold, length_only=False):
    """Per task segment that ran (up to env step `last_step`): env steps from the segment start to its first
    evaluation with a completed episode, mean episode length below `threshold` and, unless `length_only` (the
    paper's figure), mean return > 0 (the right box, not the wrong one); None if never. An evaluation at a
    switch belongs to the segment before it (see segment_of)."""
    ran = segment_of(last_step, steps_per_task, num_segments) + 1 if last_step > 0 else 0
    result = [None] * ran
    for step, mean_return, length, completed in zip(history["eval_steps"], history["eval_returns"],
                                                    history["eval_lengths"], history["eval_episodes"]):
        segment = segment_of(step, steps_per_task, num_segments)
        good = completed > 0 and length < threshold and (length_only or mean_return > 0)
        if segment < ran and result[segment] is None and good:
            result[segment] = step - segment * steps_per_task
    return result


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

    history = dict(eval_steps=[], eval_returns=[], eval_lengths=[], eval_episodes=[], eval_tasks=[])
    losses, status, error, env, eval_env = {}, "ok", None, None, None
    global_step, n_updates, eval_time, last_return, start_step = 0, 0, 0.0, None, 0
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
        env_kwargs = dict(tasks=args.tasks, steps_per_task=args.steps_per_task, max_slip=args.max_slip,
                          obs_size=args.obs_size, max_episode_steps=args.max_episode_steps)
        env = envs.make_env(args.env_id, args.drift, args.severity, args.seed, **env_kwargs)
        eval_env = envs.make_env(args.env_id, args.drift, args.severity, args.seed + 100, **env_kwargs)
        env.action_space.seed(args.seed)
        obs_shape, n_actions = env.observation_space.shape, int(env.action_space.n)  # a Python int, for torch.compile

        sf_network = weight_init(SFNetwork(obs_shape, n_actions, args.feature_dim, args.hidden_dim),
                                 args.init).to(device)
        target_network = copy.deepcopy(sf_network)
        # fused Adam: one kernel a step (docs/benchmarks.md#small-widths); a compiled update traces its own
        adam = dict(fused=not (args.compile or args.cudagraphs), capturable=args.cudagraphs)
        optimizer = torch.optim.Adam(sf_network.parameters(), lr=args.learning_rate, **adam)
        w = torch.rand(args.feature_dim, device=device)  # the authors' init: uniform [0, 1)^d, unit norm
        w = nn.Parameter(w / w.norm())
        w_optimizer = torch.optim.Adam([w], lr=args.w_learning_rate, **adam)
        rb = ReplayBuffer(args.buffer_size, obs_shape, args.n_step, args.gamma, np.random.default_rng(args.seed))
        eval_rng = np.random.default_rng(args.seed + 100)
        stateful = dict(sf_network=sf_network, target_network=target_network, optimizer=optimizer,
                        w_optimizer=w_optimizer, rb=rb)
        if args.compile or args.cudagraphs:  # the same update functions, compiled (the plain ones are the reference)
            td_target, update_sf, update_w = compiled = [
                Compiled(fn, args.cudagraphs) for fn in (td_target, update_sf, update_w)]
        ewc = EWC(list(sf_network.parameters()), args.ewc_lambda, args.ewc_interval, args.ewc_decay)
        stateful["ewc"] = ewc  # the Fisher and the anchor of the whole SF network (encoder, SF head); not w

        sizes = [f"obs {args.obs_size}x{args.obs_size}", f"feature {args.feature_dim}, hidden {args.hidden_dim}",
                 f"batch {args.batch_size}"]
        print(f"{args.exp_name}: {args.env_id}, drift {args.drift} ({args.severity}), seed {args.seed}, "
              f"device {device}, {', '.join(sizes)}, {args.total_timesteps} steps; run folder {run_dir}"
              + (f"; resumed at step {checkpoint['loop']['global_step']}" if checkpoint else ""),
              file=sys.stderr, flush=True)
        if device.type == "cpu" and args.obs_size * args.batch_size >= 84 * 32:  # the paper's sizes
            x, tic = torch.zeros((args.batch_size, *obs_shape), dtype=torch.uint8), time.time()
            for _ in range(3):
                sf_network(x, w.detach()).sum().backward()
            sf_network.zero_grad()  # ~3.5 such timed passes an update (measured: 84x84, 2-core CPU)
            updates = (args.total_timesteps - args.learning_starts) / args.train_frequency
            estimate = (time.time() - tic) / 3 * 3.5 * updates + 2e-3 * args.total_timesteps  # ~2 ms an env step
            print(f"warning: paper-scale networks on the CPU: roughly {hms(estimate)} for {args.total_timesteps} "
                  f"steps; for a CPU run try --obs-size 16 --batch-size 8 (see the docstring)", file=sys.stderr)

        if checkpoint:  # everything as it was at the end of the checkpoint's step, the running episode included
            for name, obj in stateful.items():
                obj.load_state_dict(checkpoint[name])
            w.data.copy_(checkpoint["w"])
            env.unwrapped.load_state_dict(checkpoint["env"])
            eval_env.unwrapped.load_state_dict(checkpoint["eval_env"])
            (start_step, n_updates, last_return, history, losses, eval_time, compile_time, elapsed) = (
                checkpoint["loop"][k] for k in ("global_step", "n_updates", "last_return", "history", "losses",
                                                "eval_time", "compile_time", "elapsed"))
            start_time, rng = time.time() - elapsed, checkpoint["rng"]
            random.setstate(rng["python"])
            np.random.set_state(rng["numpy"])
            torch.set_rng_state(rng["torch"])
            if rng["cuda"] is not None:
                torch.cuda.set_rng_state_all(rng["cuda"])
            eval_rng.bit_generator.state = rng["eval"]
            obs, episode_return, episode_length = (checkpoint["loop"][k] for k in ("obs", "episode_return",
                                                                                  "episode_length"))
            saved_step = start_step
        else:
            obs, info = env.reset(seed=args.seed)
            eval_env.reset(seed=args.seed + 100)
            rb.start_episode(obs)
            episode_return, episode_length = 0.0, 0
        every = args.checkpoint_frequency or math.inf  # a checkpoint at the first episode end after each multiple
        next_checkpoint = checkpoint["loop"]["next_checkpoint"] if checkpoint else every  # Ctrl-C's skips none
        checkpoint_due = False
        progress = Progress(args.total_timesteps, args.learning_starts, start_step)
        for global_step in range(start_step + 1, args.total_timesteps + 1):
            # ALGO LOGIC: put action logic here: epsilon-greedy with Q(s, a, w) = psi(s, a, w)^T w
            epsilon = linear_schedule(args.start_e, args.end_e, args.exploration_steps, global_step - 1)
            if random.random() < epsilon:
                action = env.action_space.sample()
            else:
                with torch.no_grad():
                    action = int(sf_network(torch.as_tensor(obs[None], device=device), w).argmax(1).item())

            # the env may replace the action (slip); the replay memory keeps the chosen one
            next_obs, reward, terminated, truncated, info = env.step(action)
            rb.add(action, reward, next_obs, terminated, truncated)
            episode_return, episode_length = episode_return + reward, episode_length + 1
            if terminated or truncated:
                if not args.progress:
                    print(f"global_step={global_step}, episodic_return={episode_return:.1f}")
                writer.add_scalar("charts/episodic_return", episode_return, global_step)
                writer.add_scalar("charts/episodic_length", episode_length, global_step)
                writer.add_scalar("drift/value", info["drift"], global_step)
                writer.add_scalar("charts/task", info["task"], global_step)
                last_return, episode_return, episode_length = episode_return, 0.0, 0
                checkpoint_due = global_step >= next_checkpoint
                obs, info = env.reset()
                rb.start_episode(obs)
            else:
                obs = next_obs
                if global_step % 100 == 0:
                    writer.add_scalar("drift/value", info["drift"], global_step)
                    writer.add_scalar("charts/task", info["task"], global_step)

            # ALGO LOGIC: training
            if global_step > args.learning_starts:
                if global_step % args.train_frequency == 0:
                    data = Batch(*(torch.as_tensor(x, device=device) for x in rb.sample(args.batch_size)))
                    n_updates += 1
                    next_q_value = td_target(data, sf_network, target_network, w.detach())
                    old_val, td_loss = update_sf(data, next_q_value, sf_network, w, optimizer, ewc, global_step)
                    reward_loss = update_w(data, sf_network, w, w_optimizer)

                    if n_updates % 100 == 0:
                        logged = {"losses/td_loss": td_loss, "losses/q_values": old_val.mean(),
                                  "losses/reward_loss": reward_loss, "sf/w_norm": w.detach().norm()}
                        logged.update({"ewc/penalty": ewc.penalty().detach(), "ewc/fisher_mean": ewc.fisher.mean()})
                        for tag, value in logged.items():
                            if not torch.isfinite(value):
                                raise RuntimeError(f"non-finite {tag} at step {global_step}: {value.item()}")
                            losses[tag] = value.item()
                            writer.add_scalar(tag, losses[tag], global_step)
                        not_training = eval_time + compile_time + sum(fn.seconds for fn in compiled)
                        sps = int(global_step / (time.time() - start_time - not_training))
                        writer.add_scalar("charts/epsilon", epsilon, global_step)
                        writer.add_scalar("charts/SPS", sps, global_step)

                # update target network
                if global_step % args.target_network_frequency == 0:
                    target_network.load_state_dict(sf_network.state_dict())

            # evaluation on the current slip value and the task of the segment trained on, every eval_frequency
            # steps and at the end
            if global_step % args.eval_frequency == 0 or global_step == args.total_timesteps:
                eval_start = time.time()
                task = args.tasks[segment_of(global_step, args.steps_per_task, len(args.tasks))]
                mean_return, mean_length, completed = evaluate(lambda x: sf_network(x, w), eval_env, env, task,
                                                               args.eval_steps, args.eval_epsilon, eval_rng, device)
                for key, value in zip(history, (global_step, mean_return, mean_length, completed, task)):
                    history[key].append(value)
                writer.add_scalar("eval/episodic_return", mean_return, global_step)
                writer.add_scalar("eval/episodic_length", mean_length, global_step)
                writer.add_scalar("eval/auc", float(np.trapezoid(history["eval_returns"], history["eval_steps"])),
                                  global_step)
                eval_time += time.time() - eval_start

            if checkpoint_due or stop_requested:  # a periodic one at an episode's end, Ctrl-C's at any step
                next_checkpoint = (global_step // every + 1) * every if checkpoint_due else next_checkpoint
                writer.flush()  # what was logged up to here is kept; a resumed run purges only later steps
                save_checkpoint(run_dir / "checkpoint.pt", dict(
                    args=dataclasses.asdict(args), run_name=run_name,
                    **{name: obj.state_dict() for name, obj in stateful.items()},
                    env=env.unwrapped.state_dict(), eval_env=eval_env.unwrapped.state_dict(), w=w.detach().clone(),
                    rng=dict(python=random.getstate(), numpy=np.random.get_state(), torch=torch.get_rng_state(),
                             cuda=torch.cuda.get_rng_state_all() if device.type == "cuda" else None,
                             eval=eval_rng.bit_generator.state),
                    loop=dict(global_step=global_step, n_updates=n_updates, last_return=last_return, history=history,
                              obs=obs, episode_return=episode_return, episode_length=episode_length,
                              next_checkpoint=next_checkpoint,
                              losses=losses, eval_time=eval_time, elapsed=time.time() - start_time,
                              compile_time=compile_time + sum(fn.seconds for fn in compiled))))
                checkpoint_due, saved_step = False, global_step
                if stop_requested:
                    status = "interrupted"
                    break
            if args.progress:
                progress(global_step, last_return)

        if args.save_model and status == "ok":  # the live parameters (a copy: no view into anything larger)
            model = {"sf_network": {k: v.clone() for k, v in sf_network.state_dict().items()}, "w": w.detach().clone()}
            torch.save(model, run_dir / f"{args.exp_name}.pt")
            print(f"model saved to {run_dir / f'{args.exp_name}.pt'}", file=sys.stderr)
    except KeyboardInterrupt:  # a second Ctrl-C: stop now; the last checkpoint (if any) stays
        status = "interrupted"
    except BaseException as e:
        status, error = "failed", f"{type(e).__name__}: {e}"
        raise
    finally:
        wall_time, compiling = time.time() - start_time, compile_time + sum(fn.seconds for fn in compiled)
        eval_returns, eval_steps = history["eval_returns"], history["eval_steps"]
        thresholds = {f"steps_to_threshold{suffix}": steps_to_threshold(
            history, args.steps_per_task, len(args.tasks), global_step, args.good_episode_length, length_only)
            for suffix, length_only in (("", False), ("_length", True))}
        write_summary(run_dir / "summary.json", dict(
            status=status, error=error, final_eval_return=eval_returns[-1] if eval_returns else None,
            auc=float(np.trapezoid(eval_returns, eval_steps)) if eval_returns else None,
            sps=global_step / max(wall_time - eval_time - compiling, 1e-9), wall_time_s=wall_time,
            eval_time_s=eval_time, compile_time_s=compiling,
            global_step=global_step, n_updates=n_updates, device=str(device), losses=losses, physics_errors=0,
            **history, **thresholds, args=dataclasses.asdict(args)))
        writer.close()
        for opened in (env, eval_env):
            if opened is not None:
                opened.close()
    if status == "interrupted":
        where = (f"the checkpoint holds step {saved_step}; resume with: python {sys.argv[0]} --resume {run_dir}"
                 if saved_step is not None else "no checkpoint was written yet")
        print(f"interrupted at step {global_step}; {where}", file=sys.stderr)
        sys.exit(130)
    (run_dir / "checkpoint.pt").unlink(missing_ok=True)  # finished: nothing to resume
    final = "-" if not history["eval_returns"] else f"{history['eval_returns'][-1]:.1f}"
    print(f"done: final eval return {final}; summary in {run_dir / 'summary.json'}", file=sys.stderr)
