"""Run independent generation jobs in worker processes (``python -m vimd.synthetic.parallel``).

Why not :mod:`multiprocessing`: a forked worker inherits the caller's thread pools (torch's
OpenMP, OpenCV's) in whatever state they were, which can deadlock; a spawned one re-imports
the caller's ``__main__`` (``train.py`` pulls in torch and Lightning, seconds per worker, and a
script without an ``if __name__ == "__main__"`` guard would recurse). Here each worker is a
fresh interpreter that imports only the job's module, so it starts in well under a second
and needs nothing from the caller's main script.

Protocol, all in a private temporary folder: the parent pickles ``(function, jobs)`` to
``jobs.pkl`` and starts ``n`` workers. A worker claims job ``k`` by creating ``claim_k``
exclusively (``O_CREAT | O_EXCL``: no two workers run the same job, and a worker that finishes
early takes the next one, so uneven jobs still balance), runs it and writes ``done_k.pkl``
(written to a temporary name, then renamed). The parent polls for results (progress), and
when a worker fails it stops the others and raises with the worker's error output.
"""

from __future__ import annotations

import importlib
import os
import pickle
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# Every worker is one process on one core: no nested thread pools.
_SINGLE_THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}


def _resolve(name: str) -> Callable[[Any], Any]:
    module, _, attr = name.partition(":")
    fn = getattr(importlib.import_module(module), attr)
    if not callable(fn):
        raise TypeError(f"{name} is not callable")
    return fn


def run_parallel(
    function: str,
    jobs: Sequence[Any],
    workers: int,
    on_done: Callable[[int], None] | None = None,
    poll_s: float = 0.1,
) -> list[Any]:
    """``[function(job) for job in jobs]``, computed by ``workers`` processes.

    Args:
        function: ``"package.module:function"`` (importable by a fresh interpreter; jobs and
            results must pickle).
        jobs: the jobs.
        workers: number of processes (at most ``len(jobs)`` are started).
        on_done: called with a job's index when its result arrives (progress bars).
        poll_s: polling interval in seconds.

    Raises:
        RuntimeError: a worker failed (its error output is in the message).
    """
    n = min(int(workers), len(jobs))
    if n < 1:
        return []
    with tempfile.TemporaryDirectory(prefix="vimd_parallel_") as tmp:
        folder = Path(tmp)
        with open(folder / "jobs.pkl", "wb") as f:
            pickle.dump((function, list(jobs)), f)
        env = {**os.environ, **_SINGLE_THREAD_ENV}
        # The workers import exactly what this process imports (editable installs, tests
        # that extend sys.path).
        env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
        logs = [open(folder / f"worker_{i}.log", "wb") for i in range(n)]  # noqa: SIM115
        procs = [
            subprocess.Popen(
                [sys.executable, "-m", "vimd.synthetic.parallel", str(folder)],
                stdin=subprocess.DEVNULL,
                stdout=logs[i],
                stderr=subprocess.STDOUT,
                env=env,
            )
            for i in range(n)
        ]
        results: dict[int, Any] = {}
        try:
            while len(results) < len(jobs):
                for k in range(len(jobs)):
                    path = folder / f"done_{k}.pkl"
                    if k not in results and path.is_file():
                        with open(path, "rb") as f:
                            results[k] = pickle.load(f)
                        if on_done is not None:
                            on_done(k)
                if len(results) == len(jobs):
                    break
                for i, proc in enumerate(procs):
                    code = proc.poll()
                    if code not in (None, 0):
                        logs[i].flush()
                        tail = (folder / f"worker_{i}.log").read_text(errors="replace")[-4000:]
                        raise RuntimeError(f"generation worker {i} failed (exit {code}):\n{tail}")
                if all(p.poll() == 0 for p in procs):  # all exited, results still arriving
                    missing = sorted(set(range(len(jobs))) - set(results))
                    if not any((folder / f"done_{k}.pkl").is_file() for k in missing):
                        raise RuntimeError(f"generation workers exited without jobs {missing}")
                time.sleep(poll_s)
        finally:
            for proc in procs:
                if proc.poll() is None:
                    proc.kill()
                proc.wait()
            for log in logs:
                log.close()
    return [results[k] for k in range(len(jobs))]


def _worker(folder: Path) -> None:
    """Claim and run jobs until none is left (see the module docstring)."""
    import cv2

    cv2.setNumThreads(1)  # OpenCV's own pool is not covered by the *_NUM_THREADS variables
    with open(folder / "jobs.pkl", "rb") as f:
        function, jobs = pickle.load(f)
    fn = _resolve(function)
    for k, job in enumerate(jobs):
        try:
            os.close(os.open(folder / f"claim_{k}", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            continue
        result = fn(job)
        part = folder / f"done_{k}.pkl.part"
        with open(part, "wb") as f:
            pickle.dump(result, f)
        os.replace(part, folder / f"done_{k}.pkl")


if __name__ == "__main__":  # pragma: no cover - runs in the worker processes
    _worker(Path(sys.argv[1]))
