"""experiments/sweep.py's Slurm backend: a job's own signal handling under a real signal (no cluster needed), then
sweeps against a real Slurm (marked `slurm`; experiments/slurm/local.sh up starts a one-node one as root): a grid
to ok, reruns that skip finished and queued cells, a time-limit requeue, pre-emption with and without
preempt_send_user_signal, scancel then a rerun. The runs are a stand-in script that counts its steps, so that an
attempt's steps are recorded exactly: nothing lost means the attempts' step ranges tile the run."""
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from util import FAKE_SCRIPT_ARGS, ROOT, user_env

sys.path.insert(0, str(ROOT / "experiments"))
import sweep  # noqa: E402

LOCAL_SH = ROOT / "experiments" / "slurm" / "local.sh"

# A script with the sweep's flags: STEP_S seconds a step, an episode every 5 steps, a periodic checkpoint every 20;
# Ctrl-C: a checkpoint and an interrupted summary at the episode's end, exit 130. Each attempt appends its first
# step to FAKE_LOG when it starts and its last when it ends (an attempt with no end was killed).
STEPPER = FAKE_SCRIPT_ARGS + '''p.add_argument("--no-progress", action="store_true")
a = p.parse_args()
stop = []
signal.signal(signal.SIGINT, lambda *_: stop.append(1))
if a.resume:
    d = Path(a.resume)
    ck = json.loads((d / "checkpoint.pt").read_text())
    args, step = ck["args"], ck["step"]
else:
    args, step = vars(a), 0
    d = Path(a.runs_dir) / f"{a.env_id}__{a.exp_name}__{a.seed}__{time.time_ns()}"
    d.mkdir(parents=True)
def save(step):
    (d / "ck.tmp").write_text(json.dumps(dict(args=args, step=step)))
    (d / "ck.tmp").replace(d / "checkpoint.pt")
def record(**kw):
    with open(os.environ["FAKE_LOG"], "a") as f:
        f.write(json.dumps(dict(seed=args["seed"], job=os.environ.get("SLURM_JOB_ID"), **kw)) + "\\n")
save(step)
record(begin=step)
if os.environ.get("FAKE_FAIL") == str(args["seed"]):
    1 / 0
while step < args["total_timesteps"]:
    time.sleep(float(os.environ.get("STEP_S", "0.05")))
    step += 1
    if step % 5 == 0 and stop:
        save(step)
        (d / "summary.json").write_text(json.dumps(dict(status="interrupted", global_step=step, args=args)))
        record(end=step, status="interrupted")
        sys.exit(130)
    if step % 20 == 0:
        save(step)
(d / "summary.json").write_text(json.dumps(dict(status="ok", global_step=step, args=args, eval_steps=[0, step],
                                                eval_returns=[0.0, 1.0], auc=1.0, sps=1.0)))
(d / "checkpoint.pt").unlink()
record(end=step, status="ok")
'''


@pytest.fixture
def stepper(tmp_path):
    algos = tmp_path / "algos"
    algos.mkdir()
    (algos / "fake_a.py").write_text(STEPPER)
    log = tmp_path / "steps.jsonl"
    return algos, {**user_env(), "FAKE_LOG": str(log), "STEP_S": "0.05"}, log


def attempts(log, seed=1):
    """[(first step, last step or None, status)] of a cell's attempts in the order they began."""
    out = []
    for line in log.read_text().splitlines() if log.exists() else []:
        rec = json.loads(line)
        if rec["seed"] != seed:
            continue
        if "begin" in rec:
            out.append([rec["begin"], None, None])
        else:
            out[-1][1:] = [rec["end"], rec["status"]]
    return [tuple(a) for a in out]


def assert_nothing_lost(log, total, seed=1, min_attempts=2):
    """The attempts tile [0, total): each begins where the one before ended (at its checkpoint), none was killed,
    only the last ended ok."""
    runs = attempts(log, seed)
    assert len(runs) >= min_attempts, runs
    assert runs[0][0] == 0 and runs[-1][1:] == (total, "ok"), runs
    for before, after in zip(runs, runs[1:]):
        assert before[2] == "interrupted" and after[0] == before[1], runs


# A job's signals, without a cluster -------------------------------------------------------------------------------
SCONTROL = """#!/bin/sh
echo "$(date +%s.%N) $*" >> "$SCONTROL_LOG"
case "$1" in show) echo "JobId=$4 JobState=${FAKE_JOB_STATE:-RUNNING} Restarts=0";; esac
"""


def submitit_job(tmp_path, algos, env, signum, job_state="RUNNING", restarts=0):
    """Run one sweep Job as Slurm runs a submitit job (python -m submitit.core._submit, Slurm's environment, a fake
    scontrol that records its calls); send it `signum` once its run has begun. Returns (exit status, the scontrol
    calls as (time, args), the time the run ended, the cell folder, the job folder)."""
    import submitit

    run = sweep.Run("fake_a", "cheetah", "periodic", "severe", "default", ("--total-timesteps", "400"), 1)
    cell = tmp_path / "runs" / run.name
    folder = tmp_path / "job"
    folder.mkdir()
    delayed = submitit.helpers.DelayedSubmission(sweep.Job(run, cell, algos, 1, grace=60, max_requeues=100))
    delayed.set_timeout(1, 0)  # submitit's own count of time-outs used up: its requeue would refuse
    with open(folder / "41_1_submitted.pkl", "wb") as f:  # submitit's name for array task 41_1
        pickle.dump(delayed, f)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "scontrol").write_text(SCONTROL)
    (bin_dir / "scontrol").chmod(0o755)
    calls = tmp_path / "scontrol.log"
    env = {**env, "PATH": f"{bin_dir}:{env['PATH']}", "SCONTROL_LOG": str(calls), "FAKE_JOB_STATE": job_state,
           "SUBMITIT_EXECUTOR": "slurm", "SLURM_JOB_ID": "42", "SLURM_ARRAY_JOB_ID": "41", "SLURM_ARRAY_TASK_ID": "1",
           "SLURM_RESTART_COUNT": str(restarts), "SLURM_JOB_NUM_NODES": "1", "SLURM_NODEID": "0",
           "SLURM_PROCID": "0", "SLURM_LOCALID": "0", "SLURM_NTASKS": "1", "SLURM_JOB_NODELIST": "vm",
           "STEP_S": "0.02", "PYTHONPATH": str(ROOT / "experiments")}  # the pickle names module sweep
    proc = subprocess.Popen([sys.executable, "-m", "submitit.core._submit", str(folder)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log = Path(env["FAKE_LOG"])
    deadline = time.time() + 60
    while not attempts(log):
        assert proc.poll() is None and time.time() < deadline, proc.communicate()[0]
        time.sleep(0.05)
    time.sleep(0.3)
    proc.send_signal(signum)
    # ... and the run, its child, as Slurm signals every process of the job step
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    for pid in children:
        os.kill(int(pid), signum)
    out = proc.communicate(timeout=60)[0]
    ended = os.stat(log).st_mtime
    rows = [line.split(" ", 1) for line in calls.read_text().splitlines()] if calls.exists() else []
    return proc.returncode, [(float(t), args) for t, args in rows], ended, cell, folder, out


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGUSR2, signal.SIGTERM])
def test_a_signalled_job_checkpoints_its_run_and_requeues_itself_at_once(stepper, tmp_path, signum):
    """USR2 (time limit, or pre-emption with preempt_send_user_signal) and SIGTERM (pre-emption without it): the run
    writes its checkpoint at its episode end and the job requeues itself right after, with no result file, even
    with submitit's own count of time-outs used up."""
    algos, env, log = stepper
    rc, calls, ended, cell, folder, out = submitit_job(tmp_path, algos, env, signum)
    (begin, end, status), = attempts(log)
    assert status == "interrupted" and end < 400, out  # stopped at an episode end, not killed
    assert sweep.state(cell)[0] == "resume"
    requeues = [(t, args) for t, args in calls if args.startswith("requeue")]
    assert [args for _, args in requeues] == ["requeue 41_1"], out  # the array task, once
    assert requeues[0][0] - ended < 5, out  # at once, not after a grace period
    assert rc != 0 and not list(folder.glob("*_result.pkl")), out  # no result: the queue still holds the job


@pytest.mark.slow
def test_local_slurm_up_refuses_while_jobs_are_queued(tmp_path):
    """`local.sh up` restarts the daemons without their job state: with jobs in the queue it refuses (--force: go
    on), before it installs or stops anything. Stand-ins for squeue (two jobs) and id (not root: were the refusal
    gone, up would stop at its root check here rather than restart this machine's Slurm)."""
    for name, text in (("squeue", "echo 12; echo 13"), ("id", "echo 1000")):
        (tmp_path / name).write_text(f"#!/bin/sh\n{text}\n")
        (tmp_path / name).chmod(0o755)
    env = {**os.environ, "PATH": f"{tmp_path}:{os.environ['PATH']}"}

    def up(*flags):
        return subprocess.run(["bash", str(LOCAL_SH), "up", *flags], env=env, capture_output=True, text=True)

    proc = up()
    assert proc.returncode == 2 and proc.stderr.splitlines() == [
        "local.sh: 2 jobs queued or running (squeue); up would drop them: wait, scancel them, or up --force"]
    proc = up("--force", "--user-signal")  # past the guard, to the root check (the stand-in id is not root)
    assert proc.returncode == 1 and "run as root" in proc.stderr


@pytest.mark.slow
def test_a_cancelled_job_checkpoints_its_run_and_does_not_requeue(stepper, tmp_path):
    """scancel sends SIGTERM too, but the job is COMPLETING then: a checkpoint for a rerun, no requeue."""
    algos, env, log = stepper
    rc, calls, ended, cell, folder, out = submitit_job(tmp_path, algos, env, signal.SIGTERM, job_state="COMPLETING")
    assert attempts(log)[0][2] == "interrupted" and sweep.state(cell)[0] == "resume"
    assert not [args for _, args in calls if args.startswith("requeue")], out
    assert rc != 0 and list(folder.glob("*_result.pkl")), out  # a failed job: a rerun of the sweep resumes it


FAIL_SBATCH = """#!/bin/sh
echo "sbatch: error: Invalid generic resource (gres) specification" >&2
exit 1
"""


@pytest.mark.slow
def test_a_refused_sbatch_is_one_line_and_leaves_nothing(stepper, tmp_path):
    algos, env, _ = stepper
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "sbatch").write_text(FAIL_SBATCH)
    (bin_dir / "sinfo").write_text("#!/bin/sh\nexit 1\n")  # the request cannot be checked before
    (bin_dir / "squeue").write_text("#!/bin/sh\n")  # an empty queue (not this machine's squeue, if it has one)
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 1\n")  # submitit looks for it before it submits
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    runs_dir = tmp_path / "runs"
    out = subprocess.run(slurm_sweep(algos, runs_dir, "refused"), cwd=ROOT, env={**env, "PATH": f"{bin_dir}:"
                         f"{env['PATH']}"}, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert out.stderr.splitlines()[-1] == ("error: sbatch refused the jobs: sbatch: error: Invalid generic resource "
                                           "(gres) specification") and out.stderr.count("Invalid") == 1, out.stderr
    assert not runs_dir.exists()  # no submitit folder, no .pkl files


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["local", "submitit-local"])
def test_a_failed_run_is_reported_by_its_error_line(stepper, tmp_path, backend):
    algos, env, _ = stepper
    cmd = [sys.executable, "experiments/sweep.py", "--scripts", "fake_a", "--env-ids", "cheetah", "--seeds", "3",
           "--runs-dir", str(tmp_path / "runs"), "--algorithms-dir", str(algos), "--backend", backend]
    out = subprocess.run(cmd, cwd=ROOT, env={**env, "FAKE_FAIL": "3"}, capture_output=True, text=True, timeout=120)
    assert out.returncode == 1, out.stderr
    failed = [line for line in out.stderr.splitlines() if "fake_a__cheetah__periodic__severe__default__s3" in line
              and ("failed" in line or "exited" in line)]
    assert failed and "ZeroDivisionError: division by zero" in failed[-1], out.stderr


@pytest.mark.slow
def test_a_job_requeued_max_requeues_times_fails_instead(stepper, tmp_path):
    algos, env, log = stepper
    rc, calls, _, cell, folder, out = submitit_job(tmp_path, algos, env, signal.SIGUSR2, restarts=100)
    assert not [args for _, args in calls if args.startswith("requeue")] and sweep.state(cell)[0] == "resume", out
    with open(next(folder.glob("*_result.pkl")), "rb") as f:
        assert "requeued 100 times already (--max-requeues)" in pickle.load(f)[1]


# Against a real Slurm ---------------------------------------------------------------------------------------------
def slurm_missing():
    """Why the Slurm tests cannot run here, or None."""
    if shutil.which("sbatch") is None:
        return "no sbatch on PATH (as root on Debian, experiments/slurm/local.sh up starts a one-node Slurm)"
    try:
        out = subprocess.run(["sinfo", "-h", "-o", "%P %a"], capture_output=True, text=True, timeout=30)
    except subprocess.TimeoutExpired:
        return "sinfo did not answer in 30 s"
    if out.returncode != 0 or "up" not in out.stdout:
        return f"sinfo finds no Slurm partition up: {(out.stderr or out.stdout).strip()[:200]}"
    return None


def ours():
    """The pre-emption tests change the cluster's settings: only that of experiments/slurm/local.sh."""
    try:
        return "written by experiments/slurm/local.sh" in Path("/etc/slurm/slurm.conf").read_text()
    except OSError:
        return False


MISSING = slurm_missing()
slurm = pytest.mark.skipif(MISSING is not None, reason=str(MISSING))
local_cluster = pytest.mark.skipif(not ours(), reason="needs the cluster of experiments/slurm/local.sh "
                                                      "(partitions debug and high, pre-emption by partition)")


class Releaser:
    """Starts requeued jobs at once (Slurm holds a requeued job about 120 s: reason BeginTime), in a thread."""

    def __init__(self, name):
        self.name, self.stopped, self.released = name, threading.Event(), 0
        self.thread = threading.Thread(target=self.loop, daemon=True)

    def loop(self):
        seen = {}
        while not self.stopped.wait(0.3):
            out = subprocess.run(["squeue", "--me", "-h", "-r", "-n", self.name, "-o", "%i|%r"], capture_output=True,
                                 text=True).stdout
            for line in out.splitlines():
                job, _, reason = line.partition("|")
                if reason != "BeginTime":
                    seen.pop(job, None)
                elif time.time() - seen.setdefault(job, time.time()) > 2:  # the old attempt's step cleaned up first
                    subprocess.run(["scontrol", "update", f"JobId={job}", "StartTime=now"], capture_output=True)
                    seen.pop(job)
                    self.released += 1

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stopped.set()
        self.thread.join()
        subprocess.run(["scancel", "-n", self.name], capture_output=True)


def slurm_sweep(algos, runs_dir, name, *extra, seeds=("1",), total=60):
    return [sys.executable, "experiments/sweep.py", "--scripts", "fake_a", "--env-ids", "cheetah", "--seeds", *seeds,
            "--flags", f"tiny=--total-timesteps {total}", "--runs-dir", str(runs_dir), "--algorithms-dir",
            str(algos), "--backend", "slurm", "--gpus", "0", "--cpus-per-task", "1", "--mem-gb", "1",
            "--job-name", name, *extra]


def queue(name):
    out = subprocess.run(["squeue", "--me", "-h", "-r", "-n", name, "-o", "%i|%T"], capture_output=True, text=True)
    return dict(line.split("|") for line in out.stdout.splitlines())


def wait_until(predicate, timeout, what):
    deadline = time.time() + timeout
    while not predicate():
        assert time.time() < deadline, f"no {what} after {timeout} s"
        time.sleep(0.2)


@slurm
@pytest.mark.slurm
@pytest.mark.slow
def test_slurm_grid_to_ok_and_reruns_skip_queued_running_and_finished_cells(stepper, tmp_path):
    algos, env, log = stepper
    runs_dir, name = tmp_path / "runs", f"t-grid-{os.getpid()}"
    cmd = slurm_sweep(algos, runs_dir, name, seeds=("1", "2"), total=100)
    bad = [c for c in cmd if c not in ("--gpus", "0")]  # the default, 1 GPU, on this CPU node
    out = subprocess.run(bad, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0 and "--gpus 1: no node" in out.stderr
    assert not runs_dir.exists() and not queue(name)
    with Releaser(name):
        first = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert first.returncode == 0 and "submitted 2 jobs" in first.stderr, first.stderr
        again = subprocess.run([*cmd, "--wait"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert again.returncode == 0, again.stderr
        assert "0 jobs to submit, 0 runs already done, 2 queued or running already" in again.stderr, again.stderr
        assert len(queue(name)) == 2  # not submitted twice
        dry = subprocess.run([*cmd, "--dry-run"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert dry.stdout.count("(queued or running: Slurm job") == 2 and "array job of 0 tasks" in dry.stdout
        wait_until(lambda: not queue(name), 60, "end of the jobs")
        for seed in (1, 2):
            assert attempts(log, seed) == [(0, 100, "ok")]  # each cell ran once
        done = subprocess.run([*cmd, "--wait"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0 and "0 jobs to submit, 2 runs already done" in done.stderr, done.stderr
        assert not queue(name)
        failing = [*slurm_sweep(algos, runs_dir, name, seeds=("3",), total=100), "--wait"]
        out = subprocess.run(failing, cwd=ROOT, env={**env, "FAKE_FAIL": "3"}, capture_output=True, text=True,
                             timeout=60)
        assert out.returncode == 1 and "__s3) failed: RuntimeError: fake_a__cheetah__periodic__severe__tiny__s3 " \
            "exited with status 1 (ZeroDivisionError: division by zero)" in out.stderr, out.stderr


@slurm
@pytest.mark.slurm
@pytest.mark.slow
def test_slurm_time_limit_requeue_resumes_to_ok(stepper, tmp_path):
    """--time 1 with the signal 58 s before the limit: Slurm checks time limits about every 30 s, so the signal
    comes 2 to 32 s into a job slot, and a run of 35 s needs at least two slots (submitit's count of time-outs:
    test_a_signalled_job_checkpoints_its_run_and_requeues_itself_at_once)."""
    algos, env, log = stepper
    runs_dir, name = tmp_path / "runs", f"t-limit-{os.getpid()}"
    cmd = slurm_sweep(algos, runs_dir, name, "--time", "1", "--signal-delay", "58", "--wait", total=350)
    with Releaser(name):
        proc = subprocess.run(cmd, cwd=ROOT, env={**env, "STEP_S": "0.1"}, capture_output=True, text=True,
                              timeout=150)
    assert proc.returncode == 0 and "1 jobs ok, 0 failed" in proc.stderr, proc.stderr
    assert_nothing_lost(log, 350, min_attempts=2)


def preempt_when_running(name, log):
    """Once the cell's run has begun, submit a job to partition high that needs the whole node."""
    wait_until(lambda: attempts(log), 60, "start of the run")
    time.sleep(1)
    cpus = subprocess.run(["sinfo", "-h", "-N", "-p", "high", "-o", "%c"], capture_output=True, text=True).stdout
    subprocess.run(["sbatch", "-p", "high", "-c", cpus.split()[0], "--mem", "100M", "-J", name, "-o", "/dev/null",
                    "--wrap", "sleep 1"], check=True, capture_output=True)
    return time.time()


@slurm
@local_cluster
@pytest.mark.slurm
@pytest.mark.slow
@pytest.mark.parametrize("user_signal", ["off", "on"])
def test_slurm_preemption_requeues_and_resumes_with_nothing_lost(stepper, tmp_path, user_signal):
    algos, env, log = stepper
    runs_dir, name = tmp_path / "runs", f"t-preempt-{user_signal}-{os.getpid()}"
    subprocess.run([str(LOCAL_SH), "user-signal", user_signal], check=True, capture_output=True)
    try:
        with Releaser(name):
            proc = subprocess.Popen(slurm_sweep(algos, runs_dir, name, "--wait", total=200), cwd=ROOT,
                                    env={**env, "STEP_S": "0.05"}, stderr=subprocess.PIPE, text=True)
            preempted = preempt_when_running(name, log)
            wait_until(lambda: len(attempts(log)) >= 2, 60, "second attempt")
            # requeued as soon as the run's checkpoint was written, not after the partition's GraceTime (30 s)
            assert time.time() - preempted < 20
            err = proc.communicate(timeout=90)[1]
        assert proc.returncode == 0 and "1 jobs ok, 0 failed" in err, err  # --wait: a requeued job is not failed
        assert_nothing_lost(log, 200)
    finally:
        subprocess.run([str(LOCAL_SH), "user-signal", "off"], capture_output=True)


@slurm
@pytest.mark.slurm
@pytest.mark.slow
def test_slurm_scancel_running_and_pending_then_a_rerun_resumes(stepper, tmp_path):
    """--wait names both cancelled jobs failed (one was pending: no result file, no sacct needed) and exits 1; the
    rerun resumes the one that had run from its checkpoint and runs the other."""
    algos, env, log = stepper
    runs_dir, name = tmp_path / "runs", f"t-cancel-{os.getpid()}"
    cmd = slurm_sweep(algos, runs_dir, name, "--array-parallelism", "1", "--wait", seeds=("1", "2"), total=100)
    with Releaser(name):
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
        wait_until(lambda: attempts(log, 1), 60, "start of the first run")
        time.sleep(0.5)
        subprocess.run(["scancel", "-n", name], check=True)
        err = proc.communicate(timeout=60)[1]
        assert proc.returncode == 1 and "0 jobs ok, 2 failed" in err, err
        assert "failed: " in err and "rerun the sweep to resume it" in err and "sacct" not in err
        assert attempts(log, 1)[0][2] == "interrupted" and not attempts(log, 2)
        again = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=90)
    assert again.returncode == 0 and "2 jobs ok, 0 failed" in again.stderr, again.stderr
    assert_nothing_lost(log, 100, seed=1)
    assert attempts(log, 2) == [(0, 100, "ok")]


@slurm
@pytest.mark.slurm
@pytest.mark.slow
def test_slurm_real_script_tiny_cell_to_ok(tmp_path):
    """The real td3.py as a Slurm job (its imports, envs, headless rendering under slurmd), 300 steps."""
    runs_dir, name = tmp_path / "runs", f"t-real-{os.getpid()}"
    flags = ("tiny=--total-timesteps 300 --learning-starts 100 --batch-size 32 --hidden-dim 32 --buffer-size 1000 "
             "--eval-frequency 300 --eval-episodes 1 --no-progress")
    cmd = [sys.executable, "experiments/sweep.py", "--scripts", "td3", "--env-ids", "cheetah", "--seeds", "1",
           "--flags", flags, "--runs-dir", str(runs_dir), "--backend", "slurm", "--gpus", "0", "--cpus-per-task", "1",
           "--mem-gb", "2", "--job-name", name, "--wait"]
    with Releaser(name):
        out = subprocess.run(cmd, cwd=ROOT, env=user_env(), capture_output=True, text=True, timeout=180)
    assert out.returncode == 0 and "1 jobs ok, 0 failed" in out.stderr, out.stderr
    what, run_dir = sweep.state(runs_dir / "td3__cheetah__periodic__severe__tiny__s1")
    assert what == "done" and sweep.read_summary(run_dir)["global_step"] == 300
