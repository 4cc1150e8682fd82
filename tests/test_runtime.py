"""The process runtime: a task pool hands a dead worker's task out again and records every result
once; a task whose worker always dies is given up after its attempts; a handler's StopRun stops the
run; a child process is named and dies with its parent, a command child too, whichever thread
started it; a process group raises a child's own error or names a child that died without one."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

import psutil
import pytest
from support.builds import outlived
from support.waits import wait_until

from runtime.children import how_it_ended
from runtime.pool import StopRun, TaskPool


class _Handler:
    """Squares numbers; "die-once" kills its worker the first time it is run, "die" every time."""

    def __init__(self, marker: str):
        self.marker = Path(marker)

    def __call__(self, task):
        if task == "stop":
            raise StopRun("the server went away")
        if task == "die" or (task == "die-once" and not self.marker.exists()):
            self.marker.touch()
            os._exit(3)
        return ("ran", task, os.getpid())

    def close(self) -> None:
        pass


def _run(tasks, tmp_path, workers=2):
    results, lost = [], []
    pool = TaskPool(functools.partial(_Handler, str(tmp_path / "died")), workers, max_attempts=2)
    pool.run(tasks, results.append, lambda task, why: lost.append((task, why)))
    return results, lost


def test_a_dead_workers_task_runs_again_and_every_result_is_recorded_once(tmp_path, capfd):
    results, lost = _run([1, 2, "die-once", 3, 4], tmp_path)
    assert sorted(str(r[1]) for r in results) == ["1", "2", "3", "4", "die-once"] and not lost
    err = capfd.readouterr().err
    assert "exited with status 3; its task is run again" in err and "worker-" in err, err


def test_a_task_whose_worker_always_dies_is_given_up_with_its_reason(tmp_path):
    results, lost = _run([1, "die", 2], tmp_path)
    assert sorted(r[1] for r in results) == [1, 2]
    assert lost == [("die", "worker process exited with status 3, 2 times")]


def test_stop_run_stops_the_pool_with_its_message(tmp_path):
    with pytest.raises(StopRun, match="the server went away"):
        _run(["stop", 1, 2, 3], tmp_path, workers=1)


def test_how_it_ended():
    assert how_it_ended(-9) == "was killed by SIGKILL" and how_it_ended(2) == "exited with status 2"


PARENT = """
import multiprocessing as mp, sys, time
from runtime.children import start_child
def sleep():
    time.sleep(600)
if __name__ == "__main__":
    child = start_child(mp.get_context("spawn"), "sleeper", sleep)
    print(child.pid, flush=True)
    time.sleep(600)
"""


def test_a_child_dies_with_its_parent(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, cwd=Path(__file__).parent.parent)
    child = psutil.Process(int(parent.stdout.readline()))
    wait_until(lambda: child.name() == "g3vla-sleeper", "the child named")  # once it runs
    parent.kill()
    parent.wait()
    assert not outlived([child]), "the child outlived its killed parent"


COMMAND_PARENT = """
import sys, threading, time
from runtime.commands import command_child
running = []  # the open block, kept: collected, it would stop the child
def start():  # a thread that starts the command child and ends while the child runs on
    running.append(command_child("sleeper", "sleeper", [], output=sys.stderr.buffer))
    print(running[0].__enter__().pid, flush=True)
thread = threading.Thread(target=start)
thread.start()
thread.join()
print("thread ended", flush=True)
time.sleep(600)
"""


def test_a_command_child_outlives_the_thread_that_started_it_and_dies_with_its_parent(tmp_path):
    (tmp_path / "sleeper.py").write_text("import time\ntime.sleep(600)\n")
    script = tmp_path / "parent.py"
    script.write_text(COMMAND_PARENT)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent.parent), str(tmp_path)])}
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env=env)
    child = psutil.Process(int(parent.stdout.readline()))
    assert parent.stdout.readline().strip() == "thread ended"
    wait_until(lambda: child.name() == "g3vla-sleeper", "the command child named")  # once it runs, after its watch started
    assert child.is_running()  # PR_SET_PDEATHSIG would have killed it with the thread
    parent.kill()
    parent.wait()
    assert not outlived([child]), "the command child outlived its killed parent"


GROUP_PARENT = """
import time
from runtime.process_group import ProcessGroup
def fails():
    from tqdm import tqdm
    tqdm(total=1, disable=True)  # a progress bar's lock, as the datasets library makes while a dataset opens
    raise ValueError("bad input in the child")
def waits():
    from tqdm import tqdm
    tqdm(total=1, disable=True)
    time.sleep(600)
if __name__ == "__main__":
    with ProcessGroup("test process", start_method="forkserver", user_errors=(ValueError,)) as group:
        group.start("waits", waits)
        group.start("fails", fails)
        try:
            while True:
                group.next_event(0.2)
        except ValueError as exc:
            print(f"error: {exc}", flush=True)
"""


def test_a_group_childs_error_is_raised_in_the_parent_and_the_killed_ones_leak_nothing(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(GROUP_PARENT)
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=Path(__file__).parent.parent, timeout=120)
    assert done.returncode == 0 and done.stdout == "error: bad input in the child\n", done
    assert "leaked" not in done.stderr, done.stderr  # the killed child's bar made no semaphore for the resource tracker


def test_a_group_child_that_dies_without_a_word_is_named(tmp_path):
    from runtime.children import ChildDied
    from runtime.process_group import ProcessGroup

    with ProcessGroup("test process") as group:
        group.start("exits", os._exit, 4)
        with pytest.raises(ChildDied, match=r"test process exits \(pid \d+\) exited with status 4"):
            while True:
                group.next_event(0.2)
