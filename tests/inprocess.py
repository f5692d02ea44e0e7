"""Run an algorithm script in this process as `python algorithms/<name>.py ...` runs it (runpy, run_name
"__main__", a patched sys.argv), optionally watching the lines of its main block: seconds instead of a
subprocess's start-up, and the live objects of the run can be inspected where the tests need them."""
import ast
import functools
import runpy
import signal
import sys

import torch
from util import ROOT


class Stop(Exception):
    """Raise it from a line watcher to end the run there (the script's `finally` still writes its summary)."""


@functools.cache  # a parse of the script: once per test process
def main_loop_first_line(name):
    """Line number of the first statement in the body of the script's main loop (the `for` that starts from
    the checkpoint: `range(start_step + 1, ...)` or `range(start_iteration + 1, ...)`)."""
    tree = ast.parse((ROOT / "algorithms" / f"{name}.py").read_text())
    loops = [node for node in ast.walk(tree) if isinstance(node, ast.For)
             and ast.unparse(node.iter).startswith("range(start_")]
    assert len(loops) == 1, [ast.unparse(loop.iter) for loop in loops]
    return loops[0].body[0].lineno


def line_after(name, text):
    """Line number of the statement after the one line of the script that contains `text`."""
    lines = (ROOT / "algorithms" / f"{name}.py").read_text().splitlines()
    (i,) = [i for i, line in enumerate(lines) if text in line]
    return i + 2


class Script:
    """One in-process run. `watch(fn)` (from the start, or from inside a call the main block makes) calls
    fn(namespace, lineno) before each line of the main block runs; fn may raise Stop."""

    def __init__(self, name, monkeypatch):
        self.name, self.path, self.monkeypatch = name, ROOT / "algorithms" / f"{name}.py", monkeypatch
        self.watcher = None

    def _local(self, frame, event, arg):
        if event == "line" and self.watcher is not None:
            self.watcher(frame.f_globals, frame.f_lineno)
        return self._local

    def _global(self, frame, event, arg):
        if frame.f_code.co_name == "<module>" and frame.f_code.co_filename == str(self.path):
            return self._local
        return None

    def watch(self, fn):
        self.watcher = fn
        frame = sys._getframe()
        while frame is not None and not (frame.f_code.co_name == "<module>"
                                         and frame.f_code.co_filename == str(self.path)):
            frame = frame.f_back
        if frame is not None:  # called from inside the run: trace its main block from here on
            frame.f_trace, frame.f_trace_lines = self._local, True
        sys.settrace(self._global)

    def run(self, argv):
        """Run to the end (returns the namespace), to a Stop (returns None) or to SystemExit (re-raised)."""
        self.monkeypatch.setattr(sys, "argv", [str(self.path), *map(str, argv)])
        deterministic, sigint = torch.are_deterministic_algorithms_enabled(), signal.getsignal(signal.SIGINT)
        try:
            return runpy.run_path(str(self.path), run_name="__main__")
        except Stop:
            return None
        finally:
            sys.settrace(None)
            self.watcher = None
            torch.use_deterministic_algorithms(deterministic)
            signal.signal(signal.SIGINT, sigint)  # the script's Ctrl-C handler would outlive it


def until_the_loop(name, argv, monkeypatch):
    """Run the script's set-up in this process (its arguments, envs, networks, banner and warnings) and stop at
    the first line of its main loop, before any env step; returns the script's namespace there."""
    script, line, stopped = Script(name, monkeypatch), main_loop_first_line(name), {}

    def watcher(namespace, lineno):
        if lineno == line:
            stopped.update(namespace)
            raise Stop

    script.watch(watcher)
    script.run(argv)
    assert stopped, f"{name} ended before its main loop"
    return stopped
