"""Steps per second of our wrapped envs against the raw simulators, measured side by side in one run.

For each body: raw dm_control `suite.load(domain, task)` against `envs.make_env(body)`; for four rooms: raw
miniworld `FourRooms` at the same 84x84 resolution against `envs.make_env("fourrooms")`. Both are stepped with
the same pre-drawn random actions, resets included. The run is `--rounds` identical rounds: each restarts both
envs from the same seed and replays the same actions, in `--blocks` interleaved blocks (raw first in even blocks,
ours first in odd ones), so every round does the same work and differs from the others only by the machine's
noise. Printed per env: the ratio ours / raw (raw time / our time) of every round, their median, interquartile
range and min..max, in wall-clock time and in process CPU time (less disturbed by other jobs on a shared machine;
on a quiet one the two agree). Targets on the wall-clock median: >= 0.9 for every body, >= 0.95 for four rooms.

    python benchmarks/env_overhead.py [--steps 2000] [--fourrooms-steps 800] [--rounds 10] [--blocks 10]
"""

import argparse
import contextlib
import io
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs  # noqa: E402

import numpy as np  # noqa: E402

# the raw simulators are imported here before any of our envs: give them the same headless defaults
envs.headless_default("MUJOCO_GL", "egl")
envs.headless_default("PYGLET_HEADLESS", "true")

TARGETS = {envs.FOURROOMS: 0.95}  # every other env: DEFAULT_TARGET
DEFAULT_TARGET = 0.9


def run_block(step, reset, actions):
    """Wall-clock and process CPU seconds (all threads: a software OpenGL renderer draws in several)."""
    wall, cpu = time.perf_counter(), time.process_time()
    for action in actions:
        if step(action):
            reset()
    return np.array([time.perf_counter() - wall, time.process_time() - cpu])


def spread(ratios):
    q1, median, q3 = np.percentile(ratios, [25, 50, 75])
    return f"median {median:.3f}  IQR {q1:.3f}..{q3:.3f}  min..max {min(ratios):.3f}..{max(ratios):.3f}"


def raw_dmc(env_id, seed):
    """step, reset, restart (back to the state right after construction) and the action size."""
    from dm_control import suite

    domain, task = envs.BODIES.get(env_id, env_id).split("-", 1)
    env = suite.load(domain, task, task_kwargs={"random": seed})

    def restart():
        env.task.random.seed(seed)  # the task draws its initial states from it
        env.reset()

    return (lambda a: env.step(a).last()), env.reset, restart, env.action_spec().shape[0]


def wrapped(env_id, seed):
    env = envs.make_env(env_id, drift="periodic", seed=seed)

    def step(a):
        _, _, terminated, truncated, _ = env.step(a)
        return terminated or truncated

    return step, env.reset, lambda: env.reset(seed=seed)  # a seeded reset restarts the drift clock too


def raw_fourrooms(seed):
    from miniworld.envs.fourrooms import FourRooms

    with contextlib.redirect_stdout(io.StringIO()):  # its "Falling back to num_samples=4", as envs.py does
        env = FourRooms(obs_width=84, obs_height=84)

    def step(a):
        _, _, terminated, truncated, _ = env.step(a)
        return terminated or truncated

    return step, env.reset, lambda: env.reset(seed=seed)


def measure(name, raw, ours, actions, rounds, blocks):
    """raw, ours: (step, reset, restart). Median over rounds of raw time / our time (> 1: ours is faster)."""
    for step, reset, restart in (raw, ours):  # warm-up, untimed: one block's worth of steps
        restart()
        run_block(step, reset, actions[:len(actions) // blocks])
    raw_times, our_times = np.zeros((rounds, 2)), np.zeros((rounds, 2))  # (wall, cpu) seconds of each round
    for r in range(rounds):
        raw[2](), ours[2]()  # untimed: every round starts from the same state
        for i, chunk in enumerate(np.array_split(actions, blocks)):
            if i % 2 == 0:  # neither side always runs first
                raw_times[r] += run_block(*raw[:2], chunk)
                our_times[r] += run_block(*ours[:2], chunk)
            else:
                our_times[r] += run_block(*ours[:2], chunk)
                raw_times[r] += run_block(*raw[:2], chunk)
    wall, cpu = (raw_times / our_times).T
    n = len(actions)
    print(f"{name:12s} raw {n / raw_times[:, 0].min():7.0f} steps/s  ours {n / our_times[:, 0].min():7.0f} steps/s"
          f" (fastest round)  ratio {spread(wall)}  (CPU time: {spread(cpu)})", flush=True)
    print(f"{'':12s} per round {' '.join(f'{r:.3f}' for r in wall)}  (CPU time: {' '.join(f'{r:.3f}' for r in cpu)})",
          flush=True)
    return float(np.median(wall))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000, help="steps per round and side (bodies)")
    parser.add_argument("--fourrooms-steps", type=int, default=800, help="steps per round and side in four rooms")
    parser.add_argument("--rounds", type=int, default=10, help="identical rounds per env, one ratio each")
    parser.add_argument("--blocks", type=int, default=10, help="interleaved blocks per side in each round")
    parser.add_argument("--envs", nargs="*", default=[*envs.BODIES, envs.FOURROOMS], help="env ids to measure")
    args = parser.parse_args()
    if args.rounds < 1 or args.blocks < 1:
        parser.error("--rounds and --blocks must be >= 1")
    if min(args.steps, args.fourrooms_steps) < args.blocks:
        parser.error("--steps and --fourrooms-steps must be >= --blocks")
    rng = np.random.default_rng(0)
    ratios = {}
    for env_id in args.envs:
        if env_id == envs.FOURROOMS:
            raw = raw_fourrooms(0)
            actions = rng.integers(0, 3, size=args.fourrooms_steps)  # raw FourRooms has 3 actions
        else:
            *raw, dim = raw_dmc(env_id, 0)
            actions = rng.uniform(-1, 1, size=(args.steps, dim)).astype(np.float32)
        ratios[env_id] = measure(env_id, raw, wrapped(env_id, 0), actions, args.rounds, args.blocks)
    missed = [env_id for env_id, r in ratios.items() if r < TARGETS.get(env_id, DEFAULT_TARGET)]
    worst = min(ratios, key=ratios.get)
    print(f"worst median ratio {ratios[worst]:.3f} ({worst}); targets (bodies >= {DEFAULT_TARGET}, four rooms >= "
          f"{TARGETS[envs.FOURROOMS]}): {'met' if not missed else 'MISSED by ' + ', '.join(missed)}")
