"""Bytes per transition of the four-rooms pixel replay memory (algorithms/dqn*.py; docs/fourrooms.md,
"Implementation details": 100k slots, uint8, each frame stored once). Target: a 100,000-transition memory holds
at most 2.3 GB.

Allocates the real buffer (numpy commits the pages lazily, so this is fast and uses little RAM), sums the nbytes
of all its arrays and divides by the capacity. Capacity counts slots (frames): every step's next frame is the
following slot, and each episode end takes one extra slot for the final observation, so `capacity` slots hold
capacity - (episode ends in memory) transitions. The table below gives the cost per stored transition for a few
mean episode lengths (4000: nothing learned, every episode truncated; ~60: a good policy).

    python benchmarks/replay_memory.py [--capacity 100000] [--obs-size 84]
"""
import argparse
import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def load_buffer_class():
    spec = importlib.util.spec_from_file_location("dqn_for_replay_benchmark", ROOT / "algorithms" / "dqn.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # no side effects: the script's main block does not run
    return module.ReplayBuffer


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--capacity", type=int, default=100_000)
    parser.add_argument("--obs-size", type=int, default=84)
    parser.add_argument("--n-step", type=int, default=10)
    cli = parser.parse_args()

    obs_shape = (cli.obs_size, cli.obs_size, 3)
    rb = load_buffer_class()(cli.capacity, obs_shape, cli.n_step, 0.99, np.random.default_rng(0))
    arrays = {name: value for name, value in vars(rb).items() if isinstance(value, np.ndarray)}
    per_slot = {name: value.nbytes / cli.capacity for name, value in arrays.items()}
    total = sum(value.nbytes for value in arrays.values())
    frame = int(np.prod(obs_shape))
    print(f"capacity {cli.capacity:,} slots, frame {obs_shape} uint8 = {frame:,} bytes")
    for name, nbytes in sorted(per_slot.items(), key=lambda item: -item[1]):
        print(f"  {name:16s} {nbytes:10.1f} bytes/slot")
    print(f"bytes per slot: {total / cli.capacity:,.1f} (frame {frame:,} + bookkeeping {total / cli.capacity - frame:.1f})")
    print(f"total for {cli.capacity:,} slots: {total:,} bytes = {total / 1e9:.3f} GB = {total / 2**30:.3f} GiB "
          f"(target <= 2.3 GB: {'ok' if total <= 2.3e9 else 'OVER'})")
    print("mean episode length -> transitions held, bytes per transition, memory for 100,000 transitions:")
    for length in (4000, 1000, 60):
        transitions = cli.capacity * length / (length + 1)  # one extra slot per episode end
        per_transition = total / transitions
        print(f"  {length:5d} steps: {transitions:10,.0f} transitions, {per_transition:9,.1f} bytes, "
              f"{per_transition * 100_000 / 1e9:.3f} GB")
