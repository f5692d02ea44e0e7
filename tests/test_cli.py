"""The argument layer of every script, in process (no subprocess, nothing built): each bad input is a ValueError of
one line (the script prints it as `error: ...` and exits 2, tests/test_continuous.py checks that end to end)."""
import os

import pytest

from util import ROOT, load_script

SCRIPTS = sorted(p.stem for p in (ROOT / "algorithms").glob("*.py"))
FOURROOMS = [s for s in SCRIPTS if s.startswith("dqn")]
CASES = [
    (["--drift", "sideways"], "invalid choice 'sideways' for argument '--drift'. Expected one of ('periodic', "),
    (["--severity", "3"], "invalid choice '3' for argument '--severity'"),
    (["--seed", "abc"], "--seed: invalid literal for int() with base 10: 'abc' (see --help)"),
    (["--no-such-flag", "1"], "unrecognized options: --no-such-flag, 1 (see --help)"),
    (["--seed"], "missing value for argument '--seed'"),
    (["--threads", "-1"], "--threads must be >= 0 (0: torch's default), got -1"),
    (["--resume", "/no/such/folder"], "--resume /no/such/folder: no such folder"),
    (["--resume", "/no/such/folder", "--seed", "3"], "--resume continues a run with its own arguments; it takes no "
                                                      "--seed (only --progress / --no-progress, and --runs-dir, "),
    (["--total-timestep", "1000"], "unrecognized options: --total-timestep, 1000; did you mean --total-timesteps? "),
    (["--runs-dir", "/proc/runs"], "--runs-dir /proc/runs: cannot make a folder in /proc ("),  # not a traceback
]


@pytest.mark.parametrize("script", SCRIPTS)
def test_bad_input_is_one_line(script):
    module = load_script(script)
    cases = CASES + ([(["--obs-size", "0"], "--obs-size must be >= 8, got 0")] if script in FOURROOMS else
                     [(["--env-id", "nope"], "valid: cheetah, walker, quadruped, humanoid, or any dm_control"),
                      (["--env-id", "fourrooms"], "four rooms has discrete actions")])
    for argv, message in cases:
        with pytest.raises(ValueError) as error:
            module.parse_args(argv)
        assert message in str(error.value) and "\n" not in str(error.value), (argv, str(error.value))


@pytest.mark.parametrize("script", SCRIPTS)
def test_bad_folders_are_one_line_before_any_work(script, tmp_path):
    module = load_script(script)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(ValueError, match=r"checkpoint.pt: give the run's folder \(the one holding checkpoint.pt\)"):
        module.parse_args(["--resume", str(tmp_path / "run" / "checkpoint.pt")])
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match=r"^--runs-dir .*/file/runs: cannot make a folder in .*/file \("):
        module.parse_args(["--runs-dir", str(tmp_path / "file" / "runs")])
    tmp_path.chmod(0o500)  # read-only (root writes anyway: the checks above and /proc stand for it there)
    try:
        if os.access(tmp_path, os.W_OK) and os.getuid() != 0:
            pytest.fail("chmod did not make the folder read-only")
        if os.getuid() != 0:
            with pytest.raises(ValueError, match="cannot make a folder in .*Permission denied"):
                module.parse_args(["--runs-dir", str(tmp_path / "runs")])
    finally:
        tmp_path.chmod(0o700)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "run"]  # the checks leave nothing behind


@pytest.mark.parametrize("script", SCRIPTS)
def test_an_int_flag_takes_1e5(script):
    module = load_script(script)
    args, checkpoint = module.parse_args(["--total-timesteps", "1e5", "--eval-frequency=2.5e4"])
    assert (args.total_timesteps, args.eval_frequency, checkpoint) == (100_000, 25_000, None)
    assert type(args.total_timesteps) is int
    with pytest.raises(ValueError, match="--seed"):
        module.parse_args(["--seed", "1.5"])  # not an integer: refused, not rounded
