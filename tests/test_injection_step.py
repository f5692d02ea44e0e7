"""The plasticity injection inside the scripts' loops (dqn_plast.py, td3_plast.py; docs/plasticity_injection.md),
checked in-process in seconds: it happens once, at the end of env step int(injection_fraction * total_timesteps);
every network's outputs are bit-identical across it; afterwards the old last layer theta and theta2' stay as they
were while theta1' and the trunk learn, theta1' through a new optimizer parameter group."""
import copy

import pytest
import torch
from inprocess import Script
from test_roundtrip import CONTINUOUS_ARGS, FOURROOMS_ARGS
from util import ROOT

pytestmark = pytest.mark.slow  # in-process runs of the scripts: seconds each, out of `-m "not slow"`

RUNS = {
    "dqn_plast": [*FOURROOMS_ARGS, "--total-timesteps", "200", "--injection-fraction", "0.5"],  # later flags win
    "td3_plast": [*CONTINUOUS_ARGS, "--total-timesteps", "1100", "--injection-fraction", "0.8"],
}
INJECTION = {"dqn_plast": 100, "td3_plast": 880}  # both after learning starts (30, 700)
INJECT = "injected = bool(inject(networks"  # the call, with or without its arguments after `networks`


def outputs(name, ns):
    """Every network's outputs on inputs from the replay memory (read, not sampled: the run is not disturbed)."""
    with torch.no_grad():
        if name.startswith("dqn"):
            x = torch.as_tensor(ns["rb"].frames[:16])
            return [net(x).clone() for net in (ns["q_network"], ns["target_network"])]
        x, a = torch.as_tensor(ns["rb"].obs[:16]), torch.as_tensor(ns["rb"].actions[:16])
        critics = [q.clone() for k in ("qf", "qf_target") for q in ns[k](x, a)]  # both heads of each critic
        return critics + [ns["actor"](x).clone()]


def loop_inject_line(name):
    """The line of the injection inside the main loop (not the one that rebuilds the structure on a resume)."""
    lines = (ROOT / "algorithms" / f"{name}.py").read_text().splitlines()
    found = [i + 1 for i, line in enumerate(lines) if INJECT in line and "checkpoint" not in lines[i - 1]]
    assert len(found) == 1, found
    return found[0]


@pytest.mark.parametrize("name", sorted(RUNS))
def test_injection_at_its_step_changes_no_output_then_trains_theta1_and_the_trunk(name, tmp_path, monkeypatch,
                                                                                 one_thread):
    script, at = Script(name, monkeypatch), {}
    inject_line = loop_inject_line(name)
    after_line = inject_line + 1

    def watcher(ns, lineno):
        if lineno == inject_line:
            assert "step" not in at, "injected twice"
            at["step"], at["before"] = ns["global_step"], outputs(name, ns)
            at["groups"] = [len(opt.param_groups) for _, _, opt in ns["networks"]]
        elif lineno == after_line and "step" in at and "heads" not in at:
            at["after"] = outputs(name, ns)
            at["heads"] = [copy.deepcopy(m.state_dict()) for net, _, _ in ns["networks"] for m in net.modules()
                           if type(m).__name__ == "InjectedHead"]
            at["trunks"] = [{k: v.clone() for k, v in net.state_dict().items() if ".theta" not in k}
                            for net, _, _ in ns["networks"]]

    script.watch(watcher)
    ns = script.run([*RUNS[name], "--no-progress", "--runs-dir", tmp_path])
    assert ns is not None and ns["global_step"] == ns["args"].total_timesteps  # ran to its end
    assert at["step"] == INJECTION[name] == int(ns["args"].injection_fraction * ns["args"].total_timesteps)
    for before, after in zip(at["before"], at["after"]):
        assert torch.equal(before, after)  # Q (and the actor's action) unchanged, bit for bit
    heads = [m for net, _, _ in ns["networks"] for m in net.modules() if type(m).__name__ == "InjectedHead"]
    assert len(heads) == len(at["heads"]) == len(ns["networks"])
    for head, then in zip(heads, at["heads"]):
        now = head.state_dict()
        for key in now:
            if key.startswith(("theta.", "theta2.")):
                assert torch.equal(now[key], then[key]), f"{key} moved after the injection"
            else:
                assert not torch.equal(now[key], then[key]), f"{key} did not learn after the injection"
        torch.testing.assert_close(then["theta1.weight"], then["theta2.weight"], rtol=0, atol=0)
    for (net, _, _), then in zip(ns["networks"], at["trunks"]):
        trunk = {k: v for k, v in net.state_dict().items() if ".theta" not in k}
        assert trunk.keys() == then.keys() and any(not torch.equal(trunk[k], then[k]) for k in trunk)
    for (_, _, opt), groups, head in zip(ns["networks"], at["groups"], heads):
        # the optimizer steps theta1' in a parameter group of its own, added at the injection
        assert any(all(p is q for p, q in zip(group["params"], head.theta1.parameters()))
                   for group in opt.param_groups[groups:])
