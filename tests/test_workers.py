"""The shared worker pool: workers die with their parent and run their exit hook on a normal close."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

SCRIPT = """
import os, sys, time
from duetwm.workers import worker_pool

def mark():
    open(os.path.join(os.environ["MARKS"], str(os.getpid())), "w").close()

def nap(_):
    print(os.getpid(), flush=True)
    time.sleep(120)

def pid(_):
    time.sleep(0.1)
    return os.getpid()

if __name__ == "__main__":
    if sys.argv[1] == "close":
        pool = worker_pool(2, at_exit=mark)
        print(" ".join(str(p) for p in sorted(set(pool.map(pid, range(6), chunksize=1)))), flush=True)
        pool.close()
        pool.join()
    else:
        pool = worker_pool(2)
        pool.map(nap, range(2), chunksize=1)
"""


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"  # a zombie has exited; only its parent (now init) has not reaped it yet


def _script(tmp_path) -> Path:
    path = tmp_path / "pool_job.py"
    path.write_text(SCRIPT)
    return path


def test_workers_exit_when_their_parent_is_killed(tmp_path):
    proc = subprocess.Popen([sys.executable, str(_script(tmp_path)), "kill"], stdout=subprocess.PIPE, text=True)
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
        for p in pids if "pids" in locals() else []:
            if _running(p):
                os.kill(p, signal.SIGKILL)


def test_exit_hook_runs_in_every_worker_on_close(tmp_path):
    marks = tmp_path / "marks"
    marks.mkdir()
    out = subprocess.run(
        [sys.executable, str(_script(tmp_path)), "close"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "MARKS": str(marks)},
        check=True,
    )
    pids, marked = {int(p) for p in out.stdout.split()}, {int(p.name) for p in marks.iterdir()}
    assert len(marked) == 2 and pids <= marked  # both workers, whether or not a job came their way
