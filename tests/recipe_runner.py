"""Run a recipe as ``python recipes/<name>.py ARGS`` would, forked from a process that imported it already.

Starting a recipe's interpreter costs 5-20 s on 2 cores (torch, TorchRL, hydra and the package): about 6.5 s
of a 600-frame debug run's 20 s, alone. ``run_forked`` sends the command to one helper process per test session,
which imported every recipe's modules once (and ran nothing of them: no training, no simulator); the
helper forks, and the child sets ``sys.argv``, ``sys.path[0]``, the working directory and the environment as the
interpreter would, points its stdout / stderr at files and runs the script as ``__main__``. What the imports
printed when the helper started (a warning, say) is put in front of each child's output, as a fresh interpreter
would print it. The result is a ``subprocess.CompletedProcess``, as ``subprocess.run(..., capture_output=True,
text=True)`` gives.

A forked debug run trains exactly as a fresh interpreter's (the same eval return, updates and probe figures, to
the last digit). What a fork cannot give a child is what a fresh interpreter does at start-up: ``sitecustomize``,
and what libraries read from the environment as they load (the thread settings torch and libgomp take from
``OMP_NUM_THREADS``, set by tests/conftest.py before the helper starts) come from the helper. A test of that kind,
or of the interpreter itself (a kill, a worker outliving its run), starts a fresh process (``forked=False``).
"""

from __future__ import annotations

import atexit
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
_server: subprocess.Popen | None = None


def _start() -> subprocess.Popen:
    global _server
    if _server is None or _server.poll() is not None:
        env = dict(os.environ, WANDB_SILENT="true", WANDB_MODE="offline")
        _server = subprocess.Popen([sys.executable, __file__], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                   stderr=subprocess.DEVNULL, text=True, cwd=RECIPES, env=env)
        atexit.register(_stop)
        ready = _server.stdout.readline()
        if ready.strip() != "ready":
            raise RuntimeError(f"recipe_runner helper failed to start: {ready!r}")
    return _server


def _stop() -> None:
    if _server is not None and _server.poll() is None:
        _server.stdin.close()
        _server.wait(timeout=30)


def run_forked(script: str | Path, *args: str, cwd: str | Path, env: dict[str, str] | None = None,
               timeout: float = 60) -> subprocess.CompletedProcess:
    """``subprocess.run([python, script, *args], cwd=cwd, env=env, capture_output=True, text=True)``, forked."""
    server = _start()
    with tempfile.TemporaryDirectory() as tmp:
        out, err = Path(tmp) / "stdout", Path(tmp) / "stderr"
        request = {"script": str(script), "args": list(args), "cwd": str(cwd), "env": dict(env or os.environ),
                   "stdout": str(out), "stderr": str(err), "timeout": timeout}
        server.stdin.write(json.dumps(request) + "\n")
        server.stdin.flush()
        reply = json.loads(server.stdout.readline())
        if reply["timed_out"]:
            raise subprocess.TimeoutExpired([script, *args], timeout)
        return subprocess.CompletedProcess([sys.executable, str(script), *args], reply["returncode"],
                                           out.read_text(), err.read_text())


def _serve() -> None:  # the helper process
    import runpy
    import signal
    import time

    # Import every recipe module once (not as __main__: their hydra entry points do not run), with the
    # output that a fresh interpreter would print kept for each child.
    saved = [os.dup(1), os.dup(2)]
    with tempfile.TemporaryFile() as import_out, tempfile.TemporaryFile() as import_err:
        os.dup2(import_out.fileno(), 1)
        os.dup2(import_err.fileno(), 2)
        sys.path.insert(0, str(RECIPES))
        for recipe in sorted(RECIPES.glob("*.py")):
            __import__(recipe.stem)
        sys.path.pop(0)
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        prefix = []
        for f in (import_out, import_err):
            f.seek(0)
            prefix.append(f.read())
    reply = os.fdopen(saved[0], "w")
    reply.write("ready\n")
    reply.flush()
    for line in sys.stdin:
        request = json.loads(line)
        pid = os.fork()
        if pid == 0:  # the child: the interpreter's start-up as `python script args` does it, then the script
            code = 1
            try:
                for path, fd, head in ((request["stdout"], 1, prefix[0]), (request["stderr"], 2, prefix[1])):
                    f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
                    os.write(f, head)
                    os.dup2(f, fd)
                    os.close(f)
                os.chdir(request["cwd"])
                os.environ.clear()
                os.environ.update(request["env"])
                sys.argv = [request["script"], *request["args"]]
                sys.path.insert(0, str(Path(request["script"]).resolve().parent))
                try:
                    runpy.run_path(request["script"], run_name="__main__")
                    code = 0
                except SystemExit as exit_:
                    code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
                    if not isinstance(exit_.code, (int, type(None))):
                        print(exit_.code, file=sys.stderr)
                except BaseException:  # noqa: BLE001 (any other exception: the interpreter's traceback, exit 1)
                    sys.excepthook(*sys.exc_info())
                    code = 1
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        deadline = time.monotonic() + request["timeout"]
        timed_out = False
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            if time.monotonic() > deadline:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                timed_out, status = True, 0
                break
            time.sleep(0.01)
        returncode = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
        reply.write(json.dumps({"returncode": returncode, "timed_out": timed_out}) + "\n")
        reply.flush()


if __name__ == "__main__":
    _serve()
