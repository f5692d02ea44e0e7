"""--compile in the SF scripts (algorithms/sf.py and its siblings; docs/continuous.md, docs/benchmarks.md): the same
update functions under torch.compile give the plain run's numbers, and the compile time is reported apart. The run
is sf_sc.py's (the fused chain step), which holds every line of sf.py (tests/test_siblings.py).

A short run (150 updates): over longer runs the few-ulp differences of the compiled kernels reach the env's
trajectory (MuJoCo amplifies them) and the SC run's losses drift apart by ~1e-4 after 750 updates; one update is
the same to float rounding.
"""
import pytest
from test_continuous import TINY
from util import run_dirs, start_script, summary

SHORT = [*TINY, "--total-timesteps", "800", "--drift", "periodic"]  # later flags win in tyro


@pytest.mark.slow
def test_compile_gives_the_plain_numbers(tmp_path):
    """sf_sc.py with and without --compile, both runs at once."""
    flags = {"plain": [], "compiled": ["--compile"]}
    runs = {mode: start_script("sf_sc", [*SHORT, *flags[mode]], tmp_path / mode) for mode in flags}
    for process in runs.values():
        output = process.communicate(timeout=300)[0]
        assert process.returncode == 0 and "Traceback" not in output, output[-3000:]
    (plain,), (compiled,) = (map(summary, run_dirs(tmp_path / mode)) for mode in flags)
    assert compiled["status"] == "ok" and compiled["compile_time_s"] > 0 and plain["compile_time_s"] == 0
    assert compiled["losses"].keys() == plain["losses"].keys() and len(plain["losses"]) >= 7
    assert compiled["losses"] == pytest.approx(plain["losses"], rel=1e-4)
    assert compiled["n_updates"] == plain["n_updates"] == 150 and compiled["eval_steps"] == plain["eval_steps"]
