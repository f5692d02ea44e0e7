"""Simple SF + synaptic consolidation of the SFs (the paper's method, "SF + SC") on a drifting DMC body.

Synaptic consolidation (paper Section 4, Eqs. 11-14, Appendix "Pseudocode"; SPEC section 5) of the whole SF side
(feature-task net + both SF heads; not the actor, not w): `Consolidation.step()` runs right after each SF
optimizer step; the target heads are soft-updated from the live (u_1) parameters. Everything else is sf.py:

Q(s, a, w) = psi(s, a, w)^T w (paper Eq. 2), learned with two losses (Section 3.2, Eqs. 5-7; SPEC section 4):
  L_w   = 0.5 (r - phi_bar^T w)^2, phi_bar = h / |h| with a stop-gradient: trains only w (every 10 env steps);
  L_psi = TD loss through Q_i = psi_i^T w with TD3's clipped double-Q target: trains the feature-task net and
          the twin SF heads. The actor sees [obs, w/|w|] and maximises Q_1.
Feature-task net [obs, w/|w|, a] -> Linear -> LayerNorm -> Tanh -> Linear(sf_dim) = h; SF heads h -> MLP ->
psi_i (table "Simple SF with Synaptic Consolidation Hyperparameters"). The rest is td3.py.

    python algorithms/sf_sc.py --env-id humanoid --drift ou
    python algorithms/sf_sc.py --env-id cheetah --hidden-dim 256 --batch-size 256 --total-timesteps 50000  # CPU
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
from typing import Optional

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim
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
    """seed of the experiment"""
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

    # Environment (SPEC section 2)
    env_id: str = "humanoid"
    """cheetah, walker, quadruped, humanoid, or any dm_control `domain-task`"""
    drift: str = "periodic"
    """drift process of the mass scale: periodic, nonperiodic, ou, none"""
    severity: str = "severe"
    """drift amplitude: mild, moderate, severe (25 / 50 / 100 % of a_max)"""
    a_max: float = 0.8
    """maximum relative mass change: the mass scale lies in [1 - severity * a_max, 1 + severity * a_max]"""
    drift_period: Optional[int] = None
    """period P (env steps) of the periodic / non-periodic drift; None = the env's default (250,000)"""
    episodes_per_change: int = 10
    """episodes between two changes of the mass scale"""

    # Algorithm (SPEC section 7)
    total_timesteps: Optional[int] = None
    """total env steps; None = the paper budget for the body (2M; humanoid 3M)"""
    learning_rate: float = 1e-4
    """Adam learning rate of the actor and the SF side (feature-task net + SF heads)"""
    buffer_size: int = int(1e6)
    """replay memory size (transitions)"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.01
    """target smoothing coefficient"""
    batch_size: int = 1024
    """minibatch size sampled from the replay memory"""
    hidden_dim: int = 1024
    """width of every hidden layer (actor, feature-task net, SF heads)"""
    n_step: int = 3
    """n of the n-step returns (built at sampling time; never across an episode end)"""
    learning_starts: int = 5000
    """env steps of uniformly random actions before learning starts"""
    update_frequency: int = 2
    """env steps per gradient update"""
    policy_frequency: int = 2
    """critic updates per actor (and target) update (TD3's delay)"""
    exploration_noise: float = 0.2
    """std of the Gaussian exploration noise"""
    policy_noise: float = 0.2
    """std of the target policy smoothing noise"""
    noise_clip: float = 0.3
    """clip of the target policy smoothing noise"""
    sf_dim: int = 10
    """dimension of the features phi, the SFs psi and the reward weights w"""
    w_learning_rate: Optional[float] = None
    """Adam learning rate of w on L_w; None = the paper's per-body value (cheetah 1e-3, walker 1e-8,
    quadruped 1e-9, humanoid 1e-8; 1e-3 for any other domain)"""
    w_update_frequency: int = 10
    """env steps per update of w (a multiple of --update-frequency: w uses that step's minibatch)"""

    # Synaptic consolidation (paper table "Simple SF with Synaptic Consolidation Hyperparameters", SPEC section 5)
    num_consolidation_variables: int = 9
    """K, the number of variables u_1..u_K of each consolidated parameter (u_1 is the live parameter)"""
    g12: float = 0.125
    """flow g_12 between u_1 and u_2; g_{k,k+1} = g12 * 2^-(k-1)"""
    c1: float = 2.0
    """capacity C_1 of u_1; C_k = c1 * 2^(k-1)"""
    consolidation_lr: float = 1.0
    """consolidation learning rate (scales every Euler step eta_k = lr / C_k; plain SGD-like, never Adam)"""

    # Evaluation
    eval_frequency: int = 10_000
    """env steps between evaluations (and one at the end)"""
    eval_episodes: int = 10
    """deterministic episodes per evaluation, under the training env's current drift"""


def paper_budget(env_id):
    return 3_000_000 if envs.BODIES.get(env_id, env_id).split("-")[0] == "humanoid" else 2_000_000


W_LEARNING_RATES = {"cheetah": 1e-3, "walker": 1e-8, "quadruped": 1e-9, "humanoid": 1e-8}  # paper table


def paper_w_learning_rate(env_id):
    return W_LEARNING_RATES.get(envs.BODIES.get(env_id, env_id).split("-")[0], 1e-3)


def validate(args):
    """Refuse bad input before any work (ValueError with the valid choices)."""
    envs.check_env_id(args.env_id)
    if args.env_id == envs.FOURROOMS:
        raise ValueError("this script is for the DeepMind Control bodies; four rooms has discrete actions")
    if args.drift not in envs.DRIFTS:
        raise ValueError(f"unknown drift {args.drift!r}; valid: {', '.join(envs.DRIFTS)}")
    if args.severity not in envs.SEVERITIES:
        raise ValueError(f"unknown severity {args.severity!r}; valid: {', '.join(envs.SEVERITIES)}")
    positive = ["total_timesteps", "buffer_size", "batch_size", "hidden_dim", "n_step", "update_frequency",
                "policy_frequency", "eval_frequency", "eval_episodes", "learning_rate", "tau", "episodes_per_change",
                "sf_dim", "w_learning_rate", "w_update_frequency",
                "num_consolidation_variables", "g12", "c1", "consolidation_lr"]
    positive += ["drift_period"] if args.drift_period is not None else []
    if args.num_consolidation_variables < 2:
        raise ValueError(f"--num-consolidation-variables must be >= 2, got {args.num_consolidation_variables}")
    for name in positive:
        if not getattr(args, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    for name in ["learning_starts", "exploration_noise", "policy_noise", "noise_clip"]:
        if not getattr(args, name) >= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if not args.learning_starts < args.total_timesteps:
        raise ValueError(f"--learning-starts ({args.learning_starts}) must be < --total-timesteps "
                         f"({args.total_timesteps})")
    if not (0 <= args.gamma <= 1 and args.tau <= 1 and 0 <= args.a_max < 1):
        raise ValueError("need 0 <= gamma <= 1, 0 < tau <= 1 and 0 <= a_max < 1")
    if args.w_update_frequency % args.update_frequency != 0:
        raise ValueError(f"--w-update-frequency ({args.w_update_frequency}) must be a multiple of "
                         f"--update-frequency ({args.update_frequency})")


class ReplayBuffer:
    """Transitions in numpy ring arrays. n-step returns are built at sampling time from consecutive entries
    of one episode: a terminal stops the sum with no bootstrap; a truncation (or the newest entry) stops it
    and bootstraps from that entry's stored next_obs; the discount is gamma^k for the k steps actually used."""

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


class SFNetwork(nn.Module):
    """The SF side: feature-task net [obs, w/|w|, a] -> h (phi = h/|h|) and twin SF heads h -> psi_i."""

    def __init__(self, obs_dim, act_dim, sf_dim, hidden_dim):
        super().__init__()
        self.feature_task = nn.Sequential(nn.Linear(obs_dim + sf_dim + act_dim, hidden_dim), nn.LayerNorm(hidden_dim),
                                          nn.Tanh(), nn.Linear(hidden_dim, sf_dim))
        self.heads = nn.ModuleList([nn.Sequential(nn.Linear(sf_dim, hidden_dim), nn.ReLU(),
                                                  nn.Linear(hidden_dim, hidden_dim), nn.ReLU(),
                                                  nn.Linear(hidden_dim, sf_dim)) for _ in range(2)])

    def features(self, x, w_unit, a):
        """h(s, a, w); the basis features are phi = h / |h|."""
        return self.feature_task(torch.cat([x, w_unit.expand(len(x), -1), a], 1))

    def forward(self, x, a, w, heads=None):
        """(Q_1, Q_2) with Q_i = psi_i(h(s, a, w/|w|))^T w (raw w); `heads` = the target heads if given."""
        h = self.features(x, F.normalize(w, dim=0), a)
        return tuple(head(h) @ w for head in (heads or self.heads))


class Actor(nn.Module):
    """Deterministic policy in [-1, 1] (the bodies' action space)."""

    def __init__(self, in_dim, act_dim, hidden_dim):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, hidden_dim),
                                 nn.ReLU(), nn.Linear(hidden_dim, act_dim), nn.Tanh())

    def forward(self, x):
        return self.net(x)


def soft_update(net, target, tau):
    with torch.no_grad():
        for p, tp in zip(net.parameters(), target.parameters()):
            tp.lerp_(p, tau)


def evaluate(policy, eval_env, episodes):
    """Mean return of `episodes` deterministic episodes (the eval env is held at the training drift)."""
    returns = []
    for _ in range(episodes):
        obs, _ = eval_env.reset()
        done, episode_return = False, 0.0
        while not done:
            obs, reward, terminated, truncated, _ = eval_env.step(policy(obs))
            done, episode_return = terminated or truncated, episode_return + reward
        returns.append(episode_return)
    return float(np.mean(returns))


def write_summary(path, summary):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2, default=str))


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.total_timesteps is None:
        args.total_timesteps = paper_budget(args.env_id)
    if args.w_learning_rate is None:
        args.w_learning_rate = paper_w_learning_rate(args.env_id)
    validate(args)
    run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = Path(args.runs_dir) / run_name
    writer = SummaryWriter(str(run_dir))
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n%s" % (
        "\n".join([f"|{key}|{value}|" for key, value in vars(args).items()])))

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    env_kwargs = dict(a_max=args.a_max, episodes_per_change=args.episodes_per_change)
    if args.drift_period is not None:
        env_kwargs["period"] = args.drift_period
    env = envs.make_env(args.env_id, args.drift, args.severity, args.seed, **env_kwargs)
    eval_env = envs.make_env(args.env_id, args.drift, args.severity, args.seed + 100, **env_kwargs)
    env.action_space.seed(args.seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]

    actor = Actor(obs_dim + args.sf_dim, act_dim, args.hidden_dim).to(device)
    sf = SFNetwork(obs_dim, act_dim, args.sf_dim, args.hidden_dim).to(device)
    w = nn.Parameter(torch.randn(args.sf_dim, device=device))  # reward weights, N(0, I)
    target_actor, target_heads = copy.deepcopy(actor), copy.deepcopy(sf.heads)  # no target feature net
    q_optimizer = optim.Adam(list(sf.parameters()), lr=args.learning_rate)
    actor_optimizer = optim.Adam(list(actor.parameters()), lr=args.learning_rate)
    consolidation = Consolidation(list(sf.parameters()),  # the SF side only; built after the deepcopies
                                  args.num_consolidation_variables, args.g12, args.c1, args.consolidation_lr)
    w_optimizer = optim.Adam([w], lr=args.w_learning_rate)
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, args.n_step, args.gamma, args.seed)

    def actor_input(x):
        """The actor sees [obs, w/|w|]."""
        return torch.cat([x, F.normalize(w.detach(), dim=0).expand(len(x), -1)], 1)

    def policy(obs):
        with torch.no_grad():
            return actor(actor_input(torch.as_tensor(obs, device=device)[None])).cpu().numpy()[0]

    eval_steps, eval_returns, status, error = [], [], "ok", None
    global_step, n_updates, actor_loss, eval_time, last_return = 0, 0, None, 0.0, float("nan")
    reward_loss = None
    start_time = last_print = time.time()
    try:
        obs, info = env.reset(seed=args.seed)
        eval_env.reset(seed=args.seed + 100)
        episode_return, episode_length = 0.0, 0
        for global_step in range(1, args.total_timesteps + 1):
            # ALGO LOGIC: put action logic here
            if global_step <= args.learning_starts:
                action = env.action_space.sample()
            else:
                with torch.no_grad():
                    action = actor(actor_input(torch.as_tensor(obs, device=device)[None]))[0]
                    action += torch.normal(0.0, args.exploration_noise, size=action.shape, device=device)
                    action = action.clamp(-1.0, 1.0).cpu().numpy()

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
                obs, info = env.reset()
            elif global_step % 100 == 0:
                writer.add_scalar("drift/value", info["drift"], global_step)

            # ALGO LOGIC: training.
            if global_step > args.learning_starts and global_step % args.update_frequency == 0:
                data = {k: torch.as_tensor(v, device=device) for k, v in rb.sample(args.batch_size).items()}
                n_updates += 1
                with torch.no_grad():
                    clipped_noise = (torch.randn_like(data["actions"]) * args.policy_noise).clamp(
                        -args.noise_clip, args.noise_clip)
                    next_actions = (target_actor(actor_input(data["next_obs"])) + clipped_noise).clamp(-1.0, 1.0)
                    # target SFs: the target heads on the live feature net's h(s', a'); Q = psi^T w
                    qf1_next_target, qf2_next_target = sf(data["next_obs"], next_actions, w.detach(), target_heads)
                    min_qf_next_target = torch.min(qf1_next_target, qf2_next_target)
                    next_q_value = data["returns"] + data["discounts"] * min_qf_next_target

                qf1_a_values, qf2_a_values = sf(data["obs"], data["actions"], w.detach())  # L_psi (Eq. 6)
                qf1_loss = F.mse_loss(qf1_a_values, next_q_value)
                qf2_loss = F.mse_loss(qf2_a_values, next_q_value)
                qf_loss = qf1_loss + qf2_loss

                q_optimizer.zero_grad()
                qf_loss.backward()
                q_optimizer.step()
                consolidation.step()  # Euler step, Eqs. 12-14, on [u_1^(t+1/2); u_2 .. u_K]

                if global_step % args.w_update_frequency == 0:  # L_w (Eq. 5) on phi_bar(s', pi(s')): trains only w
                    with torch.no_grad():
                        next_obs_1 = data["next_obs_1"]  # s_{t+1} of the sampled step, whose reward is r_{t+1}
                        h = sf.features(next_obs_1, F.normalize(w, dim=0), actor(actor_input(next_obs_1)))
                        phi = F.normalize(h, dim=1)
                    reward_loss = 0.5 * ((data["rewards"] - phi @ w) ** 2).mean()
                    w_optimizer.zero_grad()
                    reward_loss.backward()
                    w_optimizer.step()

                if n_updates % args.policy_frequency == 0:
                    q1_pi = sf(data["obs"], actor(actor_input(data["obs"])), w.detach(), sf.heads[:1])[0]
                    actor_loss = -q1_pi.mean()
                    actor_optimizer.zero_grad()
                    actor_loss.backward()
                    actor_optimizer.step()

                    soft_update(actor, target_actor, args.tau)
                    soft_update(sf.heads, target_heads, args.tau)

                if n_updates % 100 == 0:
                    losses = {"qf_loss": qf_loss, "actor_loss": actor_loss, "reward_loss": reward_loss}
                    for name, value in losses.items():
                        if value is not None and not torch.isfinite(value):
                            raise RuntimeError(f"non-finite {name} at step {global_step}: {value.item()}")
                    writer.add_scalar("losses/qf1_values", qf1_a_values.mean().item(), global_step)
                    writer.add_scalar("losses/qf1_loss", qf1_loss.item(), global_step)
                    writer.add_scalar("losses/qf2_loss", qf2_loss.item(), global_step)
                    writer.add_scalar("losses/qf_loss", qf_loss.item() / 2.0, global_step)
                    if actor_loss is not None:
                        writer.add_scalar("losses/actor_loss", actor_loss.item(), global_step)
                    if reward_loss is not None:
                        writer.add_scalar("losses/reward_loss", reward_loss.item(), global_step)
                    writer.add_scalar("sf/w_norm", w.norm().item(), global_step)
                    for k, distance in enumerate(consolidation.distances().tolist(), start=2):
                        writer.add_scalar(f"consolidation/u{k}_distance", distance, global_step)
                    sps = int(global_step / (time.time() - start_time - eval_time))
                    writer.add_scalar("charts/SPS", sps, global_step)

            if global_step % args.eval_frequency == 0 or global_step == args.total_timesteps:
                eval_start = time.time()
                envs.match_drift(eval_env, env)
                eval_returns.append(evaluate(policy, eval_env, args.eval_episodes))
                eval_steps.append(global_step)
                writer.add_scalar("eval/episodic_return", eval_returns[-1], global_step)
                writer.add_scalar("eval/auc", float(np.trapezoid(eval_returns, eval_steps)), global_step)
                eval_time += time.time() - eval_start

            if args.progress and time.time() - last_print > 10:
                last_print, elapsed = time.time(), time.time() - start_time
                eta = int((args.total_timesteps - global_step) * elapsed / global_step)
                print(f"{global_step}/{args.total_timesteps} ({100 * global_step / args.total_timesteps:.1f}%) "
                      f"SPS {global_step / elapsed:.0f} ETA {eta // 3600}:{eta % 3600 // 60:02d}:{eta % 60:02d} "
                      f"last episodic return {last_return:.1f}", file=sys.stderr, flush=True)

        if args.save_model:
            model = {"actor": actor.state_dict(), "sf": sf.state_dict(), "w": w.detach().cpu()}
            model["consolidation"] = consolidation.state_dict()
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
            global_step=global_step, physics_errors=env.unwrapped.physics_errors,
            eval_physics_errors=eval_env.unwrapped.physics_errors, eval_steps=eval_steps, eval_returns=eval_returns,
            args=dataclasses.asdict(args)))
        writer.close()
        env.close()
        eval_env.close()
