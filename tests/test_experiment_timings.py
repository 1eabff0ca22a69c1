"""`OUT/timings.json` keeps the wall time of every piece of a resumed experiment, including a piece
that was killed outright (no ``finally`` runs): the running phase's time is on disk after every
finished job."""

import json
import os
import time

from moss_plugins.sim.experiment.runner import PhaseTimings, _run_parallel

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


def test_run_parallel_ticks_after_every_job():
    ticks = []
    results = _run_parallel([(f"job{i}", os.getpid, ()) for i in range(3)], 2, "test", lambda: ticks.append(1))
    assert len(results) == 3 and all(isinstance(v, int) for v in results.values())
    assert len(ticks) == 3
