"""Run a grid of experiments: scripts x env ids x drifts x severities x seeds x flag sets, on this machine or on a
Slurm cluster (docs/experiments.md).

    python experiments/sweep.py experiments/paper/fig5_bodies.toml --dry-run
    python experiments/sweep.py experiments/paper/fig5_bodies.toml --runs-dir runs/paper --workers 2
    python experiments/sweep.py experiments/paper/fig5_bodies.toml --runs-dir runs/paper --backend slurm \\
        --partition gpu --time 2880 --gpus 1 --cpus-per-task 8 --array-parallelism 64
    python experiments/sweep.py --scripts td3 sf_sc --env-ids cheetah --drifts none periodic --seeds 1 2 \\
        --flags "tiny=--total-timesteps 5000 --hidden-dim 64 --batch-size 64" --runs-dir runs/demo

Every run of the grid gets a deterministic cell name, `{script}__{env_id}__{drift}__{severity}__{flag set}__s{seed}`,
and its own folder `{runs_dir}/{cell}/`, which the script receives as `--runs-dir` (with `--exp-name` the cell name
minus env and seed); the script writes its usual run folder inside it. A rerun of the sweep finds each cell:
a run whose summary.json says "ok" is skipped, one with a checkpoint.pt is resumed (`--resume`), any other is
moved into `{cell}/stale/` and run again.
"""
import argparse
import difflib
import fcntl
import getpass
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FOURROOMS = "fourrooms"
DRIFTS = ("periodic", "nonperiodic", "ou", "none")
SEVERITIES = ("mild", "moderate", "severe")


@dataclass(frozen=True)
class Run:
    """One cell of the grid: a script run with one env, drift, severity, flag set and seed."""
    script: str
    env_id: str
    drift: str
    severity: str
    flag_set: str
    flags: tuple
    seed: int

    @property
    def name(self):
        return f"{self.script}__{self.env_id}__{self.drift}__{self.severity}__{self.flag_set}__s{self.seed}"

    @property
    def exp_name(self):
        return f"{self.script}__{self.drift}__{self.severity}__{self.flag_set}"


# Grid ------------------------------------------------------------------------------------------------------------
GRID_KEYS = ("scripts", "env_ids", "drifts", "severities", "seeds", "flag_sets")


def parse_flag_sets(value):
    """{name: [flags]} from a TOML table (name = "flags" or ["--flag", "value"]) or CLI items "name=flags"."""
    if isinstance(value, dict):
        return {k: tuple(shlex.split(v) if isinstance(v, str) else map(str, v)) for k, v in value.items()}
    sets = {}
    for item in value:
        name, sep, flags = item.partition("=")
        if not sep or not name or "__" in name or "/" in name:
            raise ValueError(f"a flag set is NAME=FLAGS (NAME without '__' or '/'), got {item!r}")
        sets[name] = tuple(shlex.split(flags))
    return sets


def expand(grid):
    """The runs of one grid block (a dict with GRID_KEYS), in a stable order; seeds innermost."""
    for key in ("scripts", "env_ids", "seeds"):
        if not grid.get(key):
            raise ValueError(f"the grid needs at least one of {key}")
    drifts, severities = grid.get("drifts") or ["periodic"], grid.get("severities") or ["severe"]
    for d in drifts:
        if d not in DRIFTS:
            raise ValueError(f"unknown drift {d!r}: one of {', '.join(DRIFTS)}")
    for s in severities:
        if s not in SEVERITIES:
            raise ValueError(f"unknown severity {s!r}: one of {', '.join(SEVERITIES)}")
    flag_sets = grid.get("flag_sets") or {"default": ()}
    return [Run(script.removesuffix(".py"), env_id, drift, severity, fs, tuple(flags), int(seed))
            for script in grid["scripts"] for env_id in grid["env_ids"] for drift in drifts
            for severity in severities for fs, flags in flag_sets.items() for seed in grid["seeds"]]


def load_grid(path):
    """The runs of a TOML grid: top-level keys are defaults for each [[grid]] block (or the only block). Blocks run
    in file order; blocks with the same `group` run together, seed by seed (every cell's first seed before any
    cell's second), at the place of the group's first block: a sweep stopped part way through a group leaves its
    cells with the same seeds."""
    data = tomllib.loads(Path(path).read_text())
    blocks = data.get("grid") or [{}]
    defaults = {k: v for k, v in data.items() if k in GRID_KEYS}
    chunks, groups = [], {}
    for block in blocks:
        unknown = set(block) - set(GRID_KEYS) - {"name", "group"}
        if unknown:
            raise ValueError(f"{path}: unknown grid keys {sorted(unknown)}")
        merged = {**defaults, **block}
        merged["flag_sets"] = parse_flag_sets(merged.get("flag_sets") or {"default": []})
        runs = expand(merged)
        if "group" not in block:
            chunks.append(runs)
        elif block["group"] in groups:
            groups[block["group"]] += runs
        else:
            chunks.append(groups.setdefault(block["group"], runs))
    for runs in groups.values():  # in place: the chunk in `chunks` is the same list
        runs.sort(key=lambda r: r.seed)  # stable: within a seed, the cells keep their file order
    return dedupe([run for chunk in chunks for run in chunk])


def dedupe(runs):
    """Drop repeated cells (two blocks naming the same run); one name with two different flag lists is an error."""
    seen = {}
    for run in runs:
        if run.name in seen and seen[run.name].flags != run.flags:
            raise ValueError(f"cell {run.name} has two flag lists: {seen[run.name].flags} and {run.flags}")
        seen.setdefault(run.name, run)
    return list(seen.values())


def flag_value(flags, name, default):
    """The value of `--name V` (or `--name=V`) in flags; a flag given twice counts its last value, as tyro does."""
    value = default
    for i, flag in enumerate(flags):
        if flag == f"--{name}" and i + 1 < len(flags):
            value = flags[i + 1]
        elif flag.startswith(f"--{name}="):
            value = flag.split("=", 1)[1]
    return value


def flag_values(flags, name):
    """The values after `--name` up to the next flag (tyro's tuple syntax), or None."""
    if f"--{name}" not in flags:
        return None
    i = len(flags) - 1 - list(reversed(flags)).index(f"--{name}")
    values = []
    for flag in flags[i + 1:]:
        if flag.startswith("--"):
            break
        values.append(flag)
    return values


def env_steps(run):
    """The run's env steps: --total-timesteps, else the script's paper budget (docs/experiments.md)."""
    total = flag_value(run.flags, "total-timesteps", None)
    if total is not None:
        return int(total)
    if run.env_id == FOURROOMS:  # len(tasks) x steps per task (paper: 4 x 5M)
        tasks = flag_values(run.flags, "tasks") or [1, 2, 1, 2]
        return len(tasks) * int(flag_value(run.flags, "steps-per-task", 5_000_000))
    return 3_000_000 if run.env_id == "humanoid" else 2_000_000  # the bodies' paper budgets


# Run folders -----------------------------------------------------------------------------------------------------
def run_folders(cell_dir):
    """The script's run folders in a cell folder ({env_id}__{exp_name}__{seed}__{time}), oldest first."""
    if not cell_dir.is_dir():
        return []
    return sorted((p for p in cell_dir.iterdir() if p.is_dir() and p.name.count("__") >= 3),
                  key=lambda p: (int(p.name.rsplit("__", 1)[1]) if p.name.rsplit("__", 1)[1].isdigit() else 0,
                                 p.name))


def read_summary(run_dir):
    try:
        return json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None


def state(cell_dir):
    """("done" | "resume" | "rerun" | "new", the latest run folder or None)."""
    folders = run_folders(cell_dir)
    if not folders:
        return "new", None
    latest = folders[-1]
    summary = read_summary(latest)
    if summary is not None and summary.get("status") == "ok":
        return "done", latest
    if (latest / "checkpoint.pt").exists():
        return "resume", latest
    return "rerun", latest


def shared_envs():
    """envs.py, the scripts' shared module (a checkpoint pickles its objects; its checks are the scripts')."""
    if str(ROOT) not in sys.path:  # sys.path[0] is experiments/
        sys.path.insert(1, str(ROOT))
    import envs
    return envs


def checkpoint_step(run_dir):
    """The env step a run's checkpoint was written at (its loop's global_step), None where it cannot be read. torch
    is imported only here; mmap reads the pickled dict and leaves the tensors (the replay memory) on disk."""
    shared_envs()  # the checkpoint pickles objects of envs.py
    try:
        import torch
        return int(torch.load(run_dir / "checkpoint.pt", map_location="cpu", mmap=True,
                              weights_only=False)["loop"]["global_step"])
    except Exception:  # a torn or foreign file: the step is unknown, the run is not
        return None


def steps_left(run, cell_dir):
    """The env steps a launch of this cell will run: all of them, less those of a checkpointed run to resume: the
    step its interrupted summary names, or, for a run killed without one (SIGKILL, a lost machine), its checkpoint's."""
    what, latest = state(cell_dir)
    done = 0
    if what == "resume":
        done = (read_summary(latest) or {}).get("global_step") or checkpoint_step(latest) or 0
    return max(0, env_steps(run) - int(done))


RESUME_FLAGS = ("--no-progress",)  # flags a script's --resume does not restore (its Args: progress)


def command(run, cell_dir, algorithms_dir, python=sys.executable):
    """(the command line, what it does): a fresh run, a resume from the cell's checkpoint, or a rerun."""
    what, latest = state(cell_dir)
    script = str(Path(algorithms_dir) / f"{run.script}.py")
    if what == "resume":  # the checkpoint restores every flag but these, which a resume takes from its command line
        again = [f for f in run.flags if f in RESUME_FLAGS]
        return [python, script, "--resume", str(latest), *again], what
    return [python, script, "--seed", str(run.seed), "--env-id", run.env_id, "--drift", run.drift,
            "--severity", run.severity, "--exp-name", run.exp_name, "--runs-dir", str(cell_dir), *run.flags], what


def check_flags(run, cell_dir):
    """A cell folder that an earlier sweep ran with other flags is refused (ValueError): same name, other run."""
    manifest = cell_dir / "sweep.json"
    if manifest.exists():
        old = json.loads(manifest.read_text())
        if tuple(old.get("flags", ())) != run.flags:
            raise ValueError(f"cell {run.name} was run with flags {old.get('flags')}, not {list(run.flags)}")


def prepare(run, cell_dir):
    """Before a fresh run or rerun: write the cell's sweep.json; move a dead run folder aside into stale/."""
    what, latest = state(cell_dir)
    check_flags(run, cell_dir)
    manifest = cell_dir / "sweep.json"
    cell_dir.mkdir(parents=True, exist_ok=True)
    manifest.write_text(json.dumps({**asdict(run), "flags": list(run.flags), "name": run.name}, indent=2))
    if what == "rerun":
        (cell_dir / "stale").mkdir(exist_ok=True)
        shutil.move(str(latest), str(cell_dir / "stale" / latest.name))


LAUNCHES = "launches.jsonl"  # one line a launch of the cell: {"time", "what": new | resume | rerun, "commit"}
RUN_FILES = ("algorithms", "envs.py", "consolidation.py")  # what a run executes: a change there makes it "+dirty"


def utc(seconds=None):
    """A time (default now) as the launches and the export write it: ISO 8601, UTC, to the second."""
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(seconds))


def commit():
    """The repository's HEAD, with "+dirty" where the files a run executes differ from it; None without git."""
    def git(*args):
        return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=True,
                              timeout=30).stdout.strip()
    try:
        head = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", *RUN_FILES)
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")


class CellBusy(RuntimeError):
    """Another sweep or job runs this cell now (it holds the lock on its log.txt)."""


def launch(run, cell_dir, algorithms_dir, threads=None, ignore=(signal.SIGUSR2,)):
    """Start one cell (fresh, resumed or rerun), its output appended to {cell}/log.txt; returns (Popen, log). The
    open log holds a lock for the run's life: a second sweep or job on the same cell raises CellBusy, so two runs
    never --resume one run folder at once. `ignore`: signals the run starts with ignored (see ignore_signals)."""
    cell_dir.mkdir(parents=True, exist_ok=True)
    log = open(cell_dir / "log.txt", "a")
    try:
        fcntl.flock(log, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        log.close()
        raise CellBusy(f"cell {run.name} is being run by another sweep or job (its log.txt is locked)") from None
    try:
        prepare(run, cell_dir)
    except BaseException:
        log.close()
        raise
    cmd, what = command(run, cell_dir, algorithms_dir)
    with open(cell_dir / LAUNCHES, "a") as f:  # the export's provenance of each run: its commit, start and resumes
        f.write(json.dumps(dict(time=utc(), what=what, commit=commit())) + "\n")
    env = dict(os.environ)
    if threads:
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    log.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} {what}: {shlex.join(cmd)}\n")
    log.flush()
    print(f"sweep: {what} {run.name}", file=sys.stderr, flush=True)
    # its own process group: a Ctrl-C reaches the sweep alone, which passes it on once (a second one kills a run)
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                            preexec_fn=lambda: ignore_signals(ignore), process_group=0), log


def ignore_signals(signals):
    """In the run's process before exec (the setting survives exec): Slurm signals every process of a job step, its
    own process group or not: USR2 at the time limit (--signal), SIGTERM on pre-emption (without
    preempt_send_user_signal). Either would kill the script without a checkpoint; the job stops it with SIGINT instead."""
    for sig in signals:
        signal.signal(sig, signal.SIG_IGN)


def is_error(line):
    """`SomeError: ...` (a traceback's last line) or `error: ...` (a script's bad-input line)."""
    name = line.split(":", 1)[0]
    exception = name.replace(".", "").isidentifier() and name.endswith(("Error", "Exception", "Exit", "Interrupt"))
    return ":" in line and (name == "error" or ": error:" in line or exception)


def error_line(text):
    """The line that says what went wrong in a traceback or a log: its last error line, else its last line."""
    lines = [line.strip() for line in str(text).splitlines() if line.strip()]
    return next((line for line in reversed(lines) if is_error(line)), lines[-1] if lines else "")


def log_error(cell_dir):
    """The script's error line in the tail of the cell's log.txt, or "" (it ended without a traceback)."""
    try:
        with open(cell_dir / "log.txt", "rb") as f:
            f.seek(max(0, f.seek(0, 2) - 20_000))
            tail = f.read().decode(errors="replace")
    except OSError:
        return ""
    tail = tail.rsplit("\n# ", 1)[-1]  # this attempt's output only (each starts with a '# date what: cmd' line)
    return next((line.strip() for line in reversed(tail.splitlines()) if is_error(line.strip())), "")


# Local backend ---------------------------------------------------------------------------------------------------
PROGRESS = re.compile(r"^(\d+)/(\d+) \([\d.]+%\) (?:recent )?SPS (\d+) ETA \d")  # a script's training-phase line
ROUGHLY = re.compile(r"roughly (\d+):(\d\d):(\d\d) for (\d+) steps")  # a script's CPU estimate (its warning)


def log_news(cell_dir):
    """(step, total, recent SPS) of this attempt's last progress line in the cell's log.txt (None before learning
    starts: the random-action phase's rate says nothing of training's), and its warning lines."""
    try:
        with open(cell_dir / "log.txt", "rb") as f:
            f.seek(max(0, f.seek(0, 2) - 20_000))
            tail = f.read().decode(errors="replace").rsplit("\n# ", 1)[-1]  # this attempt's output
    except OSError:
        return None, []
    lines = [line.strip() for line in tail.splitlines()]
    last = next((m for m in map(PROGRESS.match, reversed(lines)) if m), None)
    return (tuple(map(int, last.groups())) if last else None), [line for line in lines if line.startswith("warning:")]


def fmt_time(seconds):
    seconds = int(seconds)
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


class Progress:
    """Whole-sweep progress: runs done / running / failed, and an ETA. Scripts differ several-fold in speed (the
    cross-attention ones ~5x slower than td3), so each run left is timed at the pace (seconds an env step, one
    worker) of its script's finished runs, or of all finished runs while its script has none; a running run is
    credited with the time it has run so far. Before a script has a finished run, its running runs' own progress
    lines (their recent training rate, `observed`) stand in for that pace."""

    def __init__(self, left, skipped, workers=1, stream=None):
        self.left = dict(left)  # run -> env steps it will run
        self.total_runs, self.skipped, self.workers = len(self.left), skipped, workers
        self.stream = stream or sys.stderr
        self.done = self.failed = 0
        self.started = {}  # run -> when it was launched
        self.live = {}  # run -> (env steps it has left, its recent SPS) from its progress line
        self.pace = {}  # script -> [seconds, env steps] of its runs that ended ok
        self.start = time.time()

    def launched(self, run, now=None):
        self.started[run] = now or time.time()

    def finished(self, run, ok, now=None):
        """A run ended: its time and steps set its script's pace if it ended ok; either way they are no longer left."""
        steps, seconds = self.left.pop(run), (now or time.time()) - self.started.pop(run)
        self.live.pop(run, None)
        if ok:
            self.done += 1
            pace = self.pace.setdefault(run.script, [0.0, 0])
            pace[0], pace[1] = pace[0] + seconds, pace[1] + steps
        else:
            self.failed += 1

    def observed(self, run, step, total, sps):
        """A running run's progress line: at `step` of `total`, `sps` env steps a second lately (training)."""
        if run in self.left and sps > 0:
            self.live[run] = (max(0, total - step), sps)

    def eta(self, now):
        """Seconds left: the runs' time left spread over the workers, and at least the longest run's; None before a
        first run has ended ok or shown its training rate."""
        all_steps = sum(steps for _, steps in self.pace.values())
        live = defaultdict(list)  # script -> seconds an env step of its running runs
        for run, (_, sps) in self.live.items():
            live[run.script].append(1 / sps)
        if not all_steps and not live:
            return None
        overall = (sum(sec for sec, _ in self.pace.values()) / all_steps if all_steps else
                   sum(map(sum, live.values())) / sum(map(len, live.values())))
        per_step = {script: sum(v) / len(v) for script, v in live.items()}
        per_step.update({script: sec / steps for script, (sec, steps) in self.pace.items() if steps})  # ended runs
        rest = [self.live[run][0] / self.live[run][1] if run in self.live and run.script not in self.pace else
                max(0.0, steps * per_step.get(run.script, overall) - (now - self.started.get(run, now)))
                for run, steps in self.left.items()]
        return max(sum(rest) / self.workers, max(rest, default=0.0))

    def line(self, running, now=None):
        now = now or time.time()
        eta = self.eta(now)
        if eta is None:
            eta = "-"
        elif eta < 1 and running:  # the running runs are slower than their script's pace: their end is unknown
            eta = "unknown (the running runs are past their script's pace)"
        else:
            eta = fmt_time(eta)
        return (f"sweep: {self.done + self.failed}/{self.total_runs} runs finished ({self.done} ok, {self.failed} "
                f"failed), {running} running, {self.skipped} skipped as done; elapsed {fmt_time(now - self.start)} "
                f"ETA {eta}")

    def show(self, running):
        print(self.line(running), file=self.stream, flush=True)


def news(run, cell_dir, progress, warned):
    """Pass a running run's progress line to the sweep's ETA, and its warnings to the terminal (once a script: a
    paper-scale CPU run's duration, with the total for that script's runs left), not only into its log.txt."""
    line, warnings = log_news(cell_dir)
    if line:
        progress.observed(run, *line)
    for warning in warnings:
        if (run.script, warning.split(":")[1]) in warned:
            continue
        warned.add((run.script, warning.split(":")[1]))
        rough, total = ROUGHLY.search(warning), ""
        if rough:
            h, m, s, steps = map(int, rough.groups())
            left = [n for r, n in progress.left.items() if r.script == run.script]
            seconds = (h * 3600 + m * 60 + s) / steps * sum(left) / progress.workers
            workers = f"{progress.workers} worker{'s' * (progress.workers > 1)}"
            total = f" [the sweep's {len(left)} {run.script} runs left: roughly {fmt_time(seconds)} on {workers}]"
        print(f"sweep: {run.name}: {warning}{total}", file=sys.stderr, flush=True)


def run_local(runs, runs_dir, algorithms_dir, workers, threads, interval=10.0):
    """A pool of `workers` runs at a time; returns the number of failed runs (130 after a Ctrl-C)."""
    todo = [r for r in runs if state(runs_dir / r.name)[0] != "done"]
    if not todo:
        print(f"sweep: {len(runs)} runs, all done", file=sys.stderr)
        return 0
    # the ETA's steps: a resumed run runs only its rest
    progress = Progress({r: steps_left(r, runs_dir / r.name) for r in todo}, len(runs) - len(todo), workers)
    queue, running, stopping, warned = list(todo), {}, False, set()
    last_line = 0.0
    signal.signal(signal.SIGINT, signal.default_int_handler)  # even where started with SIGINT ignored (nohup, &)
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # kill: the same clean stop as a Ctrl-C
    try:
        while queue or running:
            while queue and len(running) < workers and not stopping:
                run = queue.pop(0)
                progress.launched(run)
                try:
                    running[run] = launch(run, runs_dir / run.name, algorithms_dir, threads)
                except CellBusy as e:
                    progress.finished(run, False)
                    print(f"sweep: {e}; not started", file=sys.stderr, flush=True)
            for run, (proc, log) in list(running.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                log.close()
                del running[run]
                progress.finished(run, rc == 0)
                if rc != 0:
                    error = log_error(runs_dir / run.name)
                    print(f"sweep: {run.name} exited with status {rc}{f' ({error})' if error else ''}; log in "
                          f"{runs_dir / run.name / 'log.txt'}", file=sys.stderr, flush=True)
            if time.time() - last_line >= interval or not (queue or running):
                for run in running:
                    news(run, runs_dir / run.name, progress, warned)
                progress.show(len(running))
                last_line = time.time()
            time.sleep(0.2)
    except KeyboardInterrupt:  # passed on to the runs: they checkpoint at the end of their episode and exit
        print("sweep: stopping; each run writes a checkpoint at the end of its current step (Ctrl-C again to stop now)",
              file=sys.stderr, flush=True)
        for proc, _ in running.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc, log in running.values():
            try:
                proc.wait()
            except KeyboardInterrupt:
                for p, _ in running.values():
                    p.kill()
                break
        print("sweep: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    return progress.failed


# Slurm backend (submitit) ----------------------------------------------------------------------------------------
STOP_SIGNALS = (signal.SIGUSR2, signal.SIGTERM)  # the time limit's --signal (and pre-emption's with
# preempt_send_user_signal); pre-emption's without it


class Job:
    """A submitit job running one cell. On Slurm's time-limit signal (USR2) or pre-emption (USR2 or SIGTERM, by the
    cluster's settings) it Ctrl-Cs its run (a checkpoint at the end of the episode), requeues itself as soon as the
    run has exited, and the requeued job resumes the run from that checkpoint (docs/experiments.md)."""

    def __init__(self, run, cell_dir, algorithms_dir, threads, grace=270, max_requeues=100):
        self.run, self.cell_dir, self.algorithms_dir, self.threads = run, Path(cell_dir), algorithms_dir, threads
        self.grace = grace  # seconds the stopped run may take to reach its episode end and write its checkpoint
        self.max_requeues = max_requeues
        self._proc = None
        self._stop = []

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k not in ("_proc", "_stop")}

    def __setstate__(self, d):
        self.__dict__.update(d, _proc=None, _stop=[])

    def __call__(self):
        try:  # ours, not submitit's: its SIGTERM handler ignores the signal, its USR2 one can wait only to time out
            for sig in STOP_SIGNALS:
                signal.signal(sig, lambda signum, frame: self._stop.append(signum))
        except ValueError:  # not the main thread (a test): no signals
            pass
        self._proc, log = launch(self.run, self.cell_dir, self.algorithms_dir, self.threads, ignore=STOP_SIGNALS)
        with log:
            rc, requeue = self._watch()
        if requeue and rc != 0:
            self.requeue()
        if rc != 0:
            error = log_error(self.cell_dir)
            raise RuntimeError(f"{self.run.name} exited with status {rc}{f' ({error})' if error else ''}; log in "
                               f"{self.cell_dir / 'log.txt'}")
        return self.run.name

    def _watch(self):
        """Poll the run (a blocking wait() would hold Popen's lock against the signal handler's); on a stop signal
        Ctrl-C it once, and kill it `grace` seconds later (its last periodic checkpoint stays). Returns (its exit
        status, whether to requeue the job)."""
        deadline, requeue = None, False
        while (rc := self._proc.poll()) is None:
            if self._stop and deadline is None:
                self._proc.send_signal(signal.SIGINT)
                deadline = time.time() + self.grace
                # SIGTERM is pre-emption when the job still runs (scancel's makes it COMPLETING): requeue only then
                requeue = self._stop[0] != signal.SIGTERM or job_state() == "RUNNING"
                print(f"sweep: job got {signal.Signals(self._stop[0]).name}"
                      f"{'' if requeue else ' (cancelled)'}: stopping the run for a checkpoint", file=sys.stderr,
                      flush=True)
            elif deadline is not None and time.time() > deadline:
                self._proc.kill()
            time.sleep(0.1)
        return rc, requeue

    def requeue(self):
        """Requeue this job (its cell resumes from the checkpoint) and exit without a result: a SystemExit, which
        submitit lets through, as its own requeue does. Outside Slurm, or requeued too often: a failed job."""
        job = os.environ.get("SLURM_JOB_ID")
        if os.environ.get("SLURM_ARRAY_JOB_ID"):
            job = f"{os.environ['SLURM_ARRAY_JOB_ID']}_{os.environ['SLURM_ARRAY_TASK_ID']}"
        restarts = int(os.environ.get("SLURM_RESTART_COUNT") or 0)
        if job is None or restarts >= self.max_requeues:
            why = "not a Slurm job" if job is None else f"requeued {restarts} times already (--max-requeues)"
            raise RuntimeError(f"{self.run.name} was stopped and not requeued ({why}); rerun the sweep to resume it")
        subprocess.run(["scontrol", "requeue", job], check=True, timeout=60)
        print(f"sweep: requeued job {job} (requeue {restarts + 1}); it resumes {self.run.name}", file=sys.stderr,
              flush=True)
        sys.exit(-1)

    def checkpoint(self, *args, **kwargs):
        """submitit's own signal handler (only before __call__ has put ours in place): the same cell, requeued."""
        import submitit

        return submitit.helpers.DelayedSubmission(Job(self.run, self.cell_dir, self.algorithms_dir, self.threads,
                                                      self.grace, self.max_requeues))


def job_state():
    """This Slurm job's state (RUNNING, COMPLETING, ...) from scontrol, or None."""
    out = slurm_command(["scontrol", "show", "job", "-o", os.environ.get("SLURM_JOB_ID", "")])
    return next((w.split("=", 1)[1] for w in (out or "").split() if w.startswith("JobState=")), None)


def gpus(args):
    return args.gpus if args.gpus is not None else (0 if args.backend == "submitit-local" else 1)


def slurm_parameters(args):
    """submitit's parameters for the executor (AutoExecutor drops the slurm_* ones on the local cluster)."""
    params = dict(name=args.job_name, timeout_min=args.time, cpus_per_task=args.cpus_per_task,
                  gpus_per_node=gpus(args), slurm_array_parallelism=args.array_parallelism,
                  slurm_signal_delay_s=args.signal_delay, nodes=1, tasks_per_node=1, mem_gb=args.mem_gb)
    if args.partition:
        params["slurm_partition"] = args.partition
    if args.account:
        params["slurm_account"] = args.account
    if args.qos:
        params["slurm_qos"] = args.qos
    return params


def jobs(runs, runs_dir, algorithms_dir, threads, grace=270, max_requeues=100, queued=None):
    """The job list: one Job per cell that is not done and not queued or running in Slurm (`queued`: cell names)."""
    return [Job(r, runs_dir / r.name, algorithms_dir, threads, grace, max_requeues) for r in runs
            if state(runs_dir / r.name)[0] != "done" and r.name not in (queued or ())]


def slurm_command(cmd):
    """The stdout of a Slurm command (sinfo, squeue), or None where it is absent or fails."""
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout if out.returncode == 0 else None


def squeue():
    """{job id: (state, reason)} of this user's jobs in the queue, one per array task (123_4), or None."""
    out = slurm_command(["squeue", "-u", getpass.getuser(), "-h", "-r", "-o", "%i|%T|%r"])  # -r: array tasks
    if out is None:
        return None
    rows = (line.split("|", 2) for line in out.splitlines() if line.count("|") == 2)
    return {job: (st, reason) for job, st, reason in rows}


def queued_cells(runs, runs_dir, queue):
    """{cell name: job id} of the cells whose last submitted job (slurm.json in the cell) is still in the queue."""
    out = {}
    for run in runs:
        try:
            job = json.loads((runs_dir / run.name / "slurm.json").read_text())["job_id"]
        except (OSError, ValueError, KeyError):
            continue
        if job in queue:
            out[run.name] = job
    return out


def parse_minutes(text):
    """Slurm's time format ([D-]HH:MM:SS, MM:SS, infinite) in minutes; None for no limit."""
    if text in ("infinite", "UNLIMITED", "n/a", ""):
        return None
    days, _, rest = text.rpartition("-")
    parts = [int(x) for x in rest.split(":")]
    h, m, sec = ([0] * (3 - len(parts)) + parts) if len(parts) > 1 else (0, parts[0], 0)
    return int(days or 0) * 1440 + h * 60 + m + (sec > 0)


def gres_gpus(gres):
    """GPUs a node has from its sinfo gres (gpu:a100:4(S:0-1),...): 0 without any."""
    total = 0
    for item in gres.split(","):
        fields = item.split("(")[0].split(":")
        if fields[0] == "gpu":
            total += int(fields[-1]) if fields[-1].isdigit() else 1
    return total


def resource_problems(args, sinfo_out):
    """What of the job request no node of the partition can give (sinfo -h -N -o '%P|%c|%m|%G|%l'): [lines]."""
    nodes = defaultdict(list)
    default = None
    for line in sinfo_out.splitlines():
        if line.count("|") != 4:
            continue
        part, cpus, mem, gres, limit = line.split("|")
        if part.endswith("*"):
            part = default = part[:-1]
        nodes[part].append((int(cpus.rstrip("+")), int(mem.rstrip("+")), gres_gpus(gres), parse_minutes(limit)))
    part = args.partition or default
    if part is None:
        return ["no --partition and the cluster has no default partition"]
    if part not in nodes:
        return [f"no partition {part!r} (sinfo lists {', '.join(sorted(nodes))})"]
    cpus, mem, gpu = (max(n[i] for n in nodes[part]) for i in range(3))
    limit = nodes[part][0][3]
    problems = []
    if args.cpus_per_task > cpus:
        problems.append(f"--cpus-per-task {args.cpus_per_task}: the largest node of partition {part} has {cpus} CPUs")
    if args.mem_gb * 1024 > mem:
        problems.append(f"--mem-gb {args.mem_gb}: the largest node of partition {part} has {mem} MB")
    if gpus(args) > gpu:
        problems.append(f"--gpus {gpus(args)}: " + (f"no node of partition {part} has a GPU (--gpus 0 on CPU nodes)"
                                                   if not gpu else f"the nodes of partition {part} have {gpu} GPUs"))
    if limit is not None and args.time > limit:
        problems.append(f"--time {args.time}: partition {part} allows at most {limit} minutes")
    return problems


def check_slurm(args):
    """Bad Slurm requests, found before submitting: [error lines] (none where sinfo cannot tell)."""
    if shutil.which("sbatch") is None:
        return ["no sbatch on PATH: --backend slurm runs on a Slurm login node (experiments/slurm/local.sh up "
                "starts a one-node Slurm here)"]
    out = slurm_command(["sinfo", "-h", "-N", "-o", "%P|%c|%m|%G|%l"])
    return resource_problems(args, out) if out else []


def result_error(sub):
    """The error line of a submitit job's result file ("" where it has none)."""
    try:
        import pickle

        with open(sub.paths.result_pickle, "rb") as f:
            outcome, value = pickle.load(f)
        return error_line(value) if outcome == "error" else ""
    except Exception:  # noqa: BLE001 - no result file, or a torn one
        return ""


def wait_slurm(todo, submitted, interval=5.0):
    """Wait until every job has left Slurm's queue (squeue, not sacct: clusters without accounting); a job is ok when
    its cell is done. A requeued job stays in the queue, so it is not failed; one cancelled while pending has no
    result file and fails with that reason. Returns the number of failed jobs."""
    left, failed, ok, misses, last = dict(zip((s.job_id for s in submitted), zip(todo, submitted))), 0, 0, {}, 0.0
    start = time.time()
    while left:
        queue = squeue()
        if queue is None:
            print("sweep: squeue failed; trying again", file=sys.stderr, flush=True)
            time.sleep(interval)
            continue
        for job_id, (job, sub) in list(left.items()):
            if job_id in queue:
                misses.pop(job_id, None)
                continue
            misses[job_id] = misses.get(job_id, 0) + 1
            if misses[job_id] < 2:  # out of the queue twice in a row: a requeue never shows so
                continue
            del left[job_id], misses[job_id]
            if state(job.cell_dir)[0] == "done":
                ok += 1
                continue
            failed += 1
            why = result_error(sub) or log_error(job.cell_dir) or "it left the queue without a result (cancelled?)"
            print(f"sweep: job {job_id} ({job.run.name}) failed: {why}; rerun the sweep to resume it",
                  file=sys.stderr, flush=True)
        if left and time.time() - last >= 60:
            states = [queue[j][0] for j in left if j in queue]
            print(f"sweep: {ok + failed}/{len(submitted)} jobs ended ({ok} ok, {failed} failed), "
                  f"{states.count('RUNNING')} running, {len(left) - states.count('RUNNING')} queued; elapsed "
                  f"{fmt_time(time.time() - start)}", file=sys.stderr, flush=True)
            last = time.time()
        if left:
            time.sleep(1.0 if misses else interval)
    return failed


def slurm_plan(args, n_jobs, runs_dir):
    """The line --dry-run prints for the Slurm backend: what one sbatch would ask for."""
    part = args.partition or "the default partition"
    return (f"slurm: 1 array job of {n_jobs} tasks (at most {args.array_parallelism} at once), partition {part}, "
            f"--time {args.time} min, {gpus(args)} GPUs, {args.cpus_per_task} CPUs, {args.mem_gb} GB a task, "
            f"job name {args.job_name}, USR2 {args.signal_delay} s before the limit, requeued at most "
            f"{args.max_requeues} times; logs in {runs_dir / 'submitit'}")


def run_submitit(runs, runs_dir, algorithms_dir, args, cluster):
    """Submit the job list as one array job (submitit); waits for the jobs with --wait (always on the local
    cluster). Returns the number of failed jobs (0 when not waiting)."""
    import submitit

    queued = {}
    if cluster == "slurm":
        queue = squeue()
        if queue is None:
            raise ValueError("squeue failed: cannot tell which cells are queued or running already")
        queued = queued_cells(runs, runs_dir, queue)
    todo = jobs(runs, runs_dir, algorithms_dir, args.cpus_per_task, grace=max(30, args.signal_delay - 30),
                max_requeues=args.max_requeues, queued=queued)
    done = len(runs) - len(todo) - len(queued)
    print(f"sweep: {len(todo)} jobs to submit, {done} runs already done"
          + (f", {len(queued)} queued or running already (jobs {', '.join(sorted(set(queued.values())))})"
             if queued else ""), file=sys.stderr)
    if not todo:
        return 0
    folder = runs_dir / "submitit"
    made = [d for d in (runs_dir, folder) if not d.exists()]
    before = set(folder.rglob("*")) if folder.exists() else set()
    # the jobs requeue themselves (Job.requeue); submitit's count only matters before a job has started its run
    executor = submitit.AutoExecutor(folder=folder / "%j", cluster=cluster, slurm_max_num_timeout=args.max_requeues)
    executor.update_parameters(**slurm_parameters(args))
    stderr = os.dup(2)
    try:
        with tempfile.TemporaryFile() as quiet:  # sbatch's own error line: ours below says it once
            os.dup2(quiet.fileno(), 2)
            with executor.batch():
                submitted = [executor.submit(job) for job in todo]
    except Exception as e:  # noqa: BLE001 - sbatch refused: one line, and nothing of the attempt left behind
        os.dup2(stderr, 2)
        for path in sorted(set(folder.rglob("*")) - before, key=lambda p: len(p.parts), reverse=True):
            path.rmdir() if path.is_dir() else path.unlink()
        for d in reversed(made):
            if d.exists() and not any(d.iterdir()):
                d.rmdir()
        raise ValueError(f"sbatch refused the jobs: {error_line(e)}") from None
    finally:
        os.dup2(stderr, 2)
        os.close(stderr)
    for job, sub in zip(todo, submitted):  # a rerun leaves the cells of queued or running jobs alone
        job.cell_dir.mkdir(parents=True, exist_ok=True)
        (job.cell_dir / "slurm.json").write_text(json.dumps(dict(job_id=sub.job_id, submitted=time.time())))
    print(f"sweep: submitted {len(submitted)} jobs ({submitted[0].job_id} ...); logs in {folder}",
          file=sys.stderr)
    if not (args.wait or cluster == "local"):
        return 0
    if cluster == "slurm":
        failed = wait_slurm(todo, submitted)
    else:
        failed = 0
        for job, sub in zip(todo, submitted):
            try:
                sub.result()
            except Exception as e:  # noqa: BLE001 - report every failed job, not only the first
                failed += 1
                print(f"sweep: job {sub.job_id} ({job.run.name}) failed: {error_line(e)}", file=sys.stderr)
    print(f"sweep: {len(todo) - failed} jobs ok, {failed} failed", file=sys.stderr)
    return failed


# Command line ----------------------------------------------------------------------------------------------------
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("grid", nargs="?", help="a TOML grid (experiments/paper/*.toml); or give the grid as flags")
    p.add_argument("--scripts", nargs="+", help="algorithm scripts (names in algorithms/, without .py)")
    p.add_argument("--env-ids", nargs="+", help="env ids (cheetah, walker, quadruped, humanoid, fourrooms, ...)")
    p.add_argument("--drifts", nargs="+", help="drift processes (default: periodic)")
    p.add_argument("--severities", nargs="+", help="drift severities (default: severe)")
    p.add_argument("--seeds", nargs="+", type=int, help="seeds (required without a TOML grid)")
    p.add_argument("--flags", nargs="+", metavar="NAME=FLAGS",
                   help="named extra flag sets, e.g. 'k3=--num-consolidation-variables 3'")
    p.add_argument("--runs-dir", default="runs/sweep", help="folder of the sweep's cells (default: runs/sweep)")
    p.add_argument("--backend", choices=["local", "slurm", "submitit-local"], default="local",
                   help="local: a process pool here; slurm: submitit array jobs;\nsubmitit-local: the slurm code path "
                        "with submitit's local executor (no cluster)")
    p.add_argument("--dry-run", action="store_true", help="list the runs and the total env steps; run nothing")
    p.add_argument("--workers", type=int, default=1, help="local: runs at a time (default 1)")
    p.add_argument("--threads", type=int, help="local: OMP_NUM_THREADS per run (default: cores // workers)")
    p.add_argument("--skip-missing", action="store_true", help="leave out runs whose script is not there")
    p.add_argument("--algorithms-dir", default=str(ROOT / "algorithms"), help="where the scripts are")
    s = p.add_argument_group("slurm")
    s.add_argument("--partition", help="Slurm partition")
    s.add_argument("--account", help="Slurm account")
    s.add_argument("--qos", help="Slurm QOS")
    s.add_argument("--time", type=int, default=2880, help="time limit of a job in minutes (default 2880, two days);"
                   "\na job that reaches it is requeued and resumes from its checkpoint")
    s.add_argument("--gpus", type=int, help="GPUs per job (default 1; submitit-local: 0)")
    s.add_argument("--cpus-per-task", type=int, default=8, help="CPUs per job, also its OMP_NUM_THREADS (default 8)")
    s.add_argument("--mem-gb", type=int, default=32, help="memory per job in GB (default 32)")
    s.add_argument("--array-parallelism", type=int, default=64, help="jobs of the array running at once (default 64)")
    s.add_argument("--signal-delay", type=int, default=300, help="seconds before the time limit at which a job "
                   "stops its run for a checkpoint (default 300)")
    s.add_argument("--job-name", default="fast-slow-sf", help="Slurm job name")
    s.add_argument("--max-requeues", type=int, default=100, help="times a job may requeue itself after a time "
                   "limit or pre-emption (default 100)")
    s.add_argument("--wait", action="store_true", help="wait for the jobs and report failures")
    return p.parse_args(argv)


def grid_runs(args):
    if args.grid:
        if any(getattr(args, k) for k in ("scripts", "env_ids", "drifts", "severities", "seeds", "flags")):
            raise ValueError("give either a TOML grid or the grid flags, not both")
        return load_grid(args.grid)
    flag_sets = parse_flag_sets(args.flags) if args.flags else {"default": ()}
    return dedupe(expand(dict(scripts=args.scripts, env_ids=args.env_ids, drifts=args.drifts,
                              severities=args.severities, seeds=args.seeds, flag_sets=flag_sets)))


def dry_run(runs, runs_dir, missing, stream=None, refused=None, queued=None):
    """Print one line per run (its state and env steps) and the totals; returns the totals dict. `refused`: {cell
    name: why} of the cells a real run refuses (run before with other flags); `queued`: {cell name: Slurm job}."""
    stream = stream or sys.stdout
    refused, queued = refused or {}, queued or {}
    counts = {"new": 0, "rerun": 0, "resume": 0, "done": 0}
    for run in runs:
        what = state(runs_dir / run.name)[0]
        counts[what] += 1
        note = "  (script missing)" if run.script in missing else ""
        if run.name in refused:
            what, note = "REFUSED", f"  ({refused[run.name]})"
        elif run.name in queued:
            note += f"  (queued or running: Slurm job {queued[run.name]})"
        print(f"{what:6s} {env_steps(run):>11,d}  {run.name}  {shlex.join(run.flags)}{note}", file=stream)
    todo = [r for r in runs if state(runs_dir / r.name)[0] != "done"]
    totals = dict(runs=len(runs), env_steps=sum(env_steps(r) for r in runs), to_run=len(todo),
                  env_steps_to_run=sum(steps_left(r, runs_dir / r.name) for r in todo), missing=sorted(missing), **counts)
    print(f"{totals['runs']} runs, {totals['env_steps']:,d} env steps; to run: {totals['to_run']} runs "
          f"({counts['new']} new, {counts['resume']} to resume, {counts['rerun']} to rerun), "
          f"{totals['env_steps_to_run']:,d} env steps; {counts['done']} done", file=stream)
    if missing:
        print(f"scripts not there yet: {', '.join(sorted(missing))}", file=stream)
    if refused:
        print(f"refused: {len(refused)} cells were run with other flags (a real run exits 2)", file=stream)
    return totals


def refusals(runs, runs_dir):
    """{cell name: why} of the cells check_flags refuses."""
    out = {}
    for run in runs:
        try:
            check_flags(run, runs_dir / run.name)
        except ValueError as e:
            out[run.name] = str(e)
    return out


def refused_flags(runs, algorithms_dir, runs_dir):
    """[(run, why)] of the distinct (script, env, drift, severity, flag set) a script refuses, found without
    running anything: each script is imported (its main loop is under __main__) and its parse_args, the tyro
    parse and validate() a launch would do, is called on the cell's flags and --runs-dir (the runs dir: its cell
    folder is made later). Seeds do not change the answer."""
    import importlib.util

    out, modules, seen = [], {}, set()
    for run in runs:
        argv = ["--env-id", run.env_id, "--drift", run.drift, "--severity", run.severity, "--runs-dir",
                str(runs_dir), *run.flags]  # as command() orders them
        if (run.script, *argv) in seen:
            continue
        seen.add((run.script, *argv))
        if run.script not in modules:
            path = Path(algorithms_dir) / f"{run.script}.py"
            text = path.read_text() if path.is_file() else ""
            modules[run.script] = None
            if "\ndef parse_args(" in text and '\nif __name__ == "__main__":' in text:  # a script of this project
                spec = importlib.util.spec_from_file_location(f"sweep_check_{run.script}", path)
                modules[run.script] = importlib.util.module_from_spec(spec)
                sys.modules[spec.name] = modules[run.script]  # tyro reads the Args docstrings through it
                spec.loader.exec_module(modules[run.script])
        try:
            if modules[run.script] is not None:
                modules[run.script].parse_args(argv)
        except (ValueError, SystemExit) as e:
            out.append((run, str(e)))
    return out


def missing_scripts(runs, algorithms_dir):
    """{script: ' (did you mean x?)' or ''} of the scripts not in algorithms_dir."""
    there = [p.stem for p in Path(algorithms_dir).glob("*.py")]
    out = {}
    for script in sorted({r.script for r in runs if not (Path(algorithms_dir) / f"{r.script}.py").exists()}):
        close = difflib.get_close_matches(script, there, n=3)
        out[script] = f" (did you mean {' or '.join(close)}?)" if close else ""
    return out


def main(argv=None):
    args = parse_args(argv)
    try:
        runs = grid_runs(args)
    except (ValueError, tomllib.TOMLDecodeError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    runs_dir = Path(args.runs_dir).resolve()
    missing = missing_scripts(runs, args.algorithms_dir)
    if args.dry_run:
        queue = squeue() if args.backend == "slurm" else None
        queued = queued_cells(runs, runs_dir, queue) if queue else {}
        dry_run(runs, runs_dir, set(missing), refused=refusals(runs, runs_dir), queued=queued)
        if args.backend == "slurm":
            problems = check_slurm(args)
            if problems:
                print(f"slurm: a real run refuses this request: {'; '.join(problems)}")
        if args.backend != "local":
            print(slurm_plan(args, sum(state(runs_dir / r.name)[0] != "done" and r.script not in missing
                                       and r.name not in queued for r in runs), runs_dir))
        return 0
    try:  # before any work: a runs dir that cannot be made is one line, not a traceback
        shared_envs().check_writable(args.runs_dir)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if missing and not args.skip_missing:
        print(f"error: scripts not found in {args.algorithms_dir}: "
              f"{', '.join(name + hint for name, hint in missing.items())} (--skip-missing leaves their runs out)",
              file=sys.stderr)
        return 2
    runs = [r for r in runs if r.script not in missing]
    try:
        for run in runs:  # before any work
            check_flags(run, runs_dir / run.name)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.workers < 1:
        print(f"error: --workers must be >= 1, got {args.workers}", file=sys.stderr)
        return 2
    refused = refused_flags([r for r in runs if state(runs_dir / r.name)[0] != "done"], args.algorithms_dir,
                            runs_dir)
    if refused:  # one bad flag set fails every cell that has it: nothing is started
        (run, why), more = refused[0], f" (and {len(refused) - 1} more)" if len(refused) > 1 else ""
        print(f"error: {run.script} refuses flag set {run.flag_set!r} ({run.env_id}, {run.drift}, {run.severity})"
              f"{more}: {why}; nothing was started", file=sys.stderr)
        return 2
    if args.backend == "slurm":
        problems = check_slurm(args)
        if problems:
            print(f"error: {'; '.join(problems)}", file=sys.stderr)
            return 2
    try:
        if args.backend == "local":
            threads = args.threads or max(1, (os.cpu_count() or 1) // args.workers)
            failed = run_local(runs, runs_dir, args.algorithms_dir, args.workers, threads)
        else:
            failed = run_submitit(runs, runs_dir, args.algorithms_dir, args,
                                  "slurm" if args.backend == "slurm" else "local")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 130 if failed == 130 else (1 if failed else 0)


if __name__ == "__main__":
    sys.exit(main())
