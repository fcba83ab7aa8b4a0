"""core/worker.py with real child processes: request/reply, the child's error with its traceback, stop, kill."""

import os
import signal
import threading
import time

import psutil
import pytest

from core.errors import ConfigError, WorkerError
from core.worker import MAX_RESTARTS, Child, Worker


def add_offset(child: Child, offset: int) -> None:
    child.serve(lambda x: x + offset)


def parse_the_sensor_table(child: Child) -> None:
    raise ValueError("row 3 has no range column")


def refuse_the_config(child: Child) -> None:
    raise ConfigError("[agent.lanes] cell_m = 0: use a positive size")


def report_hygiene(child: Child) -> None:
    child.send((os.nice(0), signal.getsignal(signal.SIGTERM) == signal.SIG_IGN))
    child.serve(lambda x: x)


def ignore_the_stop(child: Child) -> None:
    child.send("up")
    while True:
        time.sleep(0.05)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("pipe", [False, True], ids=["queues", "pipe"])
def test_requests_are_answered_in_order_and_a_quiet_child_times_out(pipe: bool) -> None:
    worker = Worker("test-add", add_offset, 10, pipe=pipe)
    try:
        for x in (1, 2, 3):
            worker.send(x)
        assert [worker.recv() for _ in range(3)] == [11, 12, 13]
        with pytest.raises(TimeoutError, match="test-add"):
            worker.recv(timeout_s=0.2)
    finally:
        assert worker.stop() == []
    assert worker.exitcode == 0  # the stop request ended its serve loop: an orderly exit


@pytest.mark.timeout(120)
@pytest.mark.parametrize("pipe", [False, True], ids=["queues", "pipe"])
def test_a_child_exception_is_raised_in_the_parent_with_its_traceback(pipe: bool) -> None:
    worker = Worker("test-parse", parse_the_sensor_table, pipe=pipe)
    try:
        with pytest.raises(WorkerError) as caught:
            worker.recv()
    finally:
        worker.stop()
    text = str(caught.value)
    assert text.startswith("the test-parse process failed: ValueError: row 3 has no range column")
    assert "Traceback" in text and "in parse_the_sensor_table" in text  # the child's own frames


@pytest.mark.timeout(120)
def test_a_dslp_error_in_the_child_is_raised_as_itself_caused_by_its_traceback() -> None:
    worker = Worker("test-config", refuse_the_config)
    try:
        with pytest.raises(ConfigError, match=r"^\[agent.lanes\] cell_m = 0: use a positive size$") as caught:
            worker.recv()
    finally:
        worker.stop()
    assert isinstance(caught.value.__cause__, WorkerError)
    assert "in refuse_the_config" in str(caught.value.__cause__)


@pytest.mark.timeout(120)
def test_the_child_has_its_hygiene_before_the_target_runs() -> None:
    worker = Worker("test-hygiene", report_hygiene, nice=3)
    try:
        nice, ignores_sigterm = worker.recv()
    finally:
        worker.stop()
    assert nice == min(os.nice(0) + 3, 19) and ignores_sigterm
    assert worker.exitcode == 0


@pytest.mark.timeout(120)
def test_a_child_that_ignores_the_stop_is_killed_after_the_timeout() -> None:
    worker = Worker("test-stubborn", ignore_the_stop)
    assert worker.recv() == "up"
    worker.stop(timeout_s=0.5)
    assert worker.exitcode == -signal.SIGKILL and not worker.is_alive()


@pytest.mark.timeout(120)
def test_a_child_that_dies_silently_is_reported_with_its_exit_code() -> None:
    worker = Worker("test-killed", ignore_the_stop, pipe=True)
    try:
        assert worker.recv() == "up"
        os.kill(worker.pid, signal.SIGKILL)
        with pytest.raises(WorkerError, match=r"test-killed process exited \(code -9\)"):
            worker.recv()
    finally:
        worker.stop()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("pipe", [False, True], ids=["queues", "pipe"])
def test_a_dead_child_is_restarted_with_its_target_and_counted_until_the_restarts_are_spent(pipe: bool) -> None:
    worker = Worker("test-restart", add_offset, 10, pipe=pipe)
    try:
        worker.send(0)
        assert worker.recv() == 10  # up: it named itself before its target ran
        assert psutil.Process(worker.pid).name() == "test-restart"  # the kernel name tools/soak.py looks for
        for n in range(1, MAX_RESTARTS + 1):
            old = worker.pid
            os.kill(old, signal.SIGKILL)
            with pytest.raises(WorkerError, match="exited"):
                worker.send(n)  # a pipe may refuse it already
                worker.recv()
            worker.restart("killed by the test")
            assert worker.pid != old and worker.restarts == n
            worker.send(n)
            assert worker.recv() == n + 10  # the same target and arguments, in a new process
        os.kill(worker.pid, signal.SIGKILL)
        with pytest.raises(WorkerError, match=f"died again after {MAX_RESTARTS} restarts.*killed by the test"):
            worker.restart("killed by the test")
        assert not worker.is_alive() and worker.restarts == MAX_RESTARTS
    finally:
        worker.stop()


def send_a_big_message(child: Child) -> None:
    child.send("writing")
    child.send(b"x" * (64 << 20))  # the pipe takes 64 KiB of it until the parent reads
    while True:
        time.sleep(0.05)


@pytest.mark.timeout(60)
def test_a_child_killed_in_the_middle_of_a_message_is_reported_instead_of_waited_for() -> None:
    worker = Worker("test-half", send_a_big_message)
    try:
        assert worker.recv() == "writing"
        time.sleep(0.5)  # its feeder thread is writing the big one
        os.kill(worker.pid, signal.SIGKILL)
        with pytest.raises(WorkerError, match=r"test-half process exited \(code -9\)"):
            worker.recv()  # the rest of the message never comes
    finally:
        worker.stop()


@pytest.mark.timeout(120)
def test_a_full_inbox_holds_up_the_sender_instead_of_growing() -> None:
    worker = Worker("test-full", ignore_the_stop, inbox_size=2)  # the child never reads its inbox
    try:
        assert worker.recv() == "up"
        for x in range(2):
            worker.send(x)  # the bound: these return at once
        killer = threading.Timer(1.0, lambda: os.kill(worker.pid, signal.SIGKILL))
        killer.start()
        t0 = time.monotonic()
        with pytest.raises(WorkerError, match="test-full"):  # the third waits for room, until the child is gone
            worker.send(2)
        assert time.monotonic() - t0 >= 0.9  # it waited for the kill: nothing was queued beyond the bound
    finally:
        worker.stop(timeout_s=1.0)
