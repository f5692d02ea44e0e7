"""What the test files share: import an algorithm script, and run one as a user would."""
import importlib.util
import os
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
