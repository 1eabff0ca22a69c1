"""`OUT/timings.json` keeps the wall time of every piece of a resumed experiment, including a piece
that was killed outright (no ``finally`` runs): the running phase's time is on disk after every
finished job."""

import json
import os
import time
from concurrent.futures.process import BrokenProcessPool

import pytest

from moss_plugins.sim.experiment.runner import JobPool, PhaseTimings

def test_a_killed_piece_keeps_its_time_up_to_its_last_finished_job(tmp_path):
    path = tmp_path / "timings.json"
    path.write_text(json.dumps({"collect": 5.0, "evaluate": 100.0}))  # an earlier, finished piece
    pid = os.fork()
    if pid == 0:  # the piece: one finished job, then killed outright (no finally runs), like a session's end
        t = PhaseTimings(path)

        def piece():
            time.sleep(0.3)
            t.tick()
            os._exit(9)

        t.run("evaluate", piece)
        os._exit(0)  # not reached
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 9
    seconds = json.loads(path.read_text())
    assert seconds["collect"] == 5.0
    assert 100.3 <= seconds["evaluate"] < 110.0  # the earlier piece plus the killed one's finished job


def test_pieces_add_up_and_a_stopped_piece_counts(tmp_path):
    path = tmp_path / "timings.json"
    PhaseTimings(path).run("finetune", lambda: time.sleep(0.05))

    def stopped():
        time.sleep(0.05)
        raise KeyboardInterrupt

    t = PhaseTimings(path)
    try:
        t.run("finetune", stopped)
    except KeyboardInterrupt:
        pass
    seconds = json.loads(path.read_text())
    assert 0.1 <= seconds["finetune"] < 5.0
    t.tick()  # outside a phase: nothing changes
    assert json.loads(path.read_text()) == seconds


def test_the_job_pool_ticks_after_every_job():
    ticks = []
    with JobPool(2) as pool:
        results = pool.run([(f"job{i}", os.getpid, ()) for i in range(3)], "test", lambda: ticks.append(1))
    assert len(results) == 3 and all(isinstance(v, int) for v in results.values())
    assert len(ticks) == 3


@pytest.mark.slow  # worker processes, one of them killed
def test_the_job_pool_keeps_its_workers_across_phases_and_replaces_a_broken_one():
    with JobPool(1) as pool:
        first = pool.run([("a", os.getpid, ())], "phase 1")["a"]
        assert pool.run([("b", os.getpid, ())], "phase 2")["b"] == first  # no second start
        died = pool.run([("die", os._exit, (3,))], "phase 3")["die"]  # a worker dies mid-phase
        assert isinstance(died, BrokenProcessPool)
        after = pool.run([("c", os.getpid, ())], "phase 4")["c"]
        assert after != first and after != os.getpid()  # new workers, still not this process


def _write_after(path: str, seconds: float) -> str:
    time.sleep(seconds)
    with open(path, "w") as f:
        f.write("done")
    return path


@pytest.mark.slow  # a worker process
def test_a_stop_cancels_the_queued_jobs_and_the_next_run_starts_new_workers(tmp_path):
    jobs = [(f"job{i}", _write_after, (str(tmp_path / f"job{i}"), 0.3)) for i in range(6)]

    def stop():
        raise KeyboardInterrupt  # Ctrl-C as the first job finishes

    with JobPool(1) as pool:
        with pytest.raises(KeyboardInterrupt):
            pool.run(jobs, "stopped", stop)
        time.sleep(1.0)
        # the running job and the executor's call queue (workers + 1 jobs) finish; the rest never start
        done = sorted(p.name for p in tmp_path.iterdir())
        assert 1 <= len(done) <= 1 + 1 + 2 and "job5" not in done, done
        assert pool.run([("after", os.getpid, ())], "after")["after"] != os.getpid()
