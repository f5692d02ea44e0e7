"""experiments/sweep.py and experiments/plot.py: the grid and its run names, which runs a rerun skips, resumes or
reruns, the dry-run counts of the paper grids, the Slurm job list and request checks, the bootstrap CI by hand, the
figures' data on hand-made runs; slow: sweeps of a fake script (local pool and submitit's local executor) and one
real tiny sweep. A Slurm job's signals and sweeps on a real Slurm: test_slurm.py."""
import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from util import FAKE_SCRIPT_ARGS, ROOT, load_script, user_env

sys.path.insert(0, str(ROOT / "experiments"))
import plot  # noqa: E402
import sweep  # noqa: E402

sys.path.insert(0, str(ROOT / "experiments" / "reproduction"))
import claims  # noqa: E402
import length  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
import chain_response  # noqa: E402

PAPER = ROOT / "experiments" / "paper"


def grid(**kw):
    return dict(dict(scripts=["td3", "sf_sc"], env_ids=["cheetah"], drifts=["none", "periodic"], seeds=[1, 2],
                     flag_sets={"default": ()}), **kw)


# Grid and run names ----------------------------------------------------------------------------------------------
def test_grid_expands_every_combination_with_deterministic_names():
    runs = sweep.expand(grid(flag_sets={"a": ("--x", "1"), "b": ()}))
    assert len(runs) == 2 * 1 * 2 * 1 * 2 * 2  # scripts x envs x drifts x severities (default severe) x sets x seeds
    assert runs[0].name == "td3__cheetah__none__severe__a__s1"
    assert runs[1].name == "td3__cheetah__none__severe__a__s2"  # seeds innermost
    assert runs[2].name == "td3__cheetah__none__severe__b__s1"
    assert runs[-1].name == "sf_sc__cheetah__periodic__severe__b__s2"
    assert runs[0].exp_name == "td3__none__severe__a" and runs[0].flags == ("--x", "1")
    assert len({r.name for r in runs}) == len(runs)
    assert [r.name for r in sweep.expand(grid())] == [r.name for r in sweep.expand(grid())]


def test_grid_refuses_unknown_values_and_conflicting_cells():
    with pytest.raises(ValueError, match="drift"):
        sweep.expand(grid(drifts=["sine"]))
    with pytest.raises(ValueError, match="severity"):
        sweep.expand(grid(severities=["extreme"]))
    with pytest.raises(ValueError, match="seeds"):
        sweep.expand(grid(seeds=[]))
    a, b = sweep.expand(grid(flag_sets={"x": ("--a",)})), sweep.expand(grid(flag_sets={"x": ("--b",)}))
    with pytest.raises(ValueError, match="two flag lists"):
        sweep.dedupe(a + b)
    assert len(sweep.dedupe(a + a)) == len(a)
    assert sweep.parse_flag_sets(["k3=--num-consolidation-variables 3", "none="]) == {
        "k3": ("--num-consolidation-variables", "3"), "none": ()}
    with pytest.raises(ValueError):
        sweep.parse_flag_sets(["no_equals_sign"])


def test_toml_grid_blocks_take_the_top_level_defaults(tmp_path):
    path = tmp_path / "g.toml"
    path.write_text('seeds = [1, 2, 3]\ndrifts = ["ou"]\nflag_sets = { base = "--a 1" }\n'
                    '[[grid]]\nscripts = ["td3"]\nenv_ids = ["walker", "cheetah"]\n'
                    '[[grid]]\nscripts = ["dqn"]\nenv_ids = ["fourrooms"]\nseeds = [7]\n'
                    'flag_sets = { k3 = ["--k", "3"], base = ["--a", "1"] }\n')
    runs = sweep.load_grid(path)
    assert [r.name for r in runs] == [f"td3__{e}__ou__severe__base__s{s}" for e in ("walker", "cheetah")
                                      for s in (1, 2, 3)] + ["dqn__fourrooms__ou__severe__k3__s7",
                                                             "dqn__fourrooms__ou__severe__base__s7"]
    assert runs[0].flags == ("--a", "1") and runs[-2].flags == ("--k", "3")


def test_env_steps_follow_the_flags_and_the_paper_budgets():
    run = sweep.expand(grid())[0]
    assert sweep.env_steps(run) == 2_000_000
    assert sweep.env_steps(run.__class__(**{**run.__dict__, "env_id": "humanoid"})) == 3_000_000
    assert sweep.env_steps(run.__class__(**{**run.__dict__, "flags": ("--total-timesteps", "5000")})) == 5000
    four = run.__class__(**{**run.__dict__, "script": "dqn", "env_id": "fourrooms"})
    assert sweep.env_steps(four) == 20_000_000
    assert sweep.env_steps(four.__class__(**{**four.__dict__, "flags": ("--tasks", "1", "2", "--steps-per-task",
                                                                       "300", "--seed-offset")})) == 600


# Skip finished, resume interrupted, rerun failed -----------------------------------------------------------------
def fake_run_folder(cell, t, status=None, checkpoint=False):
    d = cell / f"cheetah__exp__1__{t}"
    d.mkdir(parents=True)
    if status:
        (d / "summary.json").write_text(json.dumps({"status": status}))
    if checkpoint:
        (d / "checkpoint.pt").write_bytes(b"x")
    return d


def test_cell_states_on_hand_made_run_folders(tmp_path):
    run = sweep.expand(grid())[0]
    cell = tmp_path / run.name
    assert sweep.state(cell) == ("new", None)
    cmd, what = sweep.command(run, cell, "algos", python="py")
    assert what == "new" and cmd[:2] == ["py", str(Path("algos") / "td3.py")]
    assert cmd[cmd.index("--runs-dir") + 1] == str(cell) and cmd[cmd.index("--exp-name") + 1] == run.exp_name
    old = fake_run_folder(cell, 100, "failed")
    assert sweep.state(cell) == ("rerun", old)  # failed, no checkpoint
    newer = fake_run_folder(cell, 200, "interrupted", checkpoint=True)
    assert sweep.state(cell) == ("resume", newer)  # the latest by its unix time, not the older
    total = sweep.env_steps(run)
    assert sweep.steps_left(run, cell) == total  # no step in the summary, an unreadable checkpoint: the whole run
    torch.save({"loop": {"global_step": 40}}, newer / "checkpoint.pt")
    assert sweep.steps_left(run, cell) == total - 40  # killed without a summary's step: the checkpoint's
    (newer / "summary.json").write_text(json.dumps({"status": "interrupted", "global_step": 30}))
    assert sweep.steps_left(run, cell) == total - 30  # the sweep's ETA counts only the rest of a resumed run
    assert sweep.command(run, cell, "algos", python="py")[0] == ["py", str(Path("algos") / "td3.py"), "--resume",
                                                                 str(newer)]
    (newer / "checkpoint.pt").unlink()
    (newer / "summary.json").unlink()  # killed before its first checkpoint: no summary, no checkpoint
    assert sweep.state(cell) == ("rerun", newer)
    sweep.prepare(run, cell)  # a rerun moves the dead folder aside
    assert (cell / "stale" / newer.name).is_dir() and sweep.state(cell) == ("rerun", old)
    assert json.loads((cell / "sweep.json").read_text())["name"] == run.name
    done = fake_run_folder(cell, 300, "ok", checkpoint=False)
    assert sweep.state(cell) == ("done", done)
    other = run.__class__(**{**run.__dict__, "flags": ("--other",)})
    with pytest.raises(ValueError, match="was run with flags"):
        sweep.prepare(other, cell)


def test_a_resume_passes_the_flags_a_checkpoint_does_not_restore(tmp_path):
    run = sweep.Run("td3", "cheetah", "periodic", "severe", "quiet", ("--hidden-dim", "32", "--no-progress"), 1)
    cell = tmp_path / run.name
    fake_run_folder(cell, 100, "interrupted", checkpoint=True)
    cmd, what = sweep.command(run, cell, "algos", python="py")
    assert what == "resume" and cmd[2] == "--resume" and cmd[4:] == ["--no-progress"]  # not --hidden-dim again


def test_a_cell_runs_in_one_sweep_or_job_at_a_time(tmp_path):
    import fcntl

    run = sweep.Run("td3", "cheetah", "periodic", "severe", "default", (), 1)
    cell = tmp_path / run.name
    cell.mkdir()
    with open(cell / "log.txt", "a") as held:  # what a running sweep or job holds
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(sweep.CellBusy, match="being run by another sweep or job"):
            sweep.launch(run, cell, tmp_path / "no_algos")
    assert not (cell / "sweep.json").exists()  # refused before any change to the cell


def test_slurm_requests_are_checked_against_the_partitions_nodes():
    sinfo = ("debug*|2|21694|(null)|infinite\ngpu|64|512000|gpu:a100:4(S:0-1)|2-00:00:00\n"
             "gpu|32|256000|gpu:2|2-00:00:00\n")  # sinfo -h -N -o '%P|%c|%m|%G|%l': two GPU nodes
    args = sweep.parse_args(["--backend", "slurm"])  # the defaults: 1 GPU, 8 CPUs, 32 GB, 2880 min
    assert sweep.resource_problems(args, sinfo) == [
        "--cpus-per-task 8: the largest node of partition debug has 2 CPUs",
        "--mem-gb 32: the largest node of partition debug has 21694 MB",
        "--gpus 1: no node of partition debug has a GPU (--gpus 0 on CPU nodes)"]
    assert sweep.resource_problems(sweep.parse_args(["--partition", "gpu"]), sinfo) == []
    assert sweep.resource_problems(sweep.parse_args(["--partition", "gpu", "--gpus", "5", "--time", "2881"]),
                                   sinfo) == ["--gpus 5: the nodes of partition gpu have 4 GPUs",
                                              "--time 2881: partition gpu allows at most 2880 minutes"]
    assert sweep.resource_problems(sweep.parse_args(["--partition", "cpu"]), sinfo) == [
        "no partition 'cpu' (sinfo lists debug, gpu)"]
    assert sweep.parse_minutes("1-02:03:00") == 1560 + 3 and sweep.parse_minutes("30:00") == 30


def test_error_lines_of_a_failed_job_and_of_a_scripts_log(tmp_path):
    trace = ("submitit.core.utils.FailedJobError: Job (task=0) failed during processing with trace:\n"
             "----------------------\nTraceback (most recent call last):\n  File \"sweep.py\", line 9\n"
             "RuntimeError: td3__x exited with status 1; log in /r/log.txt\n\n"
             "You can check full logs with 'job.stderr(0)' and 'job.stdout(0)'or at paths:\n"
             "  - /r/submitit/11/11_0_log.err\n  - /r/submitit/11/11_0_log.out\n")
    assert sweep.error_line(trace) == "RuntimeError: td3__x exited with status 1; log in /r/log.txt"
    assert sweep.error_line("sbatch: error: Batch job submission failed\n") == (
        "sbatch: error: Batch job submission failed")
    (tmp_path / "log.txt").write_text("# 2026 new: a\nValueError: old attempt\n# 2026 resume: b\nstep 10\n"
                                      "Traceback (most recent call last):\n  x\nKeyError: 'loop'\nsweep: done\n")
    assert sweep.log_error(tmp_path) == "KeyError: 'loop'"  # this attempt's, not the one before
    (tmp_path / "log.txt").write_text("# 2026 new: a\nValueError: old attempt\n# 2026 resume: b\nstep 10\n")
    assert sweep.log_error(tmp_path) == ""


def test_sweep_messages_a_new_user_meets(tmp_path, capsys):
    base = ["--env-ids", "cheetah", "--seeds", "1", "2", "--runs-dir", str(tmp_path)]
    assert sweep.main(["--scripts", "td3x", *base]) == 2
    assert "td3x (did you mean td3" in capsys.readouterr().err
    runs = sweep.expand(dict(scripts=["td3"], env_ids=["cheetah"], seeds=[1, 2]))
    for r in runs:
        fake_run_folder(tmp_path / r.name, 1, "ok")
    assert sweep.main(["--scripts", "td3", *base]) == 0
    assert "sweep: 2 runs, all done" in capsys.readouterr().err
    other = tmp_path / "td3__cheetah__periodic__severe__default__s2" / "sweep.json"
    other.write_text(json.dumps({"flags": ["--hidden-dim", "64"]}))
    assert sweep.main(["--scripts", "td3", *base, "--dry-run", "--backend", "submitit-local", "--cpus-per-task",
                       "2", "--time", "60", "--gpus", "0", "--mem-gb", "4", "--job-name", "demo"]) == 0
    out = capsys.readouterr().out
    assert "REFUSED" in out and "was run with flags" in out and "a real run exits 2" in out  # not "done"
    assert (f"slurm: 1 array job of 0 tasks (at most 64 at once), partition the default partition, --time 60 min, "
            f"0 GPUs, 2 CPUs, 4 GB a task, job name demo") in out and str(tmp_path / "submitit") in out
    p = sweep.Progress({runs[0]: 100, runs[1]: 100}, skipped=0, workers=2)
    p.launched(runs[0], p.start)
    p.launched(runs[1], p.start)
    p.finished(runs[0], ok=True, now=p.start + 10)
    assert p.line(running=1, now=p.start + 30).endswith("ETA unknown (the running runs are past their script's pace)")


def paper_totals(name, runs_dir):
    runs = sweep.load_grid(PAPER / f"{name}.toml")
    with open(os.devnull, "w") as null:
        return sweep.dry_run(runs, runs_dir, set(), stream=null), runs


def test_dry_run_counts_of_the_paper_grids(tmp_path):
    totals, _ = paper_totals("fig5_bodies", tmp_path)
    # 8 methods x 5 seeds on 3 bodies at 2M steps, and on humanoid at 3M
    assert (totals["runs"], totals["env_steps"]) == (160, 8 * 5 * (3 * 2_000_000 + 3_000_000))
    totals, _ = paper_totals("fig3_fourrooms", tmp_path)
    assert (totals["runs"], totals["env_steps"]) == (35, 35 * 4 * 5_000_000)
    totals, runs = paper_totals("k_sweep", tmp_path)
    # bodies: sf_sc K 3, 6, 9 and sf; four rooms: dqn_sf_sc K 3, 6, 9 and dqn_sf; 5 seeds each
    assert (totals["runs"], totals["env_steps"]) == (4 * 4 * 5 + 4 * 5, 4 * 5 * 9_000_000 + 4 * 5 * 20_000_000)
    assert {r.flag_set for r in runs} == {"k3", "k6", "paper"}
    for r in runs[:3]:  # finished cells of the grid are not counted as to run
        fake_run_folder(tmp_path / r.name, 1, "ok")
    fake_run_folder(tmp_path / runs[3].name, 1, "interrupted", checkpoint=True)
    totals, _ = paper_totals("k_sweep", tmp_path)
    assert (totals["done"], totals["resume"], totals["to_run"]) == (3, 1, 97)
    assert totals["env_steps_to_run"] == totals["env_steps"] - 3 * sweep.env_steps(runs[0])
    fig1 = {r.name for r in paper_totals("fig1_humanoid", tmp_path)[1]}
    assert fig1 <= {r.name for r in paper_totals("fig5_bodies", tmp_path)[1]}  # shared cells run once


def test_every_paper_grid_loads():
    for path in PAPER.glob("*.toml"):
        assert sweep.load_grid(path), path


def test_blocks_of_one_group_run_seed_by_seed(tmp_path):
    """Blocks with the same group run together, every cell's first seed before any cell's second, where the group's
    first block stands; other blocks keep file order, seeds innermost."""
    (tmp_path / "g.toml").write_text("""env_ids = ["cheetah"]
seeds = [2, 3]
[[grid]]
scripts = ["td3"]
group = "g"
[[grid]]
scripts = ["sf"]
seeds = [1]
[[grid]]
scripts = ["sf_ewc", "sf_sc"]
group = "g"
""")
    order = [(r.script, r.seed) for r in sweep.load_grid(tmp_path / "g.toml")]
    assert order == [("td3", 2), ("sf_ewc", 2), ("sf_sc", 2), ("td3", 3), ("sf_ewc", 3), ("sf_sc", 3), ("sf", 1)]
    (tmp_path / "g.toml").write_text((tmp_path / "g.toml").read_text().replace('group = "g"\n', "", 1))
    order = [(r.script, r.seed) for r in sweep.load_grid(tmp_path / "g.toml")]
    assert order[:2] == [("td3", 2), ("td3", 3)] and order[2] == ("sf", 1)


def reproduction_cell(run):
    """(script, severity, K, chain) of a grid run, from its flags (the scripts' defaults: K 9, the authors' chain)."""
    if "_sc" not in run.script:
        return (run.script, run.severity, None, None)
    return (run.script, run.severity, int(sweep.flag_value(run.flags, "num-consolidation-variables", 9)),
            sweep.flag_value(run.flags, "chain", "authors"))


def test_reproduction_grid_pilot_first_then_blocks_in_priority_order():
    """docs/reproduction.md: each cell's pilot is seed 1 at 50,000 steps with the grid's flags otherwise; the blocks
    run pilot, the four never-cut cells, the rest of (a), (b), (d), then xattn, paper chain, mild; seed by seed."""
    runs = sweep.load_grid(ROOT / "experiments" / "reproduction" / "reproduction.toml")
    pilot, grid = [r for r in runs if r.seed == 1], [r for r in runs if r.seed != 1]
    assert len(runs) == 94 and len(pilot) == 16 and len({reproduction_cell(r) for r in grid}) == 16

    def without_steps(run):
        flags = list(run.flags)
        i = flags.index("--total-timesteps")
        return flags[:i] + flags[i + 2:]

    flags = {reproduction_cell(r): without_steps(r) for r in grid}
    assert all(without_steps(r) == flags[reproduction_cell(r)] for r in pilot + grid)  # the same cells, flags
    assert {sweep.env_steps(r) for r in pilot} == {50_000} and {sweep.env_steps(r) for r in grid} == {100_000}
    seeds = {}
    for r in grid:
        seeds.setdefault(reproduction_cell(r), []).append(r.seed)
    assert {c: s for c, s in seeds.items() if c[0] == "sf_sc_xattn"} == {("sf_sc_xattn", "severe", 9, "authors"):
                                                                        [2, 3, 4]}
    assert all(s == [2, 3, 4, 5, 6] for c, s in seeds.items() if c[0] != "sf_sc_xattn")
    core = {("td3", "severe", None, None), ("td3_sc", "severe", 9, "authors"), ("sf", "severe", None, None),
            ("sf_sc", "severe", 9, "authors")}
    block = [("pilot" if r.seed == 1 and i < 10 else "core" if reproduction_cell(r) in core
              else "xattn" if r.script == "sf_sc_xattn" else "paper" if "paper" in r.flag_set
              else "mild" if r.severity == "mild" else "others") for i, r in enumerate(runs)]
    assert [b for i, b in enumerate(block) if i == 0 or b != block[i - 1]] == [
        "pilot", "core", "others", "xattn", "paper", "mild"]  # each block in one stretch, in this order
    core_seeds = [r.seed for r in runs if block[runs.index(r)] == "core"]
    assert core_seeds == sorted(core_seeds)  # seed by seed: a stop part way leaves the four with the same seeds
    assert {r.seed for r in pilot[:10]} == {1} and {reproduction_cell(r) for r in pilot[:10]} == {
        reproduction_cell(r) for r, b in zip(runs, block) if b in ("core", "others")}
    probe = sweep.load_grid(ROOT / "experiments" / "reproduction" / "reproduction_probe.toml")
    assert {(r.script, r.seed) for r in probe} == {("sf", 2), ("sf", 3), ("sf_sc", 2), ("sf_sc", 3)}
    assert {sweep.env_steps(r) for r in probe} == {400_000} and all(
        without_steps(r) == flags[reproduction_cell(r)] for r in probe)


def test_length_grid_runs_the_papers_schedule_in_the_pages_order():
    """docs/reproduction_length.md: every 2M-step cell at the paper's schedule (period 250,000, a mass every 10
    episodes, replay 1M, 10 evaluation episodes every 10,000 steps) with batch = width; the diagnostic at 100,000
    steps and batch 256 (and 64 at 64); block 5 at take two's flags; the rows in the page's order, each group seed
    by seed."""
    runs = sweep.load_grid(ROOT / "experiments" / "reproduction" / "length.toml")
    take_two = {r.flag_set: r.flags for r in sweep.load_grid(ROOT / "experiments" / "reproduction" /
                                                            "reproduction.toml")}["cpu"]
    for r in runs:
        f = lambda name: sweep.flag_value(r.flags, name, None)  # noqa: E731
        assert "--save-model" in r.flags or r.flag_set.startswith("cpu"), r.name
        if r.flag_set.startswith("cpu"):  # block 5: take two's protocol and one flag more
            assert r.flags[:len(take_two)] == take_two and len(r.flags) - len(take_two) in (1, 2), r.name
            continue
        assert (f("drift-period"), f("episodes-per-change"), f("buffer-size"), f("eval-frequency"),
                f("eval-episodes")) == ("250000", "10", "1000000", "10000", "10"), r.name
        if r.flag_set.startswith("diag"):
            batch = f("hidden-dim") if r.flag_set.endswith("_b64") else "256"  # width alone, and batch = width
            assert (sweep.env_steps(r), f("batch-size"), r.script) == (100_000, batch, "td3"), r.name
        else:
            assert sweep.env_steps(r) == 2_000_000 and f("batch-size") == f("hidden-dim"), r.name
    rows = [(r.script, r.flag_set, r.seed) for r in runs]
    blocks = []
    for script, flag_set, seed in rows:
        width = flag_set.split("_")[0]
        block = ("b5" if flag_set.startswith("cpu") else "b4" if flag_set.startswith("diag")
                 else "b6" if script not in ("td3", "td3_sc", "sf", "sf_sc") or flag_set != width
                 else f"{'b3' if script.startswith('sf') else 'b12'}_{width}" + ("_s2" if width == "w256" and
                                                                                seed == 2 else ""))
        if not blocks or blocks[-1][0] != block:
            blocks.append((block, []))
        blocks[-1][1].append(seed)
    assert [b for b, _ in blocks] == ["b12_w64", "b12_w128", "b12_w256_s2", "b3_w64", "b4", "b5", "b12_w256",
                                      "b3_w128", "b6"]  # each in one stretch, in the page's order
    assert [sorted(set(seeds)) for _, seeds in blocks] == [[2, 3, 4, 5, 6], [2, 3, 4], [2], [2, 3, 4, 5, 6], [2],
                                                           [2, 3, 4, 5, 6], [3, 4], [2, 3], [2, 3, 4]]
    assert all(seeds == sorted(seeds) for _, seeds in blocks)  # seed by seed
    assert len(runs) == 71


@pytest.mark.slow
def test_weight_moves_regenerates_the_initial_networks_and_the_chains_reach(tmp_path):
    """A run with no update moved no weight (the regenerated init is the run's own, to the bit); a run with updates
    moved every Linear layer, and its reach is n x lr, through the chain the steady push's share of it; a chain run's
    distances are its last logged ones over its critic's norm."""
    sys.path.insert(0, str(ROOT / "experiments" / "reproduction"))
    import weight_moves
    base = ["--env-id", "cheetah", "--seed", "3", "--hidden-dim", "16", "--batch-size", "16", "--learning-starts",
            "1000", "--eval-episodes", "1", "--save-model", "--no-progress"]
    for script, name, steps in (("td3", "still", "1001"), ("td3", "moved", "1200"), ("sf_sc", "sf", "1001"),
                                ("td3_sc", "chain", "1200")):
        done = subprocess.run([sys.executable, f"algorithms/{script}.py", *base, "--total-timesteps", steps,
                               "--runs-dir", str(tmp_path / name)], cwd=ROOT, capture_output=True, text=True,
                              env=user_env(), timeout=300)
        assert done.returncode == 0, done.stderr
    assert weight_moves.main([str(tmp_path), "--out", str(tmp_path / "moves.json")]) == 0
    runs = {(r["script"], r["total_timesteps"]): r for r in json.loads((tmp_path / "moves.json").read_text())}
    still, moved, sf = runs[("td3", 1001)], runs[("td3", 1200)], runs[("sf_sc", 1001)]
    chain = runs[("td3_sc", 1200)]
    assert {row["network"] for row in sf["layers"]} == {"actor", "sf"}  # its task vector w is not a layer
    assert still["chain"] is None and sf["chain"]["relative"] is None  # no chain; a chain with no update logged
    (run,) = [r for r in plot.load_runs(tmp_path / "chain")]
    qf = torch.load(run["dir"] / f"{run['args']['exp_name']}.pt", weights_only=True)["qf"]
    norm = float(torch.cat([t.reshape(-1).double() for t in qf.values()]).norm())
    logged = plot.scalar_series(run, "consolidation/u")
    assert chain["chain"]["u1_norm"] == pytest.approx(norm) and chain["chain"]["step"] == 1200
    assert chain["chain"]["relative"] == pytest.approx([logged[f"u{k}_distance"][-1][1] / norm for k in range(2, 10)])
    assert all(0 < v for v in chain["chain"]["relative"])
    assert (chain["chain"]["steady"], chain["chain"]["steady_decay"]) == chain_response.steady_state(
        chain_response.chain("authors", 9))
    for row in still["layers"]:  # nothing moved: the final networks are the initial ones
        assert row["rms_final"] == row["rms_initial"] > 0
    assert {row["rms_move"] for row in sf["layers"]} == {0.0}  # the chain's u_2..u_K drawn after the networks
    assert still["n_updates"] == 0 and {row["rms_move"] for row in still["layers"]} == {0.0}
    assert moved["n_updates"] == 100 and len(moved["layers"]) == 8  # actor 3 Linear layers, critic 1 + 2 x 2
    share = weight_moves.steady_push_share(9, 100)
    for row in moved["layers"]:
        assert row["rms_move"] > 0 and row["unchained_reach"] == pytest.approx(100 * 1e-4)
        assert row["chained_reach"] == pytest.approx(share * 100 * 1e-4) and 0 < share < 1
        assert row["ratio"] == pytest.approx(row["rms_move"] / row["chained_reach"])


def test_the_chains_steady_state_by_hand():
    """K = 2, authors' chain (a = lr g / c: recall 0.05 / 2, forward 0.05 / 2, leak 0.05 / 4), u_1 held at 1 before
    each step: u_1' = 1 + 0.025 (u - 1); u' = (u + 0.025 (u_1' - u)) (1 - 0.0125) = u at the fixed point, so
    u = 0.975 x 0.025 x 0.9875 / (1 - 0.975625 x 0.9875), and the decay is 1 - u_1' = 0.025 (1 - u)."""
    u = 0.975 * 0.025 * 0.9875 / (1 - 0.975625 * 0.9875)
    (profile,), decay = chain_response.steady_state(chain_response.chain("authors", 2))
    assert profile == pytest.approx(1 - u, rel=1e-12) and decay == pytest.approx(0.025 * (1 - u), rel=1e-12)
    cons = chain_response.chain("authors", 3)  # the chain driven so for long enough gets there
    held = chain_response.simulate(cons, 20_000, chain_response.hold, record=[20_000])[-1]
    profile, decay = chain_response.steady_state(cons)
    assert 1 - held[1:] == pytest.approx(profile, rel=1e-9) and 1 - held[0] == pytest.approx(decay, rel=1e-9)
    half = chain_response.settle_half_life(cons)  # and the distance to it halves in that many updates
    gap = [np.abs(1 - u[1:] - profile).max()
           for u in chain_response.simulate(cons, 2_000, chain_response.hold, record=[1_000, 2_000])]
    assert gap[1] / gap[0] == pytest.approx(0.5 ** (1_000 / half), rel=1e-3)
    profile, decay = chain_response.steady_state(chain_response.chain("authors", 9))  # what the K = 9 runs reach
    assert profile[-1] == pytest.approx(0.4992, abs=1e-4) and decay == pytest.approx(5.143e-5, rel=1e-3)
    assert all(a < b for a, b in zip(profile, profile[1:]))  # each slower variable further toward the leak's 0


def test_every_claim_names_cells_of_the_reproduction_grid():
    grid = {reproduction_cell(r) for r in sweep.load_grid(ROOT / "experiments" / "reproduction" / "reproduction.toml")}
    assert claims.CELLS <= grid and claims.SF in grid and ("sf_sc", "severe", 3, "authors") in claims.CELLS
    assert ("td3_sc", "severe", 9, "paper") in claims.CELLS and ("sf_sc", "mild", 9, "authors") in claims.CELLS


def test_claims_t_interval_and_verdicts_by_hand():
    mean, low, high = claims.t_ci([1.0, 2.0, 3.0])  # s = 1, t(0.975, 2) = 4.3027: half-width 4.3027 / sqrt(3)
    assert mean == 2.0 and np.isclose(high - mean, 2.4841, atol=1e-4) and np.isclose(mean - low, 2.4841, atol=1e-4)
    assert claims.t_ci([5.0]) == (5.0, 5.0, 5.0)
    assert claims.compare((5, 4, 6), (2, 1, 3)) == "held"
    assert claims.compare((2, 1, 3), (5, 4, 6)) == "not held"
    assert claims.compare((3, 2, 4.5), (4, 3, 5)) == "inconclusive"
    assert claims.paired_verdict((1, 0.1, 2)) == "held" and claims.paired_verdict((-1, -2, -0.1)) == "not held"
    assert claims.paired_verdict((1, -0.1, 2)) == "inconclusive"
    assert claims.combine(["held", "held"]) == "held" and claims.combine(["held", "inconclusive"]) == "inconclusive"
    assert claims.combine(["held", "not held", "inconclusive"]) == "not held"
    assert claims.combine(["held", "pending"]) == "pending" and claims.combine(["inconclusive", "pending"]) == "pending"
    assert claims.combine(["pending", "not held", "held"]) == "not held"  # a cut cell cannot rescue a failed part


def claim_run(script, severity, seed, returns, attention=None, env_id="cheetah", k=9, chain="authors"):
    args = dict(num_consolidation_variables=k, chain=chain) if "_sc" in script else {}
    return dict(dir=None, name=f"{script}_{seed}", script=script, severity=severity, flag_set="cpu", seed=seed,
                env_id=env_id, drift="periodic", args=args, attention=attention,
                summary=dict(status="ok", eval_returns=returns, auc=1e6 * sum(returns),
                             eval_steps=[5000 * (i + 1) for i in range(len(returns))]))


def test_paired_comparison_by_hand_where_the_unpaired_rule_cannot_tell():
    """Seeds 2-6 move both cells alike (the shared drift path): A - B = 2, 3, 1, 2, 2 per seed, mean 2, s_d =
    sqrt(0.5), t(0.975, 4) = 2.7764: 2 +- 0.878, held paired; the cells' own intervals overlap (inconclusive)."""
    level = {2: 10.0, 3: 40.0, 4: 25.0, 5: 55.0, 6: 70.0}
    diff = {2: 2.0, 3: 3.0, 4: 1.0, 5: 2.0, 6: 2.0}
    by_cell = {claims.TD3_SC: [claim_run("td3_sc", "severe", s, [level[s] + diff[s]]) for s in level],
               claims.TD3_EWC: [claim_run("td3_ewc", "severe", s, [level[s]]) for s in level]}
    c = claims.comparison(by_cell, claims.TD3_SC, ">", claims.TD3_EWC)
    mean, low, high = c["paired"]
    assert np.isclose(mean, 2.0) and np.isclose(high - mean, 2.7764 * np.sqrt(0.5) / np.sqrt(5), atol=1e-4)
    assert c["paired_verdict"] == "held" and c["unpaired_verdict"] == "inconclusive"
    assert c["diffs"] == diff
    for run in by_cell[claims.TD3_SC]:  # the same differences the other way: not held, paired only
        run["summary"]["eval_returns"] = [level[run["seed"]] - diff[run["seed"]]]
    c = claims.comparison(by_cell, claims.TD3_SC, ">", claims.TD3_EWC)
    assert c["paired_verdict"] == "not held" and c["unpaired_verdict"] == "inconclusive"
    by_cell[claims.TD3_SC] = by_cell[claims.TD3_SC][:3] + [claim_run("td3_sc", "severe", 9, [1e6])]  # unpaired seed
    c = claims.comparison(by_cell, claims.TD3_SC, ">", claims.TD3_EWC)
    assert sorted(c["diffs"]) == [2, 3, 4] and len(c["a_values"]) == 4  # paired: the seeds both cells ran
    by_cell[claims.TD3_SC] = by_cell[claims.TD3_SC][:1]
    c = claims.comparison(by_cell, claims.TD3_SC, ">", claims.TD3_EWC)
    assert c["paired_verdict"] == "pending" and c["unpaired_verdict"] == "pending"


def test_claims_on_hand_made_runs(tmp_path):
    runs = []
    for seed, noise in ((2, -1.0), (3, 0.0), (4, 1.0)):
        for script, base in (("td3_ewc", 50), ("td3_sc", 60), ("td3_cbp", 20), ("td3_plast", 10), ("td3", 62)):
            runs.append(claim_run(script, "severe", seed, [0.0, 2 * (base + noise)]))  # mean: base + noise
        runs.append(claim_run("td3_sc", "severe", seed, [0.0, 2 * (58 - noise)], chain="paper"))
        for k, base in ((3, 5), (6, 40), (9, 45)):  # K = 6 and 9 above K = 3, but K = 6 below SF (K = 0)
            runs.append(claim_run("sf_sc", "severe", seed, [2 * (base + 3 * noise)], k=k))
        runs.append(claim_run("sf", "severe", seed, [2 * (43 + 3 * noise)]))
        att = {f"u{k}": [[100, 0.2 if k <= 5 else 0.05 + 0.01 * noise], [200, 0.2]] for k in range(2, 10)}
        runs.append(claim_run("sf_sc_xattn", "severe", seed, [0.0, 1.0], att))
        runs.append(claim_run("td3", "severe", seed, [0.0, 0.0], env_id="walker"))  # another experiment
    runs.append(claim_run("td3", "severe", 1, [0.0, 1e6]))  # the pilot's seed: left out
    runs.append(claim_run("sf_ewc", "severe", 2, [0.0, 1.0]))  # one seed: pending
    for run in runs:  # TD3's three runs took 10, 20 and 30 minutes; the others record no wall time
        if run["script"] == "td3" and run["env_id"] == "cheetah":
            run["summary"]["wall_time_s"] = 600.0 * (run["seed"] - 1)
    exps = claims.experiments(runs, {2, 3, 4})
    assert list(exps) == [("cheetah", "periodic", None), ("walker", "periodic", None)]
    by_cell = exps[("cheetah", "periodic", None)]
    rows = {row["claim"]: row for row in claims.claims(by_cell)}
    assert {c: row["verdict"] for c, row in rows.items()} == {
        "a": "held", "b": "pending", "c": "not held", "d": "not held", "e": "held", "chain": "pending"}  # c: mild unrun
    b = rows["b"]["comparisons"][0]
    assert b["paired_verdict"] == "held" and b["paired"] == (10.0, 10.0, 10.0) and b["unpaired_verdict"] == "held"
    assert rows["b"]["comparisons"][1]["paired_verdict"] == "pending"
    d = [c["paired_verdict"] for c in rows["d"]["comparisons"]]
    assert d == ["held", "held", "not held", "held"]  # K6 > K3, K9 > K3, K6 > SF, K9 > SF
    assert [c["unpaired_verdict"] for c in rows["d"]["comparisons"]] == ["held", "held", "inconclusive",
                                                                          "inconclusive"]
    chain = rows["chain"]["comparisons"][0]  # authors 60 + noise, paper 58 - noise: 0, 2, 4 (2 +- 4.97)
    assert chain["diffs"] == {2: 0.0, 3: 2.0, 4: 4.0} and chain["paired_verdict"] == "inconclusive"
    assert rows["c"]["comparisons"][1]["paired"] == (-2.0, -2.0, -2.0)  # TD3+SC 60 against TD3 62, every seed
    assert rows["c"]["comparisons"][1]["paired_verdict"] == "not held"
    e = rows["e"]["attention"]  # per seed 4 x 0.2 - 4 x (0.125 + 0.005 noise)
    assert {s: round(v, 6) for s, v in e["seeds"].items()} == {2: 0.32, 3: 0.3, 4: 0.28}
    assert np.allclose(e["interval"], (0.3, 0.25032, 0.34968), atol=1e-4) and rows["e"]["verdict"] == "held"
    table = claims.markdown(list(rows.values()), by_cell)
    assert "| (d) | more consolidation variables (6-9) help" in table and "| **not held** | inconclusive |" in table
    assert ("| (b) | TD3+SC (severe, K = 9) > TD3+EWC (severe) | 10.0 [10.0, 10.0] (n = 3) (each seed: 2: +10.0, "
            in table)
    assert "TD3+SC (severe, K = 9, paper chain)" in table
    assert "| TD3 (severe) | 62.0 [59.5, 64.5] (n = 3) | 2: 61.0, 3: 62.0, 4: 63.0 |" in table
    assert table.count("| 20 |\n") == 1  # TD3's mean wall minutes; the cells without wall times show "-"
    assert "| TD3+SC (mild, K = 9) | not run | - |" in table and "| SF+SC (mild, K = 9) | not run |" in table
    assert "| SF+EWC (severe) | 0.5 (n = 1) | 2: 0.5 | 1.0 (n = 1) |" in table  # one seed: no interval
    assert "34 runs; 1.0 core-hours by the wall times of the 3 that record one." in table
    export = tmp_path / "runs.json"
    export.write_text(json.dumps(dict(runs=[{k: v for k, v in r.items() if k != "dir"} for r in runs])))
    assert claims.main([str(export), "--seeds", "2", "3", "4", "--out", str(tmp_path / "claims.md"),
                        "--figures", str(tmp_path / "figs")]) == 0
    text = (tmp_path / "claims.md").read_text()
    assert "### cheetah, drift periodic" in text and "### walker, drift periodic" in text and "**held**" in text
    figs = json.loads((tmp_path / "figs" / "claims.json").read_text())
    assert {p.name for p in (tmp_path / "figs").glob("*.png")} >= {
        "claims_paired_cheetah__periodic.png", "claims_curves_cheetah__periodic.png",
        "claims_attention_cheetah__periodic.png"}
    paired = figs["claims_paired_cheetah__periodic.png"]
    assert len(paired) == 4 + 2 + 3 + 4 + 2 and paired[0]["claim"] == "a" and paired[0]["verdict"] == "held"
    probe = [claim_run(s, "severe", seed, [5.0 + (s == "sf_sc")]) for s in ("sf", "sf_sc") for seed in (2, 3)]
    for run in probe:  # a longer run of the same cells and seeds: an experiment of its own, not a second seed
        run["args"]["total_timesteps"] = 400_000
    exps = claims.experiments(runs + probe, {2, 3, 4})
    assert list(exps)[:2] == [("cheetah", "periodic", None), ("cheetah", "periodic", 400_000)]
    assert len(exps[("cheetah", "periodic", None)][claims.SF]) == 3
    (d,) = [row for row in claims.claims(exps[("cheetah", "periodic", 400_000)]) if row["claim"] == "d"]
    assert d["comparisons"][3]["diffs"] == {2: 1.0, 3: 1.0}  # K = 9 > SF at 400,000 steps: the probe's own pairs
    export.write_text(json.dumps(dict(runs=[claim_run("dqn", "severe", 2, [0.0], env_id="fourrooms")])))
    assert claims.main([str(export)]) == 2 and claims.main([str(tmp_path / "nothing")]) == 2


def length_run(script, flag_set, seed, returns, period=100, every=50):
    """A finished run of the length grid: evaluations every `every` steps, drift cycles of `period` steps."""
    return dict(dir=None, name=f"{script}__{flag_set}__s{seed}", script=script, flag_set=flag_set, seed=seed,
                severity="severe", env_id="cheetah", drift="periodic", args=dict(drift_period=period),
                summary=dict(status="ok", eval_returns=list(map(float, returns)), wall_time_s=600.0,
                             eval_steps=[every * (i + 1) for i in range(len(returns))]))


def test_holm_and_the_paired_p_value_by_hand():
    # sorted 0.01, 0.03, 0.04 times 3, 2, 1: 0.03, 0.06, 0.04 -> made non-decreasing: 0.03, 0.06, 0.06
    assert np.allclose(length.holm([0.01, 0.04, 0.03]), [0.03, 0.06, 0.06])
    assert np.allclose(length.holm([0.5, 0.001]), [0.5, 0.002]) and length.holm([0.9, 0.8]) == [1.0, 1.0]  # 1.6 capped
    # mean 2, s = 1, n = 3: t = 2 sqrt(3) = 3.4641 on 2 degrees of freedom, two-sided p = 0.07418
    assert np.isclose(length.paired_p([1.0, 2.0, 3.0]), 0.07418, atol=1e-5)
    assert length.paired_p([2.0, 2.0]) == 0.0 and length.paired_p([0.0, 0.0]) == 1.0
    assert length.holm_verdict(-3.0, 0.01) == "not held" and length.holm_verdict(3.0, 0.2) == "inconclusive"


def test_length_tables_by_hand(tmp_path):
    """Four evaluations a run, two drift cycles of two; TD3+SC = TD3 - 1 in cycle 1 and TD3 - 3 (+ the seed's
    0, 1, 2) in cycle 2; take two's TD3+SC and the K = 5 cell at take two's protocol pair over seeds 2-4."""
    runs, theirs = [], []
    for seed in (2, 3, 4):
        level = 10.0 * seed
        runs.append(length_run("td3", "w64", seed, [level] * 4))
        runs.append(length_run("td3_sc", "w64", seed, [level - 1, level - 1] + [level - 3 + seed - 2] * 2))
        runs.append(length_run("td3_sc", "cpu_k5", seed, [level + seed]))
        theirs.append(dict(length_run("td3_sc", "cpu", seed, [level]), flag_set="cpu"))
        theirs.append(dict(length_run("td3_ewc", "cpu", seed, [0.0]), flag_set="cpu"))  # not compared: left out
    runs.append(length_run("td3", "diag_w64", 2, [1.0]))
    runs[0]["provenance"] = dict(commits=["0123456789abc", "fedcba9876543+dirty"], start="2026-12-24T15:11:05Z",
                                 end="2026-12-24T15:50:06Z", resumes=1)
    by_cell = length.cells(runs, theirs, {2, 3, 4})
    assert ("td3_ewc", "cpu") not in by_cell and len(by_cell[("td3_sc", "cpu")]) == 3
    rows = {(r["a"], r["b"]): r for r in length.comparisons(by_cell)}
    b1 = rows[(("td3_sc", "w64"), ("td3", "w64"))]
    # over the run: (-1 - 1 - 3 - 3) / 4 + (seed - 2) / 2 = -2, -1.5, -1: mean -1.5, s = 0.5, n = 3
    assert b1["diffs"] == {2: -2.0, 3: -1.5, 4: -1.0} and b1["paired_verdict"] == "not held"
    assert np.isclose(b1["p"], length.paired_p([-2.0, -1.5, -1.0]))
    k5 = rows[(("td3_sc", "cpu_k5"), ("td3_sc", "cpu"))]
    assert k5["diffs"] == {2: 2.0, 3: 3.0, 4: 4.0} and k5["paired_verdict"] == "held"
    ran = [r for r in rows.values() if r["p"] is not None]
    assert len(ran) == 2 and all(r["holm"] == pytest.approx(2 * r["p"]) or r["holm"] == r["p"] for r in ran)
    assert rows[(("td3_sc", "w128"), ("td3", "w128"))]["holm_verdict"] == "pending"  # not run: not in Holm's m
    cut = rows[(("td3_sc", "w256"), ("td3", "w256"))]
    assert cut["paired_verdict"] == cut["holm_verdict"] == "cut" and cut["p"] is None
    gaps = length.gaps_by_cycle(by_cell)
    assert set(gaps) == {("td3_sc", "w64")}  # the diagnostic has no SC cell; K = 5's base (take two's TD3) is absent
    c1, c2 = gaps[("td3_sc", "w64")]["cycles"]
    assert c1["gap"] == (-1.0, -1.0, -1.0) and c2["each"] == {2: -3.0, 3: -2.0, 4: -1.0}
    assert np.isclose(c2["gap"][0], -2.0)
    assert np.isclose(c2["ratio"], 28 / 30)  # (17 + 28 + 39) / 3 over (20 + 30 + 40) / 3
    (w,) = length.against_width(by_cell, gaps)
    assert w["width"] == 64 and w["n"] == 3 and np.isclose(w["gap"][0], -1.5)
    assert np.isclose(w["last_two"][0], -1.5)  # cycles 1 and 2 are the last two here: the whole run
    table = length.markdown(by_cell, list(rows.values()), gaps, [w], None)
    assert "| 1 | TD3+SC (64 / 64) > TD3 (64 / 64) | -1.5 [" in table and "**not held**" in table
    assert "Holm's correction over the 2 comparisons that ran (of 20)." in table
    (missing,) = [line for line in table.splitlines() if line.startswith("Cells with no finished run: ")]
    assert missing == ("Cells with no finished run: SF (64 / 64); SF+SC (64 / 64); TD3 (128 / 128); TD3 (take two); "
                       "TD3+SC (--no-independent-init, take two's protocol); TD3+SC (128 / 128).")  # not cut: pending
    (cut,) = [line for line in table.splitlines() if line.startswith("Cells cut by the stop rule: ")]
    assert all(c in cut for c in ("TD3 (256 / 256)", "TD3+SC (256 / 256)", "SF (128 / 128)", "TD3 (diag_w1024)"))
    assert cut.count(";") == len(length.CUT) - 1 and "TD3 (64 / 64)" not in cut  # ran: not cut
    att = [r for r in rows.values() if r["b"] is None]  # xattn (6 e), cut: no "pending" left at the grid's end
    assert [(r["paired_verdict"], r["holm_verdict"]) for r in att] == [("cut", "cut")]
    assert length.span(by_cell) == "64" and length.span({("sf", "w128"): [], **by_cell}) == "64-128"
    assert "| TD3+SC (64 / 64) | TD3 (64 / 64) | 2 | -2.0 [" in table
    assert ("| TD3 (64 / 64) | 2 | 0123456, fedcba9+dirty | 2026-12-24T15:11:05Z | 2026-12-24T15:50:06Z | 1 | 10 |"
            in table) and table.count("T15:11:05Z") == 1  # the runs without provenance have no row
    export = tmp_path / "runs.json"
    export.write_text(json.dumps(dict(runs=[{k: v for k, v in r.items() if k != "dir"} for r in runs])))
    (tmp_path / "two.json").write_text(json.dumps(dict(runs=[{k: v for k, v in r.items() if k != "dir"}
                                                             for r in theirs])))
    assert length.main([str(export), "--take-two", str(tmp_path / "two.json"), "--seeds", "2", "3", "4", "--out",
                        str(tmp_path / "results.md"), "--figures", str(tmp_path / "figs")]) == 0
    assert {p.name for p in (tmp_path / "figs").glob("*.png")} == {
        "length_paired.png", "length_gap_by_cycle.png", "length_gap_vs_width.png", "length_curves.png"}
    assert "TD3+SC (K = 5, take two's protocol) > TD3+SC (take two)" in (tmp_path / "results.md").read_text()
    assert length.main([str(tmp_path / "nothing")]) == 2


def test_length_tables_the_diagnostic_by_hand():
    """The moves file's rows: each run's critic layers (move, ratio; final and drawn RMS), each chain run's last
    distances, and one steady-state row per chain kind and K, whatever the number of runs sharing it."""
    def layer(network, move, final):
        return dict(network=network, layer="trunk.0.weight", rms_move=move, ratio=move / 2, rms_final=final,
                    rms_initial=0.125)
    steady = dict(kind="authors", steady=[0.25, 0.5], steady_decay=1.5e-3)
    moves = [dict(name="td3_run", n_updates=1000, hidden_dim=64, batch_size=64, chain=None,
                  layers=[layer("qf", 0.4, 0.41), layer("actor", 0.3, 0.31)])]
    moves += [dict(name=f"sc_{seed}", n_updates=1000, hidden_dim=64, batch_size=64,
                   chain=dict(steady, step=2000, relative=[0.2 + seed / 100, 0.5]), layers=[layer("qf", 0.12, 0.02)])
              for seed in (2, 3)]
    table = length.markdown({}, [], {}, [], moves)
    assert "| td3_run | 1,000 | 64 / 64 | 0.400 (0.20) | 0.300 (0.15) |" in table
    assert "| td3_run | 0.410 (0.125) |" in table and "| sc_2 | 0.020 (0.125) |" in table  # the critic's only
    assert "| sc_2 | 2,000 | 0.2200, 0.5000 |" in table and "| sc_3 | 2,000 | 0.2300, 0.5000 |" in table
    (row,) = [line for line in table.splitlines() if "steady state" in line]
    assert "authors K = 3" in row and "1.50e-03" in row and row.endswith("| - | 0.2500, 0.5000 |")


def test_length_width_table_takes_the_critics_move_at_the_runs_length_averaged_over_seeds():
    """The gap-against-width row's critic move is the mean over the 2M-step runs' seeds at batch = width, not one
    seed's, nor block 4's 100,000-step run at the same width and batch."""
    def moved(seed, updates, move):
        return dict(name=f"td3_{seed}_{updates}", script="td3", n_updates=updates, hidden_dim=64, batch_size=64,
                    layers=[dict(network="qf", rms_move=move, ratio=move / 2), dict(network="actor", rms_move=9.0,
                                                                                      ratio=9.0)])
    moves = [moved(2, 997_500, 0.4), moved(3, 997_500, 0.6), moved(2, 47_500, 0.1)]
    assert length.critic_moves(moves) == {(64, 64, 997_500): (0.5, 0.25), (64, 64, 47_500): (0.1, 0.05)}
    by_cell = {("td3", "w64"): [length_run("td3", "w64", s, [10.0] * 4) for s in (2, 3)],
               ("td3_sc", "w64"): [length_run("td3_sc", "w64", s, [8.0] * 4) for s in (2, 3)]}
    (w,) = length.against_width(by_cell, length.gaps_by_cycle(by_cell), moves)
    assert w["critic_move"] == (0.5, 0.25) and w["gap"][0] == -2.0


def test_claims_read_runs_saved_before_the_chain_flag_as_the_paper_chain():
    run = claim_run("sf_sc", "severe", 2, [1.0])
    del run["args"]["chain"]
    assert claims.run_cell(run) == ("sf_sc", "severe", 9, "paper")
    assert claims.run_cell(claim_run("sf", "severe", 2, [1.0])) == claims.SF


def test_bad_input_exits_2_before_any_work(tmp_path, capsys):
    base = ["--env-ids", "cheetah", "--seeds", "1", "--runs-dir", str(tmp_path / "runs")]
    assert sweep.main(["--scripts", "td3", "not_yet", *base, "--algorithms-dir", str(ROOT / "algorithms")]) == 2
    assert "error: scripts not found" in capsys.readouterr().err and not (tmp_path / "runs").exists()
    assert sweep.main(["--scripts", "not_yet", *base, "--dry-run"]) == 0
    assert "(script missing)" in capsys.readouterr().out
    assert sweep.main(["--scripts", "td3", *base, "--drifts", "sine"]) == 2
    assert sweep.main([str(PAPER / "fig1_humanoid.toml"), "--scripts", "td3"]) == 2
    assert sweep.main(["--scripts", "td3", *base, "--workers", "0"]) == 2
    assert plot.main([str(tmp_path / "nothing")]) == 2
    assert "error:" in capsys.readouterr().err and not (tmp_path / "runs").exists()
    cell = tmp_path / "runs" / "td3__cheetah__periodic__severe__default__s1"
    cell.mkdir(parents=True)
    (cell / "sweep.json").write_text(json.dumps({"flags": ["--hidden-dim", "64"]}))  # an earlier sweep, other flags
    assert sweep.main(["--scripts", "td3", *base]) == 2 and list(cell.iterdir()) == [cell / "sweep.json"]
    assert "error: cell td3__cheetah__periodic__severe__default__s1 was run with flags" in capsys.readouterr().err


def test_a_flag_set_a_script_refuses_stops_the_sweep_before_anything_starts(tmp_path, capsys):
    """Every distinct (script, env, drift, severity, flag set) goes through the script's own parse_args first:
    a bad flag in one cell is one line naming it, exit 2, no cell folder (local or Slurm alike)."""
    base = ["--scripts", "dqn", "--env-ids", "fourrooms", "--drifts", "none", "--seeds", "1", "2",
            "--runs-dir", str(tmp_path / "runs"), "--algorithms-dir", str(ROOT / "algorithms")]
    assert sweep.main([*base, "--flags", "ok=--total-timesteps 1e4 --learning-starts 100", "bad=--obs-size 4"]) == 2
    assert capsys.readouterr().err.splitlines() == [  # one line for both seeds: checked once
        "error: dqn refuses flag set 'bad' (fourrooms, none, severe): --obs-size must be >= 8, got 4; nothing was "
        "started"]
    assert not (tmp_path / "runs").exists()
    assert sweep.main([*base, "--scripts", "td3", "--flags", "bad=--obs-size 8"]) == 2  # not a td3 flag
    assert capsys.readouterr().err.splitlines() == [
        "error: td3 refuses flag set 'bad' (fourrooms, none, severe): unrecognized options: --obs-size, 8 (see "
        "--help); nothing was started"]


def test_slurm_job_list_and_parameters(tmp_path):
    args = sweep.parse_args(["--backend", "slurm", "--partition", "gpu", "--time", "600", "--gpus", "2",
                             "--cpus-per-task", "4", "--array-parallelism", "10", "--signal-delay", "120"])
    params = sweep.slurm_parameters(args)
    assert params["slurm_partition"] == "gpu" and params["timeout_min"] == 600 and params["gpus_per_node"] == 2
    assert params["cpus_per_task"] == 4 and params["slurm_array_parallelism"] == 10
    assert params["slurm_signal_delay_s"] == 120
    runs = sweep.expand(grid())
    fake_run_folder(tmp_path / runs[0].name, 1, "ok")
    jobs = sweep.jobs(runs, tmp_path, "algos", 4)
    assert [j.run for j in jobs] == runs[1:] and jobs[0].cell_dir == tmp_path / runs[1].name and jobs[0].threads == 4
    jobs[0]._proc = object()  # a live Popen is never pickled with a requeued job
    clone = pickle.loads(pickle.dumps(jobs[0]))
    assert clone._proc is None and clone.run == jobs[0].run
    requeued = jobs[1].checkpoint()  # nothing running: the requeued submission is the same cell
    assert requeued.function.run == jobs[1].run and requeued.function.cell_dir == jobs[1].cell_dir


def test_progress_line_counts_and_eta_at_each_scripts_pace():
    a, b, c, d, e = (sweep.Run(script, "cheetah", "periodic", "severe", "cpu", (), seed)
                     for script, seed in (("td3", 1), ("td3", 2), ("sf_sc_xattn", 1), ("sf", 1), ("td3", 3)))
    p = sweep.Progress({a: 100, b: 100, c: 100, d: 100, e: 100}, skipped=2, workers=2)
    t0 = p.start
    p.launched(a, t0)
    p.launched(c, t0)
    assert p.line(running=2, now=t0 + 5).endswith("ETA -")  # no run has ended yet
    p.finished(a, ok=True, now=t0 + 10)  # td3: 0.1 s a step
    p.launched(b, t0 + 10)
    # c (no pace of its own: all runs', 0.1) 10 s less the 10 it ran, b 10, d 10, e 10: 30 s over 2 workers
    assert p.line(running=2, now=t0 + 10).endswith("elapsed 0:00:10 ETA 0:00:15")
    p.finished(c, ok=True, now=t0 + 50)  # cross-attention: 0.5 s a step; all runs: 60 s / 200 steps
    p.launched(e, t0 + 40)
    p.finished(e, ok=False, now=t0 + 50)
    # b ran 40 s of its 10: 0; d (sf: no pace, all ok runs' 0.3 s a step) 30 s; a failed run is not in the pace
    line = p.line(running=1, now=t0 + 50)
    assert "3/5 runs finished (2 ok, 1 failed), 1 running, 2 skipped" in line
    assert line.endswith("ETA 0:00:30")  # 30 s in all over 2 workers, but the one run alone takes 30 s
    assert p.pace == {"td3": [10.0, 100], "sf_sc_xattn": [50.0, 100]}


def test_sweep_eta_and_warnings_from_the_running_runs_logs(tmp_path, capsys):
    """Before any run has ended, the ETA comes from the running runs' own progress lines (their training rate; the
    random-action phase's says nothing), and a script's CPU warning reaches the terminal once, with the total."""
    a, b, c = (sweep.Run("sf_sc", "humanoid", "periodic", "severe", "paper", (), seed) for seed in (1, 2, 3))
    p = sweep.Progress({a: 1000, b: 1000, c: 1000}, skipped=0, workers=2)
    p.launched(a, p.start)
    p.launched(b, p.start)
    assert p.line(running=2, now=p.start + 5).endswith("ETA -")
    logs = {a: ["# 2026-12-24 12:00:00 new: python sf_sc.py", "warning: paper-scale networks on the CPU: roughly "
                "1:00:00 for 1000 steps; for a CPU run try --hidden-dim 256", "50/1000 (5.0%) recent SPS 100 "
                "learning starts in 0:00:01 last episodic return -", "200/1000 (20.0%) recent SPS 2 ETA 0:06:40 "
                "last episodic return 3.0"],
            b: ["# 2026-12-24 12:00:00 new: python sf_sc.py", "50/1000 (5.0%) recent SPS 100 learning starts in "
                "0:00:01 last episodic return -"]}
    warned = set()
    for run, lines in logs.items():
        (tmp_path / run.name).mkdir()
        (tmp_path / run.name / "log.txt").write_text("\n".join(lines) + "\n")
        sweep.news(run, tmp_path / run.name, p, warned)
    sweep.news(a, tmp_path / a.name, p, warned)  # read again: said once
    assert capsys.readouterr().err.splitlines() == [
        f"sweep: {a.name}: warning: paper-scale networks on the CPU: roughly 1:00:00 for 1000 steps; for a CPU run "
        f"try --hidden-dim 256 [the sweep's 3 sf_sc runs left: roughly 1:30:00 on 2 workers]"]
    assert p.live == {a: (800, 2)}  # b is still in its random-action phase
    # a: 800 steps at its own 2 SPS = 400 s; b and c at sf_sc's 0.5 s a step less b's 10 s: 490 + 500; 2 workers
    assert p.line(running=2, now=p.start + 10).endswith("ETA 0:11:35")
    p.finished(a, ok=True, now=p.start + 500)  # a finished run's pace takes over: 0.5 s a step
    assert p.live == {} and p.line(running=1, now=p.start + 500).endswith("ETA 0:08:20")
    td3 = load_script("td3")  # the lines above are a script's own
    line = td3.Progress(total=1000, learning_starts=100, step=150).line
    assert sweep.PROGRESS.match(line(200, 3.0, time.time() + 25)).groups() == ("200", "1000", "2")
    assert not sweep.PROGRESS.match(td3.Progress(total=1000, learning_starts=100).line(50, None, time.time() + 25))


def test_sweep_refuses_a_runs_dir_it_cannot_write_before_any_work(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    for runs_dir, where in (("/proc/runs", "/proc"), (str(tmp_path / "file" / "runs"), str(tmp_path / "file"))):
        assert sweep.main(["--scripts", "td3", "--env-ids", "cheetah", "--seeds", "1", "--runs-dir", runs_dir]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: --runs-dir {runs_dir}: cannot make a folder in {where} (") and (
            err.count("\n") == 1), err
    assert "(required without a TOML grid)" in " ".join(sweep_help().split())


def sweep_help():
    import contextlib
    import io

    text = io.StringIO()
    with contextlib.redirect_stdout(text), pytest.raises(SystemExit):
        sweep.parse_args(["--help"])
    return text.getvalue()


# Statistics ------------------------------------------------------------------------------------------------------
def test_bootstrap_ci_by_hand():
    # two seeds: the resampled means are 1, 1.5, 2 (prob. 1/4, 1/2, 1/4): the 2.5 / 97.5 percentiles are 1 and 2
    assert tuple(map(float, plot.ci([1.0, 2.0]))) == (1.5, 1.0, 2.0)
    # [0, 0, 3]: the mean of a resample is the number of 3s drawn, Binomial(3, 1/3): P(0) = 8/27 > 2.5 %, so the
    # low end is 0; P(3) = 1/27 > 2.5 %, so the high end is 3
    assert tuple(map(float, plot.ci([0.0, 0.0, 3.0]))) == (1.0, 0.0, 3.0)
    assert tuple(map(float, plot.ci([4.0]))) == (4.0, 4.0, 4.0)
    assert tuple(map(float, plot.ci([2.0, 2.0, 2.0]))) == (2.0, 2.0, 2.0)
    rng = np.random.default_rng(0)
    data = rng.normal(size=(5, 3))
    mean, low, high = plot.ci(data)  # column by column, as 1-D
    for j in range(3):
        assert np.allclose([mean[j], low[j], high[j]], plot.ci(data[:, j]))
    assert np.all(low < mean) and np.all(mean < high)


# plot.py on hand-made runs ---------------------------------------------------------------------------------------
def write_events(run_dir, tags):
    """TensorBoard events with {tag: [(step, value)]}, written by TensorBoard's own writer."""
    from tensorboard.compat.proto import event_pb2, summary_pb2
    from tensorboard.summary.writer.event_file_writer import EventFileWriter

    writer = EventFileWriter(str(run_dir))
    for tag, points in tags.items():
        for step, value in points:
            summary = summary_pb2.Summary(value=[summary_pb2.Summary.Value(tag=tag, simple_value=value)])
            writer.add_event(event_pb2.Event(step=step, wall_time=time.time(), summary=summary))
    writer.close()


def fake_cell(runs_dir, script, env_id, seed, returns, flag_set="default", status="ok", args=None, extra=None):
    run = sweep.Run(script, env_id, "periodic", "severe", flag_set, (), seed)
    cell = runs_dir / run.name
    cell.mkdir(parents=True)
    (cell / "sweep.json").write_text(json.dumps({**run.__dict__, "flags": []}))
    d = cell / f"{env_id}__{run.exp_name}__{seed}__1000"
    d.mkdir()
    steps = [0, 100, 200][:len(returns)]
    summary = dict(status=status, eval_steps=steps, eval_returns=returns, final_eval_return=returns[-1],
                   auc=float(np.trapezoid(returns, steps)), sps=100.0 * seed, global_step=200,
                   args=dict(env_id=env_id, drift="periodic", severity="severe", seed=seed, exp_name=run.exp_name,
                             **(args or {})), **(extra or {}))
    (d / "summary.json").write_text(json.dumps(summary))
    return d


def fake_runs(runs_dir):
    """Two seeds of six methods on two envs, one failed run and a stale folder (left out)."""
    for seed, r in ((1, [0.0, 1.0, 2.0]), (2, [0.0, 3.0, 4.0])):
        fake_cell(runs_dir, "td3", "cheetah", seed, r)
        d = fake_cell(runs_dir, "sf_sc", "cheetah", seed, [0.0, 2.0, 6.0], args={"num_consolidation_variables": 9})
        write_events(d, {"attention/u2": [(100, 0.6), (200, 0.5 + 0.1 * seed)], "attention/u3": [(100, 0.4)]})
        fake_cell(runs_dir, "sf_sc", "cheetah", seed, [0.0, 1.0, 1.0], flag_set="k3",
                  args={"num_consolidation_variables": 3})
        fake_cell(runs_dir, "sf", "cheetah", seed, [0.0, 0.0, 1.0])
        fake_cell(runs_dir, "ppo", "cheetah", seed, [0.0, 0.0, 0.0])
        fake_cell(runs_dir, "dqn_sf", "fourrooms", seed, [0.0, 1.0], args={"steps_per_task": 100},
                  extra={"steps_to_threshold_length": [50, None if seed == 1 else 30]})
    fake_cell(runs_dir, "td3", "cheetah", 3, [9.0, 9.0, 9.0], status="failed")  # left out: not finished
    (runs_dir / "td3__cheetah__periodic__severe__default__s1" / "stale" / "x__y__1__1").mkdir(parents=True)


def test_plot_writes_every_figure_with_the_right_curves_and_seeds(tmp_path, monkeypatch):
    runs_dir = tmp_path / "runs"
    fake_runs(runs_dir)
    # the saved-model count is checked on real runs (the slow sweep test); here sf has 15 parameters
    monkeypatch.setattr(plot, "param_count", lambda r: 15 if r["script"] == "sf" else None)

    runs = plot.load_runs(runs_dir)
    assert len(runs) == 13
    figures = plot.make_figures(runs, tmp_path / "out")
    exp = "cheetah__periodic__severe"
    expected = {f"{kind}_{exp}.png" for kind in ("curves", "auc", "k_sweep", "attention", "capacity", "samples")}
    expected |= {"curves_fourrooms__periodic__severe.png", "auc_fourrooms__periodic__severe.png",
                 "steps_fourrooms__periodic__severe.png", "throughput_cheetah.png", "throughput_fourrooms.png"}
    assert set(figures) == expected
    assert all((tmp_path / "out" / f).stat().st_size > 1000 for f in expected)
    curves = figures[f"curves_{exp}.png"]
    assert set(curves) == {"td3", "sf_sc", "sf_sc [k3]", "sf", "ppo"}  # the failed seed 3 is not a curve
    assert curves["td3"]["seeds"] == [1, 2] and curves["td3"]["mean"] == [0.0, 2.0, 3.0]
    assert curves["td3"]["x"] == [0.0, 100.0, 200.0]
    assert curves["td3"]["low"][1] == 1.0 and curves["td3"]["high"][1] == 3.0
    auc = figures[f"auc_{exp}.png"]
    assert auc["td3"]["values"] == [200.0, 500.0] and auc["td3"]["mean"] == 350.0
    sweep_line = figures[f"k_sweep_{exp}.png"]["paper chain (Appendix B)"]  # saved before --chain: the paper's
    assert list(sweep_line) == ["0", "3", "9"] and sweep_line["9"]["mean"] == 500.0
    att = figures[f"attention_{exp}.png"]
    assert list(att) == ["sf_sc"] and list(att["sf_sc"]) == ["u2", "u3"]
    assert att["sf_sc"]["u2"]["x"] == [100, 200] and att["sf_sc"]["u2"]["seeds"] == 2
    assert np.allclose(att["sf_sc"]["u2"]["mean"], [0.6, 0.65])
    assert figures[f"capacity_{exp}.png"] == {"sf": dict(params=15, mean=50.0, low=50.0, high=50.0,
                                                         values=[50.0, 50.0], seeds=[1, 2])}
    steps = figures["steps_fourrooms__periodic__severe.png"]["dqn_sf"]
    assert steps["mean"] == [50.0, 65.0] and steps["seeds"] == 2  # a segment never solved counts its 100 steps
    assert figures["throughput_cheetah.png"]["td3"]["values"] == [100.0, 200.0]
    assert figures[f"samples_{exp}.png"]["ppo"]["values"] == [200, 200]
    table = (tmp_path / "out" / "results.md").read_text()
    assert "| TD3 | 2 | 3.0 [2.0, 4.0] | 350.0 [200.0, 500.0] | - | 150.0 [100.0, 200.0] |" in table
    assert "| SF | 2 | 1.0 [1.0, 1.0] | 50.0 [50.0, 50.0] | 115 [80, 150] |" in table
    assert "Left out, not finished: 1 runs" in table and "## fourrooms, drift periodic, severe" in table
    assert json.loads((tmp_path / "out" / "figures.json").read_text())[f"auc_{exp}.png"]["td3"]["mean"] == 350.0


def test_figures_name_the_papers_methods_and_keep_them_apart(tmp_path):
    assert [plot.label(m) for m in ("td3_sc", "sf_sc [k3]", "dqn_sf", "mine")] == ["TD3 + SC", "SF + SC [k3]", "SF",
                                                                                "mine"]
    assert len(set(plot.colors(11))) == 11 and len(set(plot.colors(25))) == 25
    methods = ["td3", "td3_sc", "td3_ewc", "td3_plast", "td3_cbp", "sf", "sf_sc", "sf_ewc", "sf_sc_xattn", "ppo", "x"]
    groups = plot.panels(methods)  # 11 curves: panels of 5, the paper's method in each
    assert all(len(g) <= plot.PANEL and g[0] == "sf_sc" for g in groups)
    assert sorted({m for g in groups for m in g}) == sorted(methods) and len(groups) == 3
    assert plot.panels(methods[:5]) == [methods[:5]]
    assert plot.fmt_ci([2.8]) == "2.8 (1 seed)" and plot.fmt_ci([1.0, 2.0]) == "1.5 [1.0, 2.0]"
    runs_dir = tmp_path / "runs"
    for seed, never in ((1, True), (2, False), (3, True)):  # four rooms: segment 2 never solved by seeds 1 and 3
        fake_cell(runs_dir, "dqn_sf", "fourrooms", seed, [0.0, 1.0], args={"steps_per_task": 100},
                  extra={"steps_to_threshold_length": [50, None if never else 30]})
    plain = tmp_path / "plain" / "cheetah__td3__1__99"  # a run outside a sweep, failed
    plain.mkdir(parents=True)
    (plain / "summary.json").write_text(json.dumps(dict(status="failed", args={"env_id": "cheetah"})))
    runs = plot.load_runs(runs_dir) + plot.load_runs(tmp_path / "plain")
    figures = plot.make_figures(runs, tmp_path / "out")
    steps = figures["steps_fourrooms__periodic__severe.png"]["dqn_sf"]
    assert steps["unsolved"] == [0, 2] and steps["mean"] == [50.0, (100 + 30 + 100) / 3]
    table = (tmp_path / "out" / "results.md").read_text()
    assert "| SF | 3 |" in table and "cheetah__td3__1__99: failed" in table  # the run's folder, not "plain"


def test_methods_carry_a_flag_set_name_only_where_they_are_variants():
    runs = [dict(script=s, flag_set=f) for s, f in (("td3", "cpu"), ("sf_sc", "cpu"), ("sf_sc", "cpu_k3"),
                                                      ("sf", "cpu"), ("sf_sc", "paper"))]
    assert [r["method"] for r in plot.name_methods(runs)] == ["td3", "sf_sc", "sf_sc [cpu_k3]", "sf", "sf_sc"]


def plain_run(folder, script, seed, auc, stamp, **args):
    """A run folder outside a sweep (the README's quick command), as the script names it."""
    d = folder / f"cheetah__{script}__{seed}__{stamp}"
    d.mkdir(parents=True)
    (d / "summary.json").write_text(json.dumps(dict(status="ok", eval_steps=[0, 100], eval_returns=[0.0, auc / 50],
                                                    auc=auc, sps=1.0, args=dict(env_id="cheetah", drift="periodic",
                                                    severity="severe", seed=seed, exp_name=script, **args))))


def test_a_cell_is_one_flag_set_and_a_seed_counts_once(tmp_path, capsys):
    """The quick command twice (seed 1, hidden 64) and a sweep at another size (seeds 1-3, hidden 32): two cells
    named by the flags they differ in; the repeated seed once, with a warning naming its runs. Flags that are not
    the experiment's config (where the run was kept, its speed flags) split nothing."""
    runs_dir = tmp_path / "runs"
    plain_run(runs_dir, "sf_sc", 1, 100.0, 1001, hidden_dim=64, total_timesteps=4000, runs_dir="runs")
    plain_run(runs_dir, "sf_sc", 1, 300.0, 1002, hidden_dim=64, total_timesteps=4000, runs_dir="x", compile=True)
    for seed in (1, 2, 3):
        fake_cell(runs_dir, "sf_sc", "cheetah", seed, [0.0, 1.0, 2.0], flag_set="demo",
                  args=dict(hidden_dim=32, total_timesteps=2000, progress=False))
    methods = plot.experiments(plot.load_runs(runs_dir))["cheetah", "periodic", "severe"]
    assert {m: sorted(r["seed"] for r in rs) for m, rs in methods.items()} == {
        "sf_sc [--hidden-dim 32, --total-timesteps 2000]": [1, 2, 3],
        "sf_sc [--hidden-dim 64, --total-timesteps 4000]": [1]}
    assert [r["summary"]["auc"] for r in methods["sf_sc [--hidden-dim 64, --total-timesteps 4000]"]] == [100.0]
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ("warning: seed 1 of SF + SC [--hidden-dim 64, --total-timesteps 4000] (cheetah, "
                                     "drift periodic, severe) is in 2 runs (cheetah__sf_sc__1__1001, "
                                     "cheetah__sf_sc__1__1002); counted once (cheetah__sf_sc__1__1001)") in err
    figures = plot.make_figures(plot.load_runs(runs_dir), tmp_path / "out")
    assert "SF + SC [--hidden-dim 32, --total-timesteps 2000] | 3 |" in (tmp_path / "out" / "results.md").read_text()
    assert figures["curves_cheetah__periodic__severe.png"]["sf_sc [--hidden-dim 64, --total-timesteps 4000]"][
        "seeds"] == [1]


def test_claims_refuse_a_cell_whose_runs_differ_in_flags(tmp_path, capsys):
    runs_dir = tmp_path / "runs"
    for seed, hidden in ((1, 64), (2, 32)):
        plain_run(runs_dir, "td3", seed, 100.0, 1000 + seed, hidden_dim=hidden)
    assert claims.main([str(runs_dir)]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "error: TD3 (severe) on cheetah, drift periodic: its runs differ in --hidden-dim (cheetah__td3__1__1001, "
        "cheetah__td3__2__1002); a cell is one flag set (plot.py draws them apart)"]


def test_a_k_sweep_figure_only_for_two_or_more_k_of_one_script(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    monkeypatch.setattr(plot, "save", lambda fig, path: plt.close(fig))  # the figures' data, not their PNGs
    runs_dir = tmp_path / "runs"
    for seed in (1, 2):  # a Fig. 5 grid: SF and SF + SC at the default K, no K sweep
        fake_cell(runs_dir, "sf", "cheetah", seed, [0.0, 1.0])
        fake_cell(runs_dir, "sf_sc", "cheetah", seed, [0.0, 2.0], args={"num_consolidation_variables": 9,
                                                                         "chain": "authors"})
    assert not any(f.startswith("k_sweep") for f in plot.make_figures(plot.load_runs(runs_dir), tmp_path / "a"))
    for seed in (1, 2):
        fake_cell(runs_dir, "sf_sc", "cheetah", seed, [0.0, 3.0], flag_set="k3",
                  args={"num_consolidation_variables": 3, "chain": "authors"})
    figure = plot.make_figures(plot.load_runs(runs_dir), tmp_path / "b")["k_sweep_cheetah__periodic__severe.png"]
    assert list(figure) == ["authors' chain (default)"] and list(figure["authors' chain (default)"]) == ["0", "3", "9"]


def test_figures_are_readable(tmp_path, monkeypatch):
    """Every figure kind: no text under plot.FONT pt, every text inside the figure (no cut x label), seed dots beside
    the error bars' caps, the four-rooms legend off the bars."""
    import matplotlib.collections
    import matplotlib.patches
    import matplotlib.text

    runs_dir = tmp_path / "runs"
    fake_runs(runs_dir)
    for seed in (1, 2):
        for script in ("dqn", "dqn_sc", "dqn_sf_sc"):
            fake_cell(runs_dir, script, "fourrooms", seed, [0.0, 1.0], args={"steps_per_task": 100},
                      extra={"steps_to_threshold_length": [40 + 10 * seed, None if script == "dqn" else 60]})
    monkeypatch.setattr(plot, "param_count", lambda r: 15 if r["script"] == "sf" else None)
    import matplotlib.pyplot as plt

    checked = []

    def check(fig, path):
        fig.tight_layout()
        fig.canvas.draw()
        box = fig.bbox
        texts = [t for t in fig.findobj(matplotlib.text.Text) if t.get_visible() and t.get_text().strip()]
        assert all(t.get_fontsize() >= plot.FONT for t in texts), [(path.name, t.get_text()) for t in texts
                                                                   if t.get_fontsize() < plot.FONT]
        for ax in fig.axes:  # the drawn texts (tick labels in view) inside the figure
            views = ((ax.xaxis, sorted(ax.get_xlim())), (ax.yaxis, sorted(ax.get_ylim())))
            ticks = [t.label1 for axis, (lo, hi) in views for t in axis.get_major_ticks() if lo <= t.get_loc() <= hi]
            for text in [ax.xaxis.label, ax.yaxis.label, ax.title, *ax.texts, *ticks,
                         *(ax.get_legend().get_texts() if ax.get_legend() else [])]:
                extent = text.get_window_extent()
                assert box.x0 - 1 <= extent.x0 and extent.x1 <= box.x1 + 1 and box.y0 - 1 <= extent.y0 and (
                    extent.y1 <= box.y1 + 1), (path.name, text.get_text())
            bars = [p for p in ax.patches if isinstance(p, matplotlib.patches.Rectangle) and p.get_height() > 0]
            dots = [c for c in ax.collections if isinstance(c, matplotlib.collections.PathCollection)]
            for dot in dots:  # the 2-seed interval's caps sit at the seeds' values: the dots go beside them
                assert all(abs(x - round(x)) >= 0.1 for x, _ in dot.get_offsets()), path.name
            if ax.get_legend() and path.name.startswith("steps"):
                legend = ax.get_legend().get_window_extent()
                assert not any(legend.overlaps(bar.get_window_extent()) for bar in bars)
        checked.append(path.name.split("_")[0])
        plt.close(fig)  # checked as drawn; the PNG itself is not needed here

    monkeypatch.setattr(plot, "save", check)
    plot.make_figures(plot.load_runs(runs_dir), tmp_path / "out")
    assert set(checked) == {"curves", "auc", "steps", "k", "attention", "capacity", "samples", "throughput"}


def test_the_launch_commit_is_dirty_only_where_a_run_executes_changed_files(tmp_path, monkeypatch):
    def git(*args):
        return subprocess.run(["git", "-C", str(tmp_path), *args], capture_output=True, text=True,
                              check=True).stdout.strip()
    git("init", "-q")
    (tmp_path / "algorithms").mkdir()
    for name in ("algorithms/td3.py", "envs.py", "README.md"):
        (tmp_path / name).write_text("x = 1\n")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "init")
    monkeypatch.setattr(sweep, "ROOT", tmp_path)
    head = git("rev-parse", "HEAD")
    assert sweep.commit() == head
    (tmp_path / "README.md").write_text("changed\n")  # not a file a run executes
    (tmp_path / "new.py").write_text("untracked\n")
    assert sweep.commit() == head
    (tmp_path / "envs.py").write_text("x = 2\n")
    assert sweep.commit() == head + "+dirty"
    monkeypatch.setattr(sweep, "ROOT", tmp_path / "algorithms" / "nowhere")  # no repository: no commit
    assert sweep.commit() is None


def test_a_runs_provenance_counts_the_launches_since_its_own_fresh_one(tmp_path):
    lines = [dict(time="2026-01-01T00:00:00Z", what="new", commit="a"),  # the run folder now in stale/
             dict(time="2026-01-01T01:00:00Z", what="resume", commit="a"),
             dict(time="2026-01-02T00:00:00Z", what="rerun", commit="b"),  # this run's folder
             dict(time="2026-01-02T01:00:00Z", what="resume", commit="b+dirty"),
             dict(time="2026-01-02T02:00:00Z", what="resume", commit="b")]
    (tmp_path / "launches.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    (tmp_path / "summary.json").write_text("{}")
    os.utime(tmp_path / "summary.json", (1767322800, 1767322800))  # 2026-01-02T03:00:00Z
    assert plot.provenance(tmp_path / "launches.jsonl", tmp_path / "summary.json") == dict(
        commits=["b", "b+dirty"], start="2026-01-02T00:00:00Z", end="2026-01-02T03:00:00Z", resumes=2)
    assert plot.provenance(tmp_path / "none.jsonl", tmp_path / "summary.json") is None  # launched by hand


def test_an_export_holds_no_paths_and_gives_the_same_figures_as_the_run_folders(tmp_path, monkeypatch):
    runs_dir = tmp_path / "runs"
    fake_runs(runs_dir)
    for summary in runs_dir.glob("*/*/summary.json"):  # as the scripts write them: this machine's paths
        data = json.loads(summary.read_text())
        data["args"].update(runs_dir=str(summary.parent.parent), resume=str(summary.parent))
        summary.write_text(json.dumps(data))
    monkeypatch.setattr(plot, "param_count", lambda r: None)  # saved models do not travel in an export
    assert plot.main([str(runs_dir), "--export", str(tmp_path / "new" / "runs.json")]) == 0  # its folder made
    (tmp_path / "new" / "runs.json").rename(tmp_path / "runs.json")
    text = (tmp_path / "runs.json").read_text()
    assert str(tmp_path) not in text and len(json.loads(text)["runs"]) == 12  # the failed run left out
    from_folders = plot.make_figures(plot.load_runs(runs_dir), tmp_path / "a")
    from_export = plot.make_figures(plot.load_runs(tmp_path / "runs.json"), tmp_path / "b")
    assert json.dumps(from_export) == json.dumps(from_folders)
    assert "attention_cheetah__periodic__severe.png" in from_export
    assert plot.main([str(tmp_path / "runs.json"), "--out", str(tmp_path / "c"), "--seeds", "2"]) == 0
    auc = json.loads((tmp_path / "c" / "figures.json").read_text())["auc_cheetah__periodic__severe.png"]
    assert auc["td3"]["seeds"] == [2] and from_folders["auc_cheetah__periodic__severe.png"]["td3"]["seeds"] == [1, 2]
    (tmp_path / "bad.json").write_text("[1, 2]")
    assert plot.main([str(tmp_path / "bad.json")]) == 2


def test_an_export_merged_keeps_the_runs_whose_folders_are_gone_and_takes_the_rest_from_the_folders(tmp_path):
    """A runs folder lost with its machine: --merge keeps what the export holds of it, and a run in both the export
    and the folder is the folder's (its newer numbers); without --merge the export is the folder's alone."""
    runs_dir = tmp_path / "runs"
    fake_runs(runs_dir)
    out = tmp_path / "runs.json"
    assert plot.main([str(runs_dir), "--export", str(out), "--merge"]) == 2 and not out.exists()  # nothing to merge
    assert plot.main([str(runs_dir), "--export", str(out)]) == 0
    records = json.loads(out.read_text())["runs"]
    gone = dict(records[0], name="td3__cheetah__periodic__severe__default__s9", seed=9)
    stale = dict(records[1], summary={"status": "ok", "stale": True})
    out.write_text(json.dumps(dict(runs=[gone, stale])))
    assert plot.main([str(runs_dir), "--export", str(out), "--merge"]) == 0
    merged = json.loads(out.read_text())["runs"]
    assert [r["name"] for r in merged] == sorted(r["name"] for r in [*records, gone])
    assert [r for r in merged if r["name"] == gone["name"]] == [gone]
    assert [r for r in merged if r["name"] == stale["name"]] == [records[1]]  # the folder's, not the stale record
    assert plot.kept_records([{"name": "a"}], [{"name": "a", "x": 1}, {"name": "b"}]) == [{"name": "b"}]
    out.write_text("[1, 2]")
    assert plot.main([str(runs_dir), "--export", str(out), "--merge"]) == 2 and out.read_text() == "[1, 2]"


def test_the_rest_of_the_length_grid_is_the_grid_less_its_exported_and_cut_runs_in_the_same_order():
    """length_rest.toml (since the runs folder was lost) runs the cells of length.toml less its cut cells (width 256
    at 2M steps) and less some exported runs, with the same flags, in the same order: no cell added or moved, and
    none dropped that the export lacks."""
    grid = ROOT / "experiments" / "reproduction"
    done = {r["name"] for r in json.loads((ROOT / "docs" / "reproduction_length" / "runs.json").read_text())["runs"]}
    full, rest = sweep.load_grid(grid / "length.toml"), sweep.load_grid(grid / "length_rest.toml")
    kept = [r for r in full if (r.script, r.flag_set) not in length.CUT_SITTING]  # the budget's cut stay in rest
    assert len(done) >= 16 and done <= {r.name for r in kept} and len(kept) == len(full) - 6
    names = {r.name for r in rest}
    assert rest == [r for r in kept if r.name in names]
    assert {r.name for r in kept} - names <= done
    assert not names & done  # an exported run is not run again: its folder may be gone


# Subprocess sweeps -----------------------------------------------------------------------------------------------
FAKE = FAKE_SCRIPT_ARGS + '''a = p.parse_args()
with open(os.environ["FAKE_LOG"], "a") as f:
    f.write(json.dumps([Path(__file__).stem] + sys.argv[1:]) + "\\n")
if a.resume:
    d = Path(a.resume)
    args = json.loads((d / "checkpoint.pt").read_text())
else:
    args = vars(a)
    d = Path(a.runs_dir) / f"{a.env_id}__{a.exp_name}__{a.seed}__{int(time.time())}"
    d.mkdir(parents=True)
(d / "checkpoint.pt").write_text(json.dumps(args))
stop = []
signal.signal(signal.SIGINT, lambda *_: stop.append(1))
if not a.resume and os.environ.get("FAKE_DIE") == f"{Path(__file__).stem}:{a.seed}":
    os.kill(os.getpid(), signal.SIGKILL)  # killed outright, as by a pre-emption, after a checkpoint
for _ in range(int(os.environ.get("FAKE_SLEEP", "0"))):
    time.sleep(0.1)
    if stop:
        (d / "summary.json").write_text(json.dumps(dict(status="interrupted", args=args)))
        sys.exit(130)
(d / "summary.json").write_text(json.dumps(dict(status="ok", args=args, eval_steps=[0, 100],
                                                eval_returns=[0.0, float(args["seed"])], auc=1.0, sps=1.0)))
(d / "checkpoint.pt").unlink()
'''


@pytest.fixture
def fake(tmp_path):
    algos = tmp_path / "algos"
    algos.mkdir()
    for name in ("fake_a", "fake_b"):
        (algos / f"{name}.py").write_text(FAKE)
    env = {**user_env(), "FAKE_LOG": str(tmp_path / "calls.jsonl")}
    return algos, env, tmp_path / "calls.jsonl"


def sweep_cmd(algos, runs_dir, *extra):
    return [sys.executable, "experiments/sweep.py", "--scripts", "fake_a", "fake_b", "--env-ids", "cheetah",
            "--seeds", "1", "2", "--flags", "tiny=--total-timesteps 100", "--runs-dir", str(runs_dir),
            "--algorithms-dir", str(algos), *extra]


def calls(log):
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["local", "submitit-local"])
def test_sweep_reruns_only_the_killed_run_and_resumes_it(fake, tmp_path, backend):
    algos, env, log = fake
    runs_dir = tmp_path / "runs"
    env["FAKE_DIE"] = "fake_b:2"
    extra = ["--backend", backend, "--workers", "2"]
    first = subprocess.run(sweep_cmd(algos, runs_dir, *extra), cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=120)
    assert first.returncode == 1, first.stderr  # one run failed
    assert sorted((c[0], c[c.index("--seed") + 1]) for c in calls(log)) == [
        ("fake_a", "1"), ("fake_a", "2"), ("fake_b", "1"), ("fake_b", "2")]
    killed = runs_dir / "fake_b__cheetah__periodic__severe__tiny__s2"
    assert sweep.state(killed)[0] == "resume"
    log.unlink()
    del env["FAKE_DIE"]
    second = subprocess.run(sweep_cmd(algos, runs_dir, *extra), cwd=ROOT, env=env, capture_output=True, text=True,
                            timeout=120)
    assert second.returncode == 0, second.stderr
    (call,) = calls(log)  # only the killed run, from its checkpoint
    assert call[0] == "fake_b" and call[1:] == ["--resume", str(sweep.state(killed)[1])]
    assert all(sweep.state(runs_dir / r.name)[0] == "done" for r in sweep.expand(dict(
        scripts=["fake_a", "fake_b"], env_ids=["cheetah"], seeds=[1, 2], flag_sets={"tiny": ()})))
    third = subprocess.run(sweep_cmd(algos, runs_dir, *extra, "--dry-run"), cwd=ROOT, env=env, capture_output=True,
                           text=True, timeout=60)
    assert "to run: 0 runs" in third.stdout and third.stdout.count("done ") == 4
    assert plot.main([str(runs_dir), "--export", str(tmp_path / "runs.json")]) == 0  # each run's provenance
    records = {r["name"]: r["provenance"] for r in json.loads((tmp_path / "runs.json").read_text())["runs"]}
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    assert {name: p["resumes"] for name, p in records.items()} == {
        name: int(name == killed.name) for name in records} and len(records) == 4
    for p in records.values():
        assert len(p["commits"]) == 1 and p["commits"][0].split("+")[0] == head and p["start"] <= p["end"]


SBATCH = """#!/bin/sh
cp "$(eval echo \\${$#})" "$SBATCH_COPY"
echo "Submitted batch job 4242"
"""


@pytest.mark.slow
def test_slurm_backend_submits_one_array_job_with_the_flags(tmp_path, monkeypatch):
    bin_dir = tmp_path / "bin"  # a fake Slurm: srun exists, sbatch keeps the script it was given
    bin_dir.mkdir()
    (bin_dir / "srun").write_text("#!/bin/sh\n")
    (bin_dir / "squeue").write_text("#!/bin/sh\n")  # an empty queue: no cell is queued already
    (bin_dir / "sbatch").write_text(SBATCH)
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}:{os.environ['PATH']}")
    monkeypatch.setenv("SBATCH_COPY", str(tmp_path / "job.sh"))
    runs = sweep.expand(grid())
    fake_run_folder(tmp_path / "runs" / runs[0].name, 1, "ok")  # done: not submitted
    args = sweep.parse_args(["--backend", "slurm", "--partition", "gpu", "--time", "600", "--gpus", "2",
                             "--cpus-per-task", "4", "--array-parallelism", "3", "--signal-delay", "120"])
    assert sweep.run_submitit(runs, tmp_path / "runs", "algos", args, "slurm") == 0
    script = (tmp_path / "job.sh").read_text()
    for line in ("#SBATCH --partition=gpu", "#SBATCH --time=600", "#SBATCH --gpus-per-node=2",
                 "#SBATCH --cpus-per-task=4", f"#SBATCH --array=0-{len(runs) - 2}%3", "#SBATCH --signal=USR2@120",
                 "#SBATCH --job-name=fast-slow-sf"):
        assert line in script, line
    assert len(list((tmp_path / "runs" / "submitit").rglob("*_submitted.pkl"))) == len(runs) - 1


def ignore_sigint():
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # what `sweep.py ... &` from a script (or nohup) starts with


@pytest.mark.slow
@pytest.mark.parametrize("how", ["ctrl-c", "sigterm", "sigint-while-ignored"])
def test_ctrl_c_stops_the_sweep_and_its_runs_with_checkpoints_and_a_rerun_resumes_them(fake, tmp_path, how):
    algos, env, log = fake
    runs_dir = tmp_path / "runs"
    proc = subprocess.Popen(sweep_cmd(algos, runs_dir, "--workers", "2"), cwd=ROOT, env={**env, "FAKE_SLEEP": "300"},
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=ignore_sigint if how == "sigint-while-ignored" else None)
    while len(list(runs_dir.glob("*/*/checkpoint.pt"))) < 2:
        time.sleep(0.05)
    if how == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C: the sweep's whole process group
    else:
        proc.send_signal(signal.SIGTERM if how == "sigterm" else signal.SIGINT)  # the sweep's process alone
    assert proc.wait(30) == 130
    assert "interrupted; run the same command again to resume" in proc.stderr.read()
    cells = sweep.expand(dict(scripts=["fake_a", "fake_b"], env_ids=["cheetah"], seeds=[1, 2],
                              flag_sets={"tiny": ()}))
    states = sorted(sweep.state(runs_dir / r.name)[0] for r in cells)
    assert states == ["new", "new", "resume", "resume"]  # two ran and checkpointed; two never started
    started = [sweep.state(runs_dir / r.name)[1] for r in cells if sweep.state(runs_dir / r.name)[0] == "resume"]
    assert [sweep.read_summary(d)["status"] for d in started] == ["interrupted"] * 2  # stopped by their Ctrl-C
    log.unlink()
    again = subprocess.run(sweep_cmd(algos, runs_dir, "--workers", "2"), cwd=ROOT, env=env, capture_output=True,
                           text=True, timeout=60)
    assert again.returncode == 0, again.stderr
    assert sorted(c[1] for c in calls(log)) == ["--resume", "--resume", "--seed", "--seed"]


@pytest.mark.slow
def test_dry_run_counts_a_killed_runs_steps_from_its_real_checkpoint(tmp_path):
    """A checkpoint pickles envs.py's objects (the drift process): sweep.py, run as a script, must import them."""
    import envs

    runs_dir = tmp_path / "runs"
    cmd = [sys.executable, "experiments/sweep.py", "--scripts", "td3", "--env-ids", "cheetah", "--seeds", "1",
           "--flags", "k=--total-timesteps 40000", "--runs-dir", str(runs_dir), "--dry-run"]
    run = sweep.expand(dict(scripts=["td3"], env_ids=["cheetah"], seeds=[1], flag_sets={"k": ()}))[0]
    d = fake_run_folder(runs_dir / run.name, 100)  # killed: no summary
    torch.save({"loop": {"global_step": 15_000}, "drift": envs.make_drift("periodic", 0.5, 1.5, 0, period=10)},
               d / "checkpoint.pt")
    out = subprocess.run(cmd, cwd=ROOT, env=user_env(), capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "to run: 1 runs (0 new, 1 to resume, 0 to rerun), 25,000 env steps" in out.stdout, out.stdout


@pytest.mark.slow
def test_real_tiny_sweep_of_td3_and_its_figures(tmp_path):
    from test_continuous import TINY

    tiny = [("1000" if f == "2000" else f) for f in TINY]  # 1000 steps: learning starts at 500
    flags = " ".join(f for f in tiny if f not in ("--env-id", "cheetah", "--seed", "3"))
    runs_dir = tmp_path / "runs"
    proc = subprocess.run([sys.executable, "experiments/sweep.py", "--scripts", "td3", "--env-ids", "cheetah",
                           "--seeds", "1", "2", "--flags", f"tiny={flags} --save-model", "--runs-dir", str(runs_dir),
                           "--workers", "2"], cwd=ROOT, env=user_env(), capture_output=True, text=True, timeout=200)
    assert proc.returncode == 0, proc.stderr
    assert "sweep: 2/2 runs finished (2 ok, 0 failed), 0 running" in proc.stderr
    for seed in (1, 2):
        cell = runs_dir / f"td3__cheetah__periodic__severe__tiny__s{seed}"
        state, run_dir = sweep.state(cell)
        assert state == "done" and run_dir.name.startswith(f"cheetah__td3__periodic__severe__tiny__{seed}__")
    out = tmp_path / "fig"
    assert plot.main([str(runs_dir), "--out", str(out)]) == 0  # in this process: no second start-up
    figures = json.loads((out / "figures.json").read_text())
    assert figures["curves_cheetah__periodic__severe.png"]["td3"]["seeds"] == [1, 2]
    assert "| TD3 | 2 |" in (out / "results.md").read_text()
    assert (out / "curves_cheetah__periodic__severe.png").exists()
    # the saved live parameters (actor and critic) at hidden 32 on cheetah (17 observations, 6 actions): each trunk
    # Linear -> LayerNorm (2 x 32) -> Tanh; the critic's two heads Linear -> ReLU -> Linear(1)
    actor = (17 * 32 + 32) + 2 * 32 + (32 * 32 + 32) + (32 * 6 + 6)
    critic = (23 * 32 + 32) + 2 * 32 + 2 * ((32 * 32 + 32) + (32 + 1))
    assert figures["capacity_cheetah__periodic__severe.png"]["td3"]["params"] == actor + critic
