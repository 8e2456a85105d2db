"""The time limit's worker threads: a job past its deadline left running, the next one on a new worker."""

import threading

from cec.deadline import MAX_STRAYS, Deadline


def _held(release: threading.Event, entered: threading.Event):
    def job():
        entered.set()
        release.wait(60)
        return "late"
    return job


def test_a_stray_job_is_left_to_its_worker_and_the_next_runs_on_a_new_one():
    d = Deadline()
    releases = []
    for i in range(MAX_STRAYS):
        release, entered = threading.Event(), threading.Event()
        releases.append(release)
        assert d.run(_held(release, entered), 0.02) == (False, None)  # past its deadline: not waited for
        assert entered.is_set() and d.busy
        assert d.run(lambda: 1, 1.0) == (False, None)  # refused at once while it runs on this worker
        assert d.leave_stray() and not d.busy and d.strays == i + 1
        assert d.run(lambda: 2, 5.0) == (True, 2)  # the new worker takes the next job
    release, entered = threading.Event(), threading.Event()
    releases.append(release)
    assert d.run(_held(release, entered), 0.02) == (False, None)
    assert not d.leave_stray() and d.busy  # MAX_STRAYS still run: this one is not left, calls wait for it
    assert d.run(lambda: 3, 1.0) == (False, None)
    for r in releases:
        r.set()
    for _ in range(500):
        if not d.busy and d.strays == 0:
            break
        threading.Event().wait(0.01)
    assert not d.busy and d.strays == 0
    assert d.run(lambda: 4, 5.0) == (True, 4)
    assert not d.leave_stray()  # nothing past its deadline: nothing to leave
    threads = _deadline_threads()
    for _ in range(3):  # strays that have ended are reused: no new thread
        release, entered = threading.Event(), threading.Event()
        assert d.run(_held(release, entered), 0.02) == (False, None) and d.leave_stray()
        release.set()
        while d.strays:
            threading.Event().wait(0.01)
    assert _deadline_threads() == threads
    assert d.run(lambda: 6, 5.0) == (True, 6)


def _deadline_threads() -> int:
    return sum(t.name == "cec-deadline" for t in threading.enumerate())


def test_an_idle_worker_is_never_left():
    d = Deadline()
    assert d.run(lambda: 5, 5.0) == (True, 5)
    assert not d.leave_stray() and d.strays == 0
