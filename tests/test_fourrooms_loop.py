"""The four-rooms scripts' loops, in-process (a second each): the exploration epsilon every step follows the
linear schedule (1 -> end_e over exploration_steps, then end_e), and the target network becomes a copy of the
online network exactly at the multiples of --target-network-frequency (the online network as its update left
it: a copy in the wrong direction leaves the target unchanged and the online net reverted)."""
import pytest
import torch
from inprocess import Script, main_loop_first_line
from test_roundtrip import FOURROOMS
from util import ROOT

pytestmark = pytest.mark.slow  # in-process runs of the scripts: seconds each, out of `-m "not slow"`

ARGS = ["--total-timesteps", "90", "--steps-per-task", "90", "--learning-starts", "20", "--train-frequency", "1",
        "--batch-size", "4", "--buffer-size", "200", "--eval-frequency", "90", "--eval-steps", "10", "--obs-size",
        "16", "--max-episode-steps", "25", "--checkpoint-frequency", "0", "--exploration-steps", "40",
        "--start-e", "0.9", "--end-e", "0.2", "--target-network-frequency", "15", "--feature-dim", "16",
        "--hidden-dim", "32", "--no-progress"]


def line_of(name, text):
    lines = (ROOT / "algorithms" / f"{name}.py").read_text().splitlines()
    found = [i + 1 for i, line in enumerate(lines) if text in line and line.startswith(" " * 20)]  # in the loop
    assert len(found) == 1, (text, found)
    return found[0]


def params(net):
    return [p.detach().clone() for p in net.parameters()]


@pytest.mark.parametrize("name", FOURROOMS)
def test_epsilon_schedule_and_target_copies_in_the_loop(name, tmp_path, monkeypatch, one_thread):
    first, copy_line = main_loop_first_line(name), line_of(name, "target_network.load_state_dict(")
    online_name = "sf_network" if "_sf" in name else "q_network"
    epsilon, copies, equal = {}, {}, {}

    def watcher(ns, lineno):
        if lineno == first and "epsilon" in ns and "global_step" in ns:
            step = ns["global_step"] - 1  # the loop variable is already the next step's: this one just ended
            epsilon[step] = ns["epsilon"]
            equal[step] = all(torch.equal(p, q) for p, q in zip(ns[online_name].state_dict().values(),
                                                                ns["target_network"].state_dict().values()))
            if step in copies:  # the target holds what the online net was right before the copy; so does the net
                for saved, p, q in zip(copies[step], ns[online_name].parameters(), ns["target_network"].parameters()):
                    assert torch.equal(saved, q.detach()) and torch.equal(saved, p.detach())
        elif lineno == copy_line:
            copies[ns["global_step"]] = params(ns[online_name])

    script = Script(name, monkeypatch)
    script.watch(watcher)
    ns = script.run([*ARGS, "--runs-dir", tmp_path])
    assert ns is not None and ns["global_step"] == 90
    # epsilon of step t (1-based): 0.9 + (0.2 - 0.9) (t - 1) / 40, down to 0.2 from step 29 on
    for t, value in epsilon.items():
        assert value == pytest.approx(max(0.9 - 0.7 * (t - 1) / 40, 0.2), abs=1e-12), t
    assert sorted(epsilon) == list(range(1, 90))
    # one copy at each multiple of 15 once learning started (step 20); between, the trained online net differs
    assert sorted(copies) == [30, 45, 60, 75, 90]
    assert [t for t in range(21, 90) if equal[t]] == [30, 45, 60, 75]
