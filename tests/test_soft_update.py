"""The target networks' soft update (Polyak averaging, tau = 0.005): target <- (1 - tau) target + tau online, in
every script that has one. At tau = 0.5 both directions of the average agree, so the check uses a small tau."""
import pytest
import torch
import torch.nn as nn
from util import ROOT, load_script

SCRIPTS = sorted(p.stem for p in (ROOT / "algorithms").glob("*.py") if "def soft_update(" in p.read_text())


def pair(seed):
    torch.manual_seed(seed)
    make = lambda: nn.Sequential(nn.Linear(3, 5), nn.ReLU(), nn.Linear(5, 2))  # noqa: E731
    return make(), make()  # two independent draws: online and target differ everywhere


def test_the_continuous_scripts_have_one():
    assert len(SCRIPTS) >= 9, SCRIPTS  # td3*, sf*: every continuous script


@pytest.mark.parametrize("name", SCRIPTS)
def test_soft_update_moves_the_target_a_fraction_tau_towards_the_online_net(name):
    module = load_script(name)
    online, target = pair(0)
    before_online = [p.detach().clone() for p in online.parameters()]
    before_target = [p.detach().clone() for p in target.parameters()]
    module.soft_update(online, target, 0.005)
    for p, p0, tp, t0 in zip(online.parameters(), before_online, target.parameters(), before_target):
        torch.testing.assert_close(tp.detach(), 0.995 * t0 + 0.005 * p0, rtol=1e-6, atol=1e-7)
        assert torch.equal(p.detach(), p0)  # the online net is read, never written
        assert not torch.allclose(tp.detach(), 0.005 * t0 + 0.995 * p0)  # the reversed average is far off
    for _ in range(99):  # 100 updates towards a fixed net: the gap shrinks by 0.995^100
        module.soft_update(online, target, 0.005)
    for p, tp, t0 in zip(online.parameters(), target.parameters(), before_target):
        torch.testing.assert_close(tp.detach() - p.detach(), 0.995**100 * (t0 - p.detach()), rtol=1e-4, atol=1e-6)
