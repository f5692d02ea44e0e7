"""What the test files share: import an algorithm script, run one as a user would, read its TensorBoard scalars."""
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def load_script(name):
    """Import algorithms/<name>.py as a module (no side effects: its main loop is under __main__)."""
    spec = importlib.util.spec_from_file_location(f"script_{name}", ROOT / "algorithms" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # inspect.getsource of its classes looks the module up there
    spec.loader.exec_module(module)
    return module


def user_env():
    """A user's shell: no PYTHONPATH; one BLAS thread (the machine is shared, and it keeps runs bit-reproducible)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["OMP_NUM_THREADS"] = "1"
    return env


def command(script, args, runs_dir, cwd=ROOT):
    """The command line of `python algorithms/<script>.py ...` from the repo root, or of `python <script>.py ...`
    from `cwd`, where the script was copied."""
    path = f"algorithms/{script}.py" if Path(cwd) == ROOT else f"{script}.py"
    return [sys.executable, path, *map(str, args), "--runs-dir", str(runs_dir)]


def start_script(script, args, runs_dir, cwd=ROOT):
    """Start a script as a user would (stdout and stderr captured together); returns the Popen."""
    return subprocess.Popen(command(script, args, runs_dir, cwd), cwd=cwd, env=user_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def run_script(script, args, runs_dir, cwd=ROOT, timeout=300):
    """Run a script to its end as a user would; returns (CompletedProcess, sorted list of run folders)."""
    proc = subprocess.run(command(script, args, runs_dir, cwd), cwd=cwd, env=user_env(), capture_output=True,
                          text=True, timeout=timeout)
    return proc, run_dirs(runs_dir)


def run_dirs(runs_dir):
    return sorted(p for p in Path(runs_dir).glob("*") if p.is_dir()) if Path(runs_dir).exists() else []


def summary(run_dir):
    return json.loads((Path(run_dir) / "summary.json").read_text())


def scalars(run_dir):
    """{tag: [(step, value), ...]} of a run's TensorBoard events (a resumed run's purged steps left out)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}
