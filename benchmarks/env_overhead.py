"""Steps per second of our wrapped envs against the raw simulators, measured side by side in one run.

For each body: raw dm_control `suite.load(domain, task)` against `envs.make_env(body)`; for four rooms: raw
miniworld `FourRooms` at the same 84x84 resolution against `envs.make_env("fourrooms")`. The two are stepped
with the same pre-drawn random actions, in interleaved blocks (A B A B ...), resets included in both, and the
ratio wrapped / raw of the summed times is printed. Target: >= 0.9 for every body.

    python benchmarks/env_overhead.py [--steps 20000] [--blocks 10]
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


def run_block(step, reset, actions):
    start = time.perf_counter()
    for action in actions:
        if step(action):
            reset()
    return time.perf_counter() - start


def raw_dmc(env_id, seed):
    from dm_control import suite

    domain, task = envs.BODIES.get(env_id, env_id).split("-", 1)
    env = suite.load(domain, task, task_kwargs={"random": seed})
    env.reset()
    return (lambda a: env.step(a).last()), env.reset, env.action_spec().shape[0]


def wrapped(env_id, seed):
    env = envs.make_env(env_id, drift="periodic", seed=seed)
    env.reset(seed=seed)

    def step(a):
        _, _, terminated, truncated, _ = env.step(a)
        return terminated or truncated

    return step, env.reset, env.action_space


def raw_fourrooms(seed):
    from miniworld.envs.fourrooms import FourRooms

    with contextlib.redirect_stdout(io.StringIO()):  # its "Falling back to num_samples=4", as envs.py does
        env = FourRooms(obs_width=84, obs_height=84)
    env.reset(seed=seed)

    def step(a):
        _, _, terminated, truncated, _ = env.step(a)
        return terminated or truncated

    return step, env.reset


def measure(name, raw_step, raw_reset, our_step, our_reset, actions, blocks):
    raw_t = ours_t = 0.0
    for chunk in np.array_split(actions, blocks):
        raw_t += run_block(raw_step, raw_reset, chunk)
        ours_t += run_block(our_step, our_reset, chunk)
    n = len(actions)
    print(f"{name:12s} raw {n / raw_t:9.0f} steps/s   ours {n / ours_t:9.0f} steps/s   ratio {raw_t / ours_t:.3f}",
          flush=True)
    return raw_t / ours_t


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20000, help="steps per env and side (bodies)")
    parser.add_argument("--fourrooms-steps", type=int, default=4000, help="steps per side in four rooms")
    parser.add_argument("--blocks", type=int, default=10, help="interleaved blocks per side")
    parser.add_argument("--envs", nargs="*", default=[*envs.BODIES, envs.FOURROOMS], help="env ids to measure")
    args = parser.parse_args()
    if args.steps < args.blocks or args.fourrooms_steps < args.blocks:
        parser.error("--steps and --fourrooms-steps must be >= --blocks")
    rng = np.random.default_rng(0)
    ratios = {}
    for env_id in args.envs:
        if env_id == envs.FOURROOMS:
            raw_step, raw_reset = raw_fourrooms(0)
            our_step, our_reset = wrapped(env_id, 0)[:2]
            actions = rng.integers(0, 3, size=args.fourrooms_steps)  # raw FourRooms has 3 actions
        else:
            raw_step, raw_reset, dim = raw_dmc(env_id, 0)
            our_step, our_reset, _ = wrapped(env_id, 0)
            actions = rng.uniform(-1, 1, size=(args.steps, dim)).astype(np.float32)
        ratios[env_id] = measure(env_id, raw_step, raw_reset, our_step, our_reset, actions, args.blocks)
    worst = min(ratios, key=ratios.get)
    print(f"worst ratio {ratios[worst]:.3f} ({worst}); target >= 0.9: {'met' if ratios[worst] >= 0.9 else 'MISSED'}")
