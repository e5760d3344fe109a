"""The shared worker pool: workers die with their parent, run their exit hook on a normal shutdown, a dead
worker fails the call instead of hanging it, and an error drops the jobs still queued."""

import os
import signal
import subprocess
import sys
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import pytest

from duetwm.workers import as_finished, worker_pool

SCRIPT = """
import os, sys, time
from duetwm.workers import as_finished, worker_pool

def mark():
    open(os.path.join(os.environ["MARKS"], str(os.getpid())), "w").close()

def nap(_):
    print(os.getpid(), flush=True)
    time.sleep(120)

def pid(_):
    time.sleep(0.1)
    return os.getpid()

def job(i):
    if i == 0:
        raise ValueError("job 0 fails")
    time.sleep(1.0)
    open(os.path.join(os.environ["MARKS"], f"job{i}"), "w").close()

if __name__ == "__main__":
    if sys.argv[1] == "close":
        with worker_pool(2, at_exit=mark) as pool:
            print(" ".join(str(p) for p in sorted(set(pool.map(pid, range(6))))), flush=True)
    elif sys.argv[1] == "error":
        try:
            with worker_pool(1) as pool:
                list(as_finished(pool, job, range(20)))
        except ValueError as e:
            print(e, flush=True)
    else:
        with worker_pool(2) as pool:
            list(pool.map(nap, range(2)))
"""


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"  # a zombie has exited; only its parent (now init) has not reaped it yet


def _run(tmp_path, mode: str, **kw):
    (tmp_path / "marks").mkdir(exist_ok=True)
    (tmp_path / "pool_job.py").write_text(SCRIPT)
    env = {**os.environ, "MARKS": str(tmp_path / "marks")}
    return subprocess.Popen([sys.executable, str(tmp_path / "pool_job.py"), mode], env=env, text=True, **kw)


def test_workers_exit_when_their_parent_is_killed(tmp_path):
    proc = _run(tmp_path, "kill", stdout=subprocess.PIPE)
    pids = []
    try:
        pids = [int(proc.stdout.readline()) for _ in range(2)]  # both workers are inside a 2-minute job
        assert all(_running(p) for p in pids)
        proc.send_signal(signal.SIGKILL)  # no cleanup in the parent at all
        proc.wait(timeout=30)
        deadline = time.monotonic() + 30
        while any(_running(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_running(p) for p in pids), "workers outlived their parent"
    finally:
        proc.kill()
        for p in pids:
            if _running(p):
                os.kill(p, signal.SIGKILL)


def test_exit_hook_runs_in_every_worker_on_shutdown(tmp_path):
    proc = _run(tmp_path, "close", stdout=subprocess.PIPE)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0
    pids, marked = {int(p) for p in out.split()}, {int(p.name) for p in (tmp_path / "marks").iterdir()}
    assert len(marked) == 2 and pids <= marked  # both workers, whether or not a job came their way


def test_an_error_drops_the_queued_jobs(tmp_path):
    proc = _run(tmp_path, "error", stdout=subprocess.PIPE)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0 and "job 0 fails" in out
    ran = [p for p in (tmp_path / "marks").iterdir() if p.name.startswith("job")]
    # those already handed to the worker still run (three here), the rest are dropped
    assert len(ran) < 10, f"{len(ran)} of 19 queued jobs ran after the error"


def test_a_worker_that_dies_fails_the_call_instead_of_hanging():
    with pytest.raises(BrokenProcessPool):
        with worker_pool(1) as pool:
            list(as_finished(pool, os._exit, [3]))
