"""Simple SF with synaptic consolidation of the whole SF network (SF+SC, the paper's method), slippery four rooms.

The SF agent of the paper's four-rooms experiments (Section 5, "What should be stabilized"; paper Eqs. 4-7,
SPEC sections 3, 4 and 7), over the task schedule T1, T2, T1, T2 (5M env steps each; task 2 reverses the
rewards of task 1). The env owns the schedule and the drift; this script only reads info["task"] and info["drift"].

    Q(s, a, w) = psi(s, a, w)^T w,  phi_bar(s) = rep(s) / |rep(s)| (stop-gradient), w a learned vector.
    L_w   = 0.5 (r_{t+1} - phi_bar(s_{t+1})^T w)^2          (trains w only)
    L_psi = 0.5 (y - psi(s_t, a_t, w)^T w)^2                (trains psi only)
    y = sum_{j<k} gamma^j r_{t+j+1} + gamma^k psi_target(s_{t+k}, a', w)^T w,  a' = argmax_b Q(s_{t+k}, b, w),
    k = min(n, steps to the episode end); no bootstrap when the episode terminated within the k steps.
After each Adam step on the SF network (encoder + SF head, not w), one consolidation step (paper Eqs. 12-14,
Algorithm 1, SPEC section 5) moves every parameter along a chain of K slower hidden copies; acting uses u_1.

Run (paper scale, 20M steps: needs a GPU and days):
    python algorithms/dqn_sf_sc.py --drift periodic --severity severe --seed 1
CPU check (~15 s on a 2-core CPU, mostly start-up; at 84x84 one update costs ~1 s on such a CPU):
    python algorithms/dqn_sf_sc.py --total-timesteps 400 --steps-per-task 200 --learning-starts 50 \
        --train-frequency 2 --batch-size 8 --buffer-size 1000 --eval-frequency 200 --eval-steps 50 --obs-size 16
"""
import copy
import dataclasses
import json
import os
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Optional

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter

sys.path.append(str(Path(__file__).resolve().parent.parent))
import envs  # noqa: E402
from consolidation import Consolidation  # noqa: E402


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment (torch, numpy, random, the env's drift and slips; eval env: seed + 100)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, cuda will be enabled when available"""
    save_model: bool = False
    """whether to save the model state dicts into `{runs_dir}/{run_name}/{exp_name}.pt`"""
    runs_dir: str = "runs"
    """folder that receives `{run_name}/` (TensorBoard events, summary.json, saved model)"""
    progress: bool = True
    """print a progress line to stderr about every 10 seconds"""

    # Environment (SPEC section 3)
    env_id: str = "fourrooms"
    """the environment id: only `fourrooms` (slippery 3D four rooms) for this script"""
    drift: str = "periodic"
    """drift process of the slip probability: periodic, nonperiodic, ou or none"""
    severity: str = "severe"
    """drift amplitude: mild, moderate or severe (25 / 50 / 100 % of max_slip)"""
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

    # Algorithm (SPEC section 7)
    total_timesteps: Optional[int] = None
    """total env steps of the run; None: len(tasks) * steps_per_task"""
    learning_rate: float = 1e-4
    """the learning rate of the SF network's Adam optimizer (encoder + SF head)"""
    w_learning_rate: float = 1e-3
    """the learning rate of w's Adam optimizer (paper table "task learning rate")"""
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
    """hidden layer of the SF head [rep, w] -> hidden_dim -> |A| * feature_dim"""

    # Evaluation (SPEC section 3)
    eval_frequency: int = 100_000
    """env steps between evaluations (one more at the end of training)"""
    eval_steps: int = 20_000
    """env steps of each evaluation"""
    eval_epsilon: float = 0.1
    """epsilon of the evaluation policy"""
    good_episode_length: int = 1000
    """steps_to_threshold: first evaluation of a segment with mean episode length below this"""

    # Synaptic consolidation (SPEC section 5, paper table "Simple SF with SC")
    num_consolidation_variables: int = 9
    """K, the number of consolidation variables u_1..u_K (u_1 is the live SF network)"""
    g12: float = 0.125
    """flow strength g_12 between u_1 and u_2 (g_{k,k+1} = g12 2^-(k-1))"""
    c1: float = 2.0
    """capacity C_1 of u_1 (C_k = c1 2^(k-1))"""
    consolidation_lr: float = 1.0
    """learning rate of the consolidation (Euler) step, eta_k = consolidation_lr / C_k"""


def validate(args):
    """Refuse bad input before any work (ValueError with the valid choices)."""
    envs.check_env_id(args.env_id)
    if args.env_id != envs.FOURROOMS:
        raise ValueError(f"this script runs slippery four rooms only (--env-id {envs.FOURROOMS}), got {args.env_id!r}")
    if args.drift not in envs.DRIFTS:
        raise ValueError(f"unknown drift {args.drift!r}; valid: {', '.join(envs.DRIFTS)}")
    if args.severity not in envs.SEVERITIES:
        raise ValueError(f"unknown severity {args.severity!r}; valid: {', '.join(envs.SEVERITIES)}")
    if not args.tasks or any(task not in (1, 2) for task in args.tasks):
        raise ValueError(f"--tasks must be a non-empty sequence of 1 and 2, got {args.tasks}")
    positive = ("steps_per_task", "buffer_size", "n_step", "target_network_frequency", "batch_size",
                "exploration_steps", "train_frequency", "feature_dim", "hidden_dim", "eval_frequency", "eval_steps",
                "max_episode_steps", "good_episode_length", "learning_rate", "w_learning_rate", "g12", "c1",
                "consolidation_lr")
    for name in positive + ("total_timesteps",):
        if not getattr(args, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if not args.n_step <= args.learning_starts < args.total_timesteps:  # n steps: a first complete window
        raise ValueError(f"--learning-starts ({args.learning_starts}) must be in [n_step ({args.n_step}), "
                         f"--total-timesteps ({args.total_timesteps}))")
    if args.buffer_size < args.n_step + 2:
        raise ValueError(f"--buffer-size must be >= n_step + 2 = {args.n_step + 2}, got {args.buffer_size}")
    if not 0 < args.gamma <= 1:
        raise ValueError(f"--gamma must be in (0, 1], got {args.gamma}")
    if not 0 <= args.end_e <= args.start_e <= 1 or not 0 <= args.eval_epsilon <= 1:
        raise ValueError("epsilons must satisfy 0 <= end_e <= start_e <= 1 and 0 <= eval_epsilon <= 1")
    if not 0 <= args.max_slip <= 1 or args.obs_size < 8:
        raise ValueError("--max-slip must be in [0, 1] and --obs-size >= 8")
    if args.num_consolidation_variables < 2:
        raise ValueError(f"--num-consolidation-variables must be >= 2, got {args.num_consolidation_variables}")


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


# ----------------------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------------------
class Encoder(nn.Module):
    """4 x (32 filters, 3x3; strides 2, 1, 1, 1; padding 1 as the authors' SAME) on pixels / 255, then
    rep = ReLU(Linear(feature_dim)) (SPEC section 4)."""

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
    """Simple SF, four rooms (SPEC section 4): rep = encoder(s); psi(s, ., w) = head([rep, w]) with
    head = Linear(256) -> ReLU -> Linear(|A| d); Q(s, ., w) = psi(s, ., w)^T w; phi_bar(s) = rep / |rep|."""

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
        """phi_bar(s) = rep(s) / |rep(s)|, the basis features, with no gradient (stop-gradient)."""
        return F.normalize(self.encoder(x), dim=1)


def linear_schedule(start_e: float, end_e: float, duration: int, t: int):
    slope = (end_e - start_e) / duration
    return max(slope * t + start_e, end_e)


def evaluate(q_values, eval_env, train_env, steps, epsilon, rng, device):
    """Run the epsilon-greedy policy for `steps` env steps under the training env's current slip value and
    task, held fixed (the training drift does not advance). Returns the mean return and length over the
    episodes completed in the window (the unfinished last one is dropped; if none completed, the unfinished
    one is reported), the number completed and the task evaluated."""
    state = envs.match_drift(eval_env, train_env)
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
    return float(np.mean(returns)), float(np.mean(lengths)), completed, state["task"]


def steps_to_threshold(eval_steps, eval_lengths, eval_episodes, steps_per_task, num_segments, threshold):
    """Per task segment: env steps from the segment start to its first evaluation whose mean episode length
    is below `threshold` (evaluations with no completed episode do not count); None if never."""
    result = [None] * num_segments
    for step, length, completed in zip(eval_steps, eval_lengths, eval_episodes):
        segment = min(step // steps_per_task, num_segments - 1)  # the env's task at that step
        if result[segment] is None and completed > 0 and length < threshold:
            result[segment] = step - segment * steps_per_task
    return result


def write_summary(path, summary):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2, default=str))


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.total_timesteps is None:
        args.total_timesteps = len(args.tasks) * args.steps_per_task
    validate(args)
    run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = Path(args.runs_dir) / run_name
    writer = SummaryWriter(str(run_dir))
    writer.add_text(
        "hyperparameters",
        "|param|value|\n|-|-|\n%s" % ("\n".join([f"|{key}|{value}|" for key, value in vars(args).items()])),
    )

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    status, error, env, eval_env = "ok", None, None, None
    global_step, start_time, eval_time = 0, time.time(), 0.0
    eval_steps, eval_returns, eval_lengths, eval_episodes, eval_tasks = [], [], [], [], []
    try:
        env_kwargs = dict(tasks=args.tasks, steps_per_task=args.steps_per_task, max_slip=args.max_slip,
                          obs_size=args.obs_size, max_episode_steps=args.max_episode_steps)
        env = envs.make_env(args.env_id, args.drift, args.severity, args.seed, **env_kwargs)
        eval_env = envs.make_env(args.env_id, args.drift, args.severity, args.seed + 100, **env_kwargs)
        env.action_space.seed(args.seed)
        eval_env.reset(seed=args.seed + 100)
        obs_shape, n_actions = env.observation_space.shape, env.action_space.n

        sf_network = SFNetwork(obs_shape, n_actions, args.feature_dim, args.hidden_dim).to(device)
        target_network = copy.deepcopy(sf_network)
        optimizer = torch.optim.Adam(sf_network.parameters(), lr=args.learning_rate)
        consolidation = Consolidation(list(sf_network.parameters()), args.num_consolidation_variables, args.g12,
                                      args.c1, args.consolidation_lr)  # after the target copy and .to(device); not w
        w = torch.rand(args.feature_dim, device=device)  # the authors' init: uniform [0, 1)^d, unit norm
        w = nn.Parameter(w / w.norm())
        w_optimizer = torch.optim.Adam([w], lr=args.w_learning_rate)

        rb = ReplayBuffer(args.buffer_size, obs_shape, args.n_step, args.gamma, np.random.default_rng(args.seed))
        eval_rng = np.random.default_rng(args.seed + 100)
        obs, info = env.reset(seed=args.seed)
        rb.start_episode(obs)
        episode_return, episode_length, last_return, n_updates = 0.0, 0, float("nan"), 0
        start_time, last_print = time.time(), time.time()
        for global_step in range(1, args.total_timesteps + 1):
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
                    data = rb.sample(args.batch_size)
                    observations = torch.as_tensor(data.observations, device=device)
                    actions = torch.as_tensor(data.actions, device=device)
                    rewards = torch.as_tensor(data.rewards, device=device)
                    next_observations = torch.as_tensor(data.next_observations, device=device)
                    returns = torch.as_tensor(data.returns, device=device)
                    bootstrap_observations = torch.as_tensor(data.bootstrap_observations, device=device)
                    discounts = torch.as_tensor(data.discounts, device=device)
                    task = w.detach()  # L_psi trains psi only: w is a constant in it (input and readout)
                    with torch.no_grad():  # double Q: the online network picks a', the target network rates it
                        next_actions = sf_network(bootstrap_observations, task).argmax(1, keepdim=True)
                        target_q = target_network(bootstrap_observations, task).gather(1, next_actions).squeeze(1)
                        td_target = returns + discounts * target_q
                    old_val = sf_network(observations, task).gather(1, actions[:, None]).squeeze(1)
                    loss = 0.5 * F.mse_loss(td_target, old_val)  # L_psi, Eq. 6

                    optimizer.zero_grad()
                    loss.backward()
                    optimizer.step()
                    consolidation.step()  # u_1^{t+1/2} -> u_1^{t+1}, and the slow variables u_2..u_K

                    # L_w, Eq. 5: one-step reward regression on the stop-gradient basis features of S_{t+1}
                    phi = sf_network.features(next_observations)
                    reward_loss = 0.5 * ((rewards - phi @ w) ** 2).mean()
                    w_optimizer.zero_grad()
                    reward_loss.backward()
                    w_optimizer.step()
                    n_updates += 1

                    if n_updates % 100 == 0:
                        losses = {"td_loss": loss, "reward_loss": reward_loss}
                        for name, value in losses.items():
                            if not torch.isfinite(value):
                                raise RuntimeError(f"non-finite {name} at step {global_step}: {value.item()}")
                        sps = int(global_step / (time.time() - start_time - eval_time))
                        writer.add_scalar("losses/td_loss", loss.item(), global_step)
                        writer.add_scalar("losses/q_values", old_val.mean().item(), global_step)
                        writer.add_scalar("losses/reward_loss", reward_loss.item(), global_step)
                        writer.add_scalar("sf/w_norm", w.norm().item(), global_step)
                        for k, distance in enumerate(consolidation.distances().tolist(), start=2):
                            writer.add_scalar(f"consolidation/u{k}_distance", distance, global_step)
                        writer.add_scalar("charts/epsilon", epsilon, global_step)
                        writer.add_scalar("charts/SPS", sps, global_step)

                # update target network
                if global_step % args.target_network_frequency == 0:
                    target_network.load_state_dict(sf_network.state_dict())

            # evaluation on the current task and slip value, every eval_frequency steps and at the end
            if global_step % args.eval_frequency == 0 or global_step == args.total_timesteps:
                eval_start = time.time()
                mean_return, mean_length, completed, task = evaluate(
                    lambda x: sf_network(x, w), eval_env, env, args.eval_steps, args.eval_epsilon, eval_rng, device)
                eval_steps.append(global_step)
                eval_returns.append(mean_return)
                eval_lengths.append(mean_length)
                eval_episodes.append(completed)
                eval_tasks.append(task)
                writer.add_scalar("eval/episodic_return", mean_return, global_step)
                writer.add_scalar("eval/episodic_length", mean_length, global_step)
                writer.add_scalar("eval/auc", float(np.trapezoid(eval_returns, eval_steps)), global_step)
                eval_time += time.time() - eval_start

            if args.progress and time.time() - last_print > 10:
                last_print, elapsed = time.time(), time.time() - start_time
                eta = int((args.total_timesteps - global_step) * elapsed / global_step)
                print(f"{global_step}/{args.total_timesteps} ({100 * global_step / args.total_timesteps:.1f}%) "
                      f"SPS {global_step / elapsed:.0f} ETA {eta // 3600}:{eta % 3600 // 60:02d}:{eta % 60:02d} "
                      f"last episodic return {last_return:.1f}", file=sys.stderr, flush=True)

        if args.save_model:
            model = {"sf_network": sf_network.state_dict(), "w": w.detach().cpu(),
                     "consolidation": consolidation.state_dict()}
            torch.save(model, run_dir / f"{args.exp_name}.pt")
            print(f"model saved to {run_dir / f'{args.exp_name}.pt'}")
    except BaseException as e:  # also KeyboardInterrupt: the summary below records the failure
        status, error = "failed", f"{type(e).__name__}: {e}"
        raise
    finally:
        wall_time = time.time() - start_time
        write_summary(run_dir / "summary.json", dict(
            status=status, error=error, final_eval_return=eval_returns[-1] if eval_returns else None,
            auc=float(np.trapezoid(eval_returns, eval_steps)) if eval_returns else None,
            sps=global_step / max(wall_time - eval_time, 1e-9), wall_time_s=wall_time, eval_time_s=eval_time,
            global_step=global_step, physics_errors=0, eval_steps=eval_steps, eval_returns=eval_returns,
            eval_lengths=eval_lengths, eval_episodes=eval_episodes, eval_tasks=eval_tasks,
            steps_to_threshold=steps_to_threshold(eval_steps, eval_lengths, eval_episodes, args.steps_per_task,
                                                  len(args.tasks), args.good_episode_length),
            args=dataclasses.asdict(args)))
        writer.close()
        for opened in (env, eval_env):
            if opened is not None:
                opened.close()
