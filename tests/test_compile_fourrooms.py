"""--compile in the four-rooms scripts (docs/fourrooms.md, docs/benchmarks.md#compiled-updates): dqn_sf_sc.py (its
chain step fused) ends ok, reports its compile time, and logs the losses of the same run without --compile. Every
sibling has the same lines (tests/test_siblings.py): dqn_sf_sc.py holds every line of dqn_sf.py."""
import pytest
from test_fourrooms_agents import flags, side_by_side
from util import summary

SCRIPTS = ("dqn_sf_sc",)
# 100 updates (the losses are logged every 100) at a tenth of the learning rates: at the tiny runs' rates these small
# nets amplify float rounding (compiled and eager differ by ~2e-7 at the first update, as does eager with 1e-7 noise
# in its targets) to ~15 % in 100 updates; here the compiled runs stay within 2e-5 of the eager ones
SLOW_LEARNING = flags(total_timesteps=250, learning_rate=1e-5, w_learning_rate=1e-4, feature_dim=128, hidden_dim=256)


@pytest.mark.slow
def test_compile_gives_the_plain_losses(tmp_path):
    runs = {tmp_path / f"{name}{flag}": (name, [*SLOW_LEARNING, *([flag] if flag else [])])
            for name in SCRIPTS for flag in ("", "--compile")}
    done = side_by_side(runs)
    for name in SCRIPTS:
        (status, output, run), (compiled_status, compiled_output, compiled_run) = (
            done[tmp_path / f"{name}{flag}"] for flag in ("", "--compile"))
        assert status == 0 and compiled_status == 0, (output[-3000:], compiled_output[-3000:])
        plain, compiled = summary(run), summary(compiled_run)
        assert compiled["status"] == "ok" and compiled["compile_time_s"] > 0 and plain["compile_time_s"] == 0
        assert compiled["n_updates"] == plain["n_updates"] == 100 and set(compiled["losses"]) == set(plain["losses"])
        assert compiled["losses"] == pytest.approx(plain["losses"], rel=1e-4), name
