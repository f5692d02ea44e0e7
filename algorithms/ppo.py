"""PPO on a DeepMind Control body whose mass drifts gradually (the paper's PPO comparison, Appendix S).

Proximal Policy Optimization (Schulman et al. 2017) in the shape of CleanRL's continuous-action PPO: parallel
envs, generalised advantage estimation, the clipped surrogate, a (clipped) value loss, an entropy bonus, a
gradient-norm clip, optional learning-rate annealing and running observation normalisation. Every env follows the run's
one drift clock, which counts the samples of all envs, and a truncation bootstraps from the value of the
episode's final observation. Details and deviations from CleanRL and the authors' code: docs/ppo.md.

    python algorithms/ppo.py --env-id humanoid --drift ou
    python algorithms/ppo.py --env-id cheetah --num-steps 512 --total-timesteps 50000  # CPU
    python algorithms/ppo.py --resume runs/<run folder>  # continue an interrupted run from its checkpoint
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
import torch.optim as optim
from torch.distributions.normal import Normal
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

EPISODE_STEPS = 1000  # the suite's episodes (paper Appendix E.2): episodes_per_change of them make a drift block


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment (torch, numpy, random, the drift; train env i: seed + i; eval env: seed + 100)"""
    torch_deterministic: bool = True
    """if toggled, deterministic torch algorithms (`torch.use_deterministic_algorithms`, cudnn, cuBLAS workspace)"""
    cuda: bool = True
    """if toggled, cuda will be enabled when available"""
    compile: bool = False
    """if toggled, torch.compile the update and the rollout's action step (opt-in; compile time left out of SPS)"""
    cudagraphs: bool = False
    """if toggled, also replay the compiled functions as CUDA graphs (mode "reduce-overhead"; CUDA only)"""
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
    """env samples between checkpoints (written at the first iteration end after each multiple; 0: none)"""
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
    """period P (env samples) of the periodic / non-periodic drift; None = the env's default (250,000)"""
    episodes_per_change: int = 10
    """episodes' worth of samples (x 1000, all envs together) between two changes of the mass scale"""

    # Algorithm (CleanRL's ppo_continuous_action defaults; the authors' 4 envs; docs/ppo.md)
    total_timesteps: Optional[int] = None
    """total env samples of all envs; None = the paper budget for the body (2M; humanoid 3M)"""
    learning_rate: float = 3e-4
    """Adam learning rate of the policy and the value network"""
    num_envs: int = 4
    """number of parallel envs (the authors' code: 4)"""
    num_steps: int = 2048
    """steps each env runs per rollout (an iteration collects num_envs * num_steps samples)"""
    anneal_lr: bool = False
    """anneal the learning rate linearly to 0 over the iterations (CleanRL's default; off: the drift never ends)"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """lambda of the generalised advantage estimation"""
    num_minibatches: int = 32
    """minibatches per epoch (they split the iteration's samples)"""
    update_epochs: int = 10
    """epochs over the iteration's samples"""
    norm_adv: bool = True
    """normalise the advantages within each minibatch"""
    clip_coef: float = 0.2
    """clip of the probability ratio in the surrogate (and of the value change with --clip-vloss)"""
    clip_vloss: bool = True
    """clip the value loss around the rollout's values (CleanRL's default)"""
    ent_coef: float = 0.0
    """coefficient of the entropy bonus"""
    vf_coef: float = 0.5
    """coefficient of the value loss"""
    max_grad_norm: float = 0.5
    """maximum norm of the gradient (clipped)"""
    target_kl: Optional[float] = None
    """stop an iteration's epochs early once the approximate KL exceeds this; None: never"""
    hidden_dim: int = 64
    """width of the two tanh hidden layers of the policy and of the value network"""
    obs_clip: float = 10.0
    """normalised observations are clipped to [-obs_clip, obs_clip]"""

    # Evaluation
    eval_frequency: int = 10_000
    """env samples between evaluations (and one at the end)"""
    eval_episodes: int = 10
    """deterministic (mean-action) episodes per evaluation, under the training envs' current drift"""


def paper_budget(env_id):
    return 3_000_000 if envs.BODIES.get(env_id, env_id).split("-")[0] == "humanoid" else 2_000_000


def validate(args):
    """Refuse bad input before any work (ValueError saying what is wrong)."""
    if args.threads < 0:
        raise ValueError(f"--threads must be >= 0 (0: torch's default), got {args.threads}")
    if args.env_id == envs.FOURROOMS:
        raise ValueError("this script is for the DeepMind Control bodies; four rooms has discrete actions")
    envs.check_env_id(args.env_id, fourrooms=False)
    positive = ["total_timesteps", "num_envs", "num_steps", "num_minibatches", "update_epochs", "hidden_dim",
                "learning_rate", "max_grad_norm", "obs_clip", "eval_frequency", "eval_episodes", "episodes_per_change"]
    positive += ["drift_period"] if args.drift_period is not None else []
    positive += ["target_kl"] if args.target_kl is not None else []
    for name in positive:
        if not getattr(args, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    for name in ["clip_coef", "ent_coef", "vf_coef", "checkpoint_frequency"]:
        if not getattr(args, name) >= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    batch_size = args.num_envs * args.num_steps
    if batch_size % args.num_minibatches:
        raise ValueError(f"--num-minibatches ({args.num_minibatches}) must divide --num-envs x --num-steps "
                         f"({batch_size})")
    if args.total_timesteps < batch_size:
        raise ValueError(f"--total-timesteps ({args.total_timesteps}) must be >= one iteration, --num-envs x "
                         f"--num-steps ({batch_size})")
    if not (0 <= args.gamma <= 1 and 0 <= args.gae_lambda <= 1 and 0 <= args.a_max < 1):
        raise ValueError("need 0 <= gamma <= 1, 0 <= gae_lambda <= 1 and 0 <= a_max < 1")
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
        args = Args(**{**checkpoint["args"], "progress": args.progress, "resume": args.resume})
    if args.total_timesteps is None:
        args.total_timesteps = paper_budget(args.env_id)
    validate(args)
    envs.check_writable(args.resume or args.runs_dir, "--resume" if args.resume else "--runs-dir")  # before any work
    return args, checkpoint


class RunningMeanStd:
    """Running mean and variance of the observations (gymnasium's NormalizeObservation, kept in the script so
    that it is checkpointed and applied, frozen, in evaluation). A prior of `epsilon` samples with mean 0 and
    variance 1; each batch is merged exactly (Chan et al.'s parallel update)."""

    def __init__(self, shape, epsilon=1e-4):
        self.mean, self.var, self.count = np.zeros(shape, np.float64), np.ones(shape, np.float64), epsilon

    def update(self, x):
        batch_mean, batch_var, n = x.mean(0), x.var(0), x.shape[0]
        delta, total = batch_mean - self.mean, self.count + n
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.mean, self.var, self.count = self.mean + delta * n / total, m2 / total, total

    def normalize(self, x, clip):
        return np.clip((x - self.mean) / np.sqrt(self.var + 1e-8), -clip, clip).astype(np.float32)

    def state_dict(self):
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": self.count}

    def load_state_dict(self, state):
        self.mean, self.var, self.count = state["mean"].copy(), state["var"].copy(), state["count"]


def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    """CleanRL's: separate tanh MLPs for the value and the Gaussian policy's mean, a state-independent log std."""

    def __init__(self, obs_dim, act_dim, hidden_dim):
        super().__init__()
        self.critic = nn.Sequential(layer_init(nn.Linear(obs_dim, hidden_dim)), nn.Tanh(),
                                    layer_init(nn.Linear(hidden_dim, hidden_dim)), nn.Tanh(),
                                    layer_init(nn.Linear(hidden_dim, 1), std=1.0))
        self.actor_mean = nn.Sequential(layer_init(nn.Linear(obs_dim, hidden_dim)), nn.Tanh(),
                                        layer_init(nn.Linear(hidden_dim, hidden_dim)), nn.Tanh(),
                                        layer_init(nn.Linear(hidden_dim, act_dim), std=0.01))
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_value(self, x):
        return self.critic(x).squeeze(-1)

    def get_action_and_value(self, x, action=None):
        action_mean = self.actor_mean(x)
        probs = Normal(action_mean, self.actor_logstd.expand_as(action_mean).exp())
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.get_value(x)


def block_scale(drift, step, block):
    """The mass scale of an episode that starts at global step `step` (samples of all envs): the drift value at
    the start of its block of `block` samples, so each sample sees the mass a single-env run sees at that step."""
    return drift.value(step // block * block)


def bootstrap_values(values, last_value, final_values, truncated):
    """V(s_{t+1}) for each step of a (T, N) rollout: the next step's value, V(next obs) after the last step, and
    at a truncation the value of the episode's final observation (not of the next episode's first)."""
    next_values = torch.cat([values[1:], last_value[None]])
    return torch.where(truncated, final_values, next_values)


def gae(rewards, values, next_values, terminated, ends, gamma, gae_lambda):
    """Generalised advantage estimation (Schulman et al. 2016) over a (T, N) rollout:
    delta_t = r_t + gamma (1 - terminated_t) V(s_{t+1}) - V(s_t),  A_t = delta_t + gamma lambda (1 - end_t) A_{t+1},
    end_t = terminated_t or truncated_t: a termination does not bootstrap, neither sum crosses an episode end.
    Returns (advantages, returns = advantages + values)."""
    advantages, lastgaelam = torch.zeros_like(rewards), torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + gamma * (1.0 - terminated[t]) * next_values[t] - values[t]
        advantages[t] = lastgaelam = delta + gamma * gae_lambda * (1.0 - ends[t]) * lastgaelam
    return advantages, advantages + values


def ppo_loss(agent, mb, clip_coef, clip_vloss, norm_adv, ent_coef, vf_coef):
    """The clipped surrogate, the (clipped) value loss and the entropy bonus of one minibatch (PPO, Eq. 7 of
    Schulman et al. 2017): loss = pg_loss - ent_coef * entropy + vf_coef * v_loss."""
    _, newlogprob, entropy, newvalue = agent.get_action_and_value(mb["obs"], mb["actions"])
    logratio = newlogprob - mb["logprobs"]
    ratio = logratio.exp()
    with torch.no_grad():  # http://joschu.net/blog/kl-approx.html
        old_approx_kl, approx_kl = (-logratio).mean(), ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1.0).abs() > clip_coef).float().mean()

    advantages = mb["advantages"]
    if norm_adv:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    pg_loss = torch.max(-advantages * ratio, -advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)).mean()

    v_loss_unclipped = (newvalue - mb["returns"]) ** 2
    if clip_vloss:
        v_clipped = mb["values"] + torch.clamp(newvalue - mb["values"], -clip_coef, clip_coef)
        v_loss = 0.5 * torch.max(v_loss_unclipped, (v_clipped - mb["returns"]) ** 2).mean()
    else:
        v_loss = 0.5 * v_loss_unclipped.mean()
    entropy_loss = entropy.mean()
    loss = pg_loss - ent_coef * entropy_loss + vf_coef * v_loss
    return loss, dict(pg_loss=pg_loss.detach(), v_loss=v_loss.detach(), entropy=entropy_loss.detach(),
                      old_approx_kl=old_approx_kl, approx_kl=approx_kl, clipfrac=clipfrac)


def update_agent(mb, agent, optimizer, args):
    """One Adam step on one minibatch's PPO loss, the gradient norm clipped at max_grad_norm."""
    loss, stats = ppo_loss(agent, mb, args.clip_coef, args.clip_vloss, args.norm_adv, args.ent_coef, args.vf_coef)
    optimizer.zero_grad()
    loss.backward()
    nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
    optimizer.step()
    return stats


def set_learning_rate(optimizer, args, iteration, num_iterations):
    """The rate of `iteration` (1-based): --learning-rate throughout, or with --anneal-lr CleanRL's linear anneal to 0
    (off by default: a policy must keep following a drift that never ends; docs/ppo.md). In place for --compile."""
    if args.anneal_lr:
        lr = (1.0 - (iteration - 1.0) / num_iterations) * args.learning_rate
        group = optimizer.param_groups[0]
        group["lr"] = group["lr"].fill_(lr) if torch.is_tensor(group["lr"]) else lr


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


def start_episode(env, scale):
    """Hold a training env at the run's mass scale and reset it; returns (first obs, the env's state before the
    reset: loading it, resetting and replaying the episode's actions restores the env exactly)."""
    env.unwrapped.hold(scale)
    state = env.unwrapped.state_dict()
    obs, _ = env.reset()
    return obs, state


def env_step(env, action, next_scale):
    """One step of one training env. At an episode end the next episode starts at once, at mass scale
    next_scale(). Returns (the obs the policy sees next, reward, terminated, truncated, info, the ended episode's
    final obs if it was truncated (the bootstrap's; else None), the new episode's start state (else None))."""
    obs, reward, terminated, truncated, info = env.step(action)
    final, start = (np.array(obs) if truncated else None), None
    if terminated or truncated:
        obs, start = start_episode(env, next_scale())
    return obs, reward, terminated, truncated, info, final, start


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
    """A progress line about every 10 s; its rate (and the ETA) is measured over the last few minutes (the whole
    run is one phase: PPO has no random-action phase)."""

    def __init__(self, total, step=0, interval=10.0):
        self.total, self.interval, self.last = total, interval, time.time()
        self.marks = deque([(self.last, step)], maxlen=30)  # (time, step), one per line: ~5 minutes

    def line(self, step, last_return, now):
        self.marks.append((now, step))
        (t0, s0), episode = self.marks[0], "-" if last_return is None else f"{last_return:.1f}"
        rate = (step - s0) / (now - t0) if now > t0 else None
        if rate is None or rate <= 0:
            sps, eta = "-", "ETA -"
        else:
            sps, eta = f"{rate:.0f}", f"ETA {hms((self.total - step) / rate)}"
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
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = args.total_timesteps // batch_size
    final_step = num_iterations * batch_size  # CleanRL's: whole iterations only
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

    eval_steps, eval_returns, losses, status, error, train_envs, eval_env = [], [], {}, "ok", None, [], None
    eval_copies = []  # built with the eval env
    global_step, n_updates, iteration, eval_time, last_return, start_iteration = 0, 0, 0, 0.0, None, 0
    start_time, stop_requested, saved_step = time.time(), False, None  # saved_step: the checkpoint's step
    compiled, compile_time = [], 0.0  # --compile: the compiled functions; seconds compiling before a --resume

    def request_stop(signum, frame):
        global stop_requested
        stop_requested = True
        signal.signal(signal.SIGINT, signal.default_int_handler)  # a second Ctrl-C stops at once
        print("\nstopping at the end of this iteration (Ctrl-C again to stop now)", file=sys.stderr, flush=True)

    signal.signal(signal.SIGINT, request_stop)
    try:
        env_kwargs = dict(a_max=args.a_max, episodes_per_change=args.episodes_per_change)
        if args.drift_period is not None:
            env_kwargs["period"] = args.drift_period
        train_envs = [envs.make_env(args.env_id, args.drift, args.severity, args.seed + i, **env_kwargs)
                      for i in range(args.num_envs)]
        eval_env = envs.make_env(args.env_id, args.drift, args.severity, args.seed + 100, **env_kwargs)
        eval_copies = [envs.make_env(args.env_id, args.drift, args.severity, args.seed + 100, **env_kwargs)
                       for _ in range(args.eval_episodes)]  # eval_env's episodes, stepped side by side
        obs_dim, act_dim = train_envs[0].observation_space.shape[0], train_envs[0].action_space.shape[0]
        # the run's one drift clock: a copy of env 0's process (seed args.seed, as in td3.py's training env); every
        # env is held at its value, so the envs' own clocks stand still
        drift, block = copy.deepcopy(train_envs[0].unwrapped.drift), args.episodes_per_change * EPISODE_STEPS

        agent = Agent(obs_dim, act_dim, args.hidden_dim).to(device)
        # --compile: the lr a tensor, annealed in place (a new float each iteration would compile the step again)
        lr = torch.tensor(args.learning_rate, device=device) if args.compile or args.cudagraphs else args.learning_rate
        # fused Adam: one kernel a step (docs/benchmarks.md#small-widths); a compiled update traces its own
        adam = dict(fused=not (args.compile or args.cudagraphs), capturable=args.cudagraphs)
        optimizer = optim.Adam(agent.parameters(), lr=lr, eps=1e-5, **adam)
        obs_rms = RunningMeanStd(obs_dim)
        stateful = dict(agent=agent, optimizer=optimizer, obs_rms=obs_rms)
        act = agent.get_action_and_value  # the rollout's action step, once per env step
        if args.compile or args.cudagraphs:  # the same functions, compiled (the plain ones are the reference)
            update_agent, act = compiled = [Compiled(fn, args.cudagraphs) for fn in (update_agent, act)]

        def policy(obs):  # evaluation: the mean action, observations normalised with the frozen statistics
            with torch.no_grad():
                x = torch.as_tensor(obs_rms.normalize(obs, args.obs_clip), device=device)
                return agent.actor_mean(x).clamp(-1.0, 1.0).cpu().numpy()

        def evaluation():
            """Evaluate at the training envs' current mass scale, log it; returns the seconds it took."""
            eval_start = time.time()
            envs.match_drift(eval_env, train_envs[0])
            eval_returns.append(evaluate(policy, eval_env, eval_copies))
            eval_steps.append(global_step)
            writer.add_scalar("eval/episodic_return", eval_returns[-1], global_step)
            writer.add_scalar("eval/auc", float(np.trapezoid(eval_returns, eval_steps)), global_step)
            return time.time() - eval_start

        # ALGO Logic: Storage setup
        obs = torch.zeros((args.num_steps, args.num_envs, obs_dim), device=device)
        actions = torch.zeros((args.num_steps, args.num_envs, act_dim), device=device)
        logprobs = torch.zeros((args.num_steps, args.num_envs), device=device)
        rewards = torch.zeros((args.num_steps, args.num_envs), device=device)
        terminated = torch.zeros((args.num_steps, args.num_envs), device=device)
        truncated = torch.zeros((args.num_steps, args.num_envs), dtype=torch.bool, device=device)
        values = torch.zeros((args.num_steps, args.num_envs), device=device)
        final_values = torch.zeros((args.num_steps, args.num_envs), device=device)

        sizes = [f"hidden {args.hidden_dim}", f"{args.num_envs} envs x {args.num_steps} steps",
                 f"minibatch {minibatch_size}"]
        print(f"{args.exp_name}: {args.env_id}, drift {args.drift} ({args.severity}), seed {args.seed}, "
              f"device {device}, {', '.join(sizes)}, {final_step} samples ({num_iterations} iterations); "
              f"run folder {run_dir}"
              + (f"; resumed at step {checkpoint['loop']['global_step']}" if checkpoint else ""),
              file=sys.stderr, flush=True)

        raw_obs = np.zeros((args.num_envs, obs_dim), np.float32)  # the obs each env is at, unnormalised
        episode_returns, episode_lengths = [0.0] * args.num_envs, [0] * args.num_envs
        if checkpoint:  # everything as it was at the end of the checkpoint's iteration
            for name, obj in stateful.items():
                obj.load_state_dict(checkpoint[name])
            drift = checkpoint["drift"]
            eval_env.unwrapped.load_state_dict(checkpoint["eval_env"])
            episode_starts = checkpoint["episode_starts"]
            episode_actions = [list(actions_i) for actions_i in checkpoint["episode_actions"]]
            for i, env in enumerate(train_envs):  # the running episodes, replayed from their starts
                env.unwrapped.load_state_dict(episode_starts[i])
                raw_obs[i], _ = env.reset()
                for action in episode_actions[i]:
                    raw_obs[i] = env.step(action)[0]
            if not np.array_equal(raw_obs, checkpoint["raw_obs"]):
                raise RuntimeError("replaying the running episodes did not reproduce the checkpoint's observations")
            (start_iteration, global_step, n_updates, last_return, eval_steps, eval_returns, losses, eval_time,
             episode_returns, episode_lengths, compile_time, elapsed) = (checkpoint["loop"][k] for k in (
                "iteration", "global_step", "n_updates", "last_return", "eval_steps", "eval_returns", "losses",
                "eval_time", "episode_returns", "episode_lengths", "compile_time", "elapsed"))
            start_time, rng = time.time() - elapsed, checkpoint["rng"]
            random.setstate(rng["python"])
            np.random.set_state(rng["numpy"])
            torch.set_rng_state(rng["torch"])
            if rng["cuda"] is not None:
                torch.cuda.set_rng_state_all(rng["cuda"])
            saved_step = global_step
        else:
            episode_starts, episode_actions = [None] * args.num_envs, [[] for _ in range(args.num_envs)]
            for i, env in enumerate(train_envs):  # built with seed + i: the first reset is seeded
                raw_obs[i], episode_starts[i] = start_episode(env, block_scale(drift, 0, block))
            obs_rms.update(raw_obs)
        next_obs = torch.as_tensor(obs_rms.normalize(raw_obs, args.obs_clip), device=device)
        every = args.checkpoint_frequency or math.inf  # a checkpoint at the first iteration end after each multiple
        next_checkpoint = (global_step // every + 1) * every
        progress = Progress(final_step, global_step)
        for iteration in range(start_iteration + 1, num_iterations + 1):
            set_learning_rate(optimizer, args, iteration, num_iterations)  # annealed only with --anneal-lr

            for step in range(args.num_steps):
                global_step += args.num_envs
                obs[step] = next_obs
                # ALGO LOGIC: action logic
                with torch.no_grad():
                    action, logprob, _, value = act(next_obs)
                values[step], actions[step], logprobs[step] = value, action, logprob

                clipped = action.clamp(-1.0, 1.0).cpu().numpy()  # the stored action keeps its log-prob
                final_obs, step_rewards, step_ends = {}, np.zeros(args.num_envs), np.zeros((2, args.num_envs), bool)
                for i, env in enumerate(train_envs):
                    raw_obs[i], reward, term, trunc, info, final, start = env_step(
                        env, clipped[i], lambda: block_scale(drift, global_step, block))
                    episode_actions[i].append(clipped[i])
                    step_rewards[i], step_ends[:, i] = reward, (term, trunc)
                    episode_returns[i], episode_lengths[i] = episode_returns[i] + reward, episode_lengths[i] + 1
                    if term or trunc:
                        if not args.progress:
                            print(f"global_step={global_step}, episodic_return={episode_returns[i]:.1f}")
                        writer.add_scalar("charts/episodic_return", episode_returns[i], global_step)
                        writer.add_scalar("charts/episodic_length", episode_lengths[i], global_step)
                        writer.add_scalar("drift/value", info["drift"], global_step)
                        last_return, episode_returns[i], episode_lengths[i] = episode_returns[i], 0.0, 0
                        if trunc:
                            final_obs[i] = final
                        episode_starts[i], episode_actions[i] = start, []
                rewards[step] = torch.as_tensor(step_rewards, device=device)
                terminated[step], truncated[step] = torch.as_tensor(step_ends[0]), torch.as_tensor(step_ends[1])
                obs_rms.update(raw_obs)
                next_obs = torch.as_tensor(obs_rms.normalize(raw_obs, args.obs_clip), device=device)
                if final_obs:  # the truncation bootstrap: the value of each truncated episode's final observation
                    idx = list(final_obs)
                    x = torch.as_tensor(obs_rms.normalize(np.stack(list(final_obs.values())), args.obs_clip),
                                        device=device)
                    with torch.no_grad():
                        final_values[step, idx] = agent.get_value(x)

                # every eval_frequency samples, with the policy that collects them; the last one after the last update
                if global_step // args.eval_frequency > (global_step - args.num_envs) // args.eval_frequency \
                        and global_step != final_step:
                    eval_time += evaluation()
                if args.progress:
                    progress(global_step, last_return)

            # bootstrap value if not done, GAE (truncations bootstrap from their final observation)
            with torch.no_grad():
                next_values = bootstrap_values(values, agent.get_value(next_obs), final_values, truncated)
                advantages, returns = gae(rewards, values, next_values, terminated, terminated + truncated.float(),
                                          args.gamma, args.gae_lambda)

            # flatten the batch
            b = dict(obs=obs.reshape(-1, obs_dim), logprobs=logprobs.reshape(-1), actions=actions.reshape(-1, act_dim),
                     advantages=advantages.reshape(-1), returns=returns.reshape(-1), values=values.reshape(-1))

            # Optimizing the policy and value network
            b_inds, clipfracs = np.arange(batch_size), []
            for epoch in range(args.update_epochs):
                np.random.shuffle(b_inds)
                for start in range(0, batch_size, minibatch_size):
                    mb_inds = torch.as_tensor(b_inds[start:start + minibatch_size], device=device)
                    stats = update_agent({k: v[mb_inds] for k, v in b.items()}, agent, optimizer, args)
                    n_updates += 1
                    clipfracs.append(stats["clipfrac"].clone())  # (a CUDA graph's next replay overwrites it)
                if args.target_kl is not None and stats["approx_kl"] > args.target_kl:
                    break

            y_pred, y_true = b["values"].cpu().numpy(), b["returns"].cpu().numpy()
            var_y = np.var(y_true)
            explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
            logged = {"losses/value_loss": stats["v_loss"], "losses/policy_loss": stats["pg_loss"],
                      "losses/entropy": stats["entropy"], "losses/old_approx_kl": stats["old_approx_kl"],
                      "losses/approx_kl": stats["approx_kl"], "losses/clipfrac": torch.stack(clipfracs).mean()}
            for tag, value in logged.items():
                if not torch.isfinite(value):
                    raise RuntimeError(f"non-finite {tag} at step {global_step}: {value.item()}")
                losses[tag] = value.item()
                writer.add_scalar(tag, losses[tag], global_step)
            losses["losses/explained_variance"] = float(explained_var)
            writer.add_scalar("losses/explained_variance", explained_var, global_step)
            writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
            writer.add_scalar("drift/value", train_envs[0].unwrapped.drift_state()["drift"], global_step)
            not_training = eval_time + compile_time + sum(fn.seconds for fn in compiled)
            sps = int(global_step / (time.time() - start_time - not_training))
            writer.add_scalar("charts/SPS", sps, global_step)

            if global_step == final_step:
                eval_time += evaluation()

            if (stop_requested or global_step >= next_checkpoint) and iteration < num_iterations:
                writer.flush()  # what was logged up to here is kept; a resumed run purges only later steps
                save_checkpoint(run_dir / "checkpoint.pt", dict(
                    args=dataclasses.asdict(args), run_name=run_name,
                    **{name: obj.state_dict() for name, obj in stateful.items()},
                    drift=copy.deepcopy(drift), eval_env=eval_env.unwrapped.state_dict(),
                    episode_starts=episode_starts, episode_actions=[np.array(a) for a in episode_actions],
                    raw_obs=raw_obs.copy(),
                    rng=dict(python=random.getstate(), numpy=np.random.get_state(), torch=torch.get_rng_state(),
                             cuda=torch.cuda.get_rng_state_all() if device.type == "cuda" else None),
                    loop=dict(iteration=iteration, global_step=global_step, n_updates=n_updates,
                              last_return=last_return, eval_steps=eval_steps, eval_returns=eval_returns, losses=losses,
                              eval_time=eval_time, episode_returns=episode_returns, episode_lengths=episode_lengths,
                              compile_time=compile_time + sum(fn.seconds for fn in compiled),
                              elapsed=time.time() - start_time)))
                next_checkpoint, saved_step = (global_step // every + 1) * every, global_step
                if stop_requested:
                    status = "interrupted"
                    break

        if args.save_model and status == "ok":  # the live parameters and the observation statistics
            model = {"agent": {k: v.clone() for k, v in agent.state_dict().items()},
                     "obs_rms": {k: torch.as_tensor(v) for k, v in obs_rms.state_dict().items()}}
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
            global_step=global_step, env_samples=global_step,
            n_updates=n_updates, device=str(device), losses=losses,
            physics_errors=sum(env.unwrapped.physics_errors for env in train_envs),
            eval_physics_errors=eval_env.unwrapped.physics_errors if eval_env else 0,
            eval_steps=eval_steps, eval_returns=eval_returns, args=dataclasses.asdict(args)))
        writer.close()
        for opened in (*train_envs, eval_env, *eval_copies):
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
