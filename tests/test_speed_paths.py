"""The speed paths of docs/benchmarks.md#small-widths, wired in every script (in process, up to the main loop): one
torch thread unless --threads says otherwise (0: torch's own count), and fused Adam on the plain path only (a
compiled update traces its own Adam). Their numbers are checked where the maths is: tests/test_soft_update.py,
tests/test_consolidation.py and the hand-computed updates."""
import pytest
import torch

from inprocess import Script, Stop, main_loop_first_line
from test_continuous import TINY as BODIES
from test_fourrooms_agents import TINY as FOURROOMS
from test_ppo import TINY as PPO
from util import ROOT

SCRIPTS = sorted(p.stem for p in (ROOT / "algorithms").glob("*.py"))


def set_up(name, argv, monkeypatch):
    """The script's namespace at the first line of its main loop."""
    script, line, seen = Script(name, monkeypatch), main_loop_first_line(name), {}

    def watcher(namespace, lineno):
        if lineno == line:
            seen.update(namespace)
            raise Stop

    script.watch(watcher)
    script.run(argv)
    return seen


@pytest.mark.slow  # builds each script's envs and networks
@pytest.mark.parametrize("name", SCRIPTS)
def test_threads_and_fused_adam_reach_every_script(name, monkeypatch, tmp_path):
    tiny = PPO if name == "ppo" else FOURROOMS if name.startswith("dqn") else BODIES
    threads = torch.get_num_threads()
    try:
        for extra, want_threads, fused in (([], 1, True), (["--threads", "2", "--compile"], 2, False)):
            torch.set_num_threads(3)  # neither: the script must set it
            namespace = set_up(name, [*tiny, "--runs-dir", tmp_path, *extra], monkeypatch)
            assert torch.get_num_threads() == want_threads, extra
            optimizers = [v for v in namespace.values() if isinstance(v, torch.optim.Optimizer)]
            assert optimizers and all(o.defaults["fused"] is fused for o in optimizers), (extra, optimizers)
        if name == "td3":  # 0: torch's own count, untouched (the same line in every script)
            torch.set_num_threads(3)
            set_up(name, [*tiny, "--runs-dir", tmp_path, "--threads", "0"], monkeypatch)
            assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(threads)
