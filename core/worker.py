"""Child processes the way every dslp child runs: spawned with the same hygiene, messages both ways, the
child's error raised in the parent with its traceback, and an orderly stop before a kill.

A `Worker` runs `target(child, *args)` in a 'spawn' child. Before the target's module is imported
there (the target and its arguments are unpickled only then), the child leaves the process group's
signals to its parent, ends with the parent even one killed outright (core/lifeline.py) and lowers
its priority by `nice`. Messages travel on two multiprocessing queues, pickled by a feeder thread off
the sender's thread (the child's side may be bounded), or on one duplex pipe, pickled by the sender
itself with no extra thread, for a strict request/reply. An exception that ends the target reaches
the parent's next `recv`: a `DslpError` is raised as itself, caused by a `WorkerError` holding the
child's traceback; anything else as that `WorkerError`. `stop` asks the child to end (its `recv`
returns None, `stopping` turns true), reads what it still sends so that it can exit, then kills it.
`restart` starts a fresh child with the same target in place of one that died, at most `MAX_RESTARTS`
times a run; the owner decides what the new child has lost (docs/reliability.md, "No silent deaths").
The child's kernel name is the worker's name (`ps -o comm`, psutil's `name()`: tools/soak.py finds
the children by it).
"""

from __future__ import annotations

import ctypes
import logging
import math
import multiprocessing as mp
import os
import pickle
import queue
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from core.errors import DslpError, WorkerError
from core.lifeline import exit_with_parent, leave_group_signals_to_parent

log = logging.getLogger(__name__)

POLL_S = 0.1  # how often a blocked side looks at the other side's health or at the stop flag
INBOX_SIZE = 64  # messages a parent may leave unread in a queue child's inbox (a 32-beam sweep is ~0.5 MB)
MAX_RESTARTS = 5  # children one worker may start in place of dead ones in a run; the next death ends the run
_PR_SET_NAME = 15  # prctl(2): the calling thread's kernel name, at most 15 bytes


@dataclass(frozen=True, slots=True)
class _Failure:
    """The exception that ended a child's target, as sent to the parent."""

    kind: str  # its class name
    message: str
    traceback: str
    error: DslpError | None  # the exception itself when it is one of ours: raised as itself in the parent


class _Queues:
    """One side of two multiprocessing queues: `put` returns at once, a feeder thread pickles the message."""

    sees_exit = False  # a read blocks on, whether the other side lives or not

    def __init__(self, rx: mp.Queue, tx: mp.Queue) -> None:
        self._rx, self._tx = rx, tx

    def put(self, msg: Any, timeout_s: float | None = None) -> None:
        self._tx.put(msg, timeout=timeout_s)  # queue.Full once a bounded queue had no room for timeout_s

    def get(self, timeout_s: float | None) -> Any:
        return self._rx.get(timeout=timeout_s)  # queue.Empty after timeout_s

    def pending(self) -> bool:
        return not self._rx.empty()

    def close(self) -> None:
        self._tx.cancel_join_thread()  # messages the child never read must not hold up the parent's exit


class _Pipe:
    """One side of a duplex pipe: `put` pickles and writes the message on the caller's thread."""

    sees_exit = True  # a read ends with EOFError once the other side has closed its end, or died

    def __init__(self, conn) -> None:
        self._conn = conn

    def put(self, msg: Any, timeout_s: float | None = None) -> None:
        self._conn.send(msg)  # no room to wait for: the kernel's buffer takes it, or the reader does

    def get(self, timeout_s: float | None) -> Any:
        if timeout_s is not None and not self._conn.poll(timeout_s):
            raise queue.Empty
        return self._conn.recv()

    def pending(self) -> bool:
        return self._conn.poll()

    def close(self) -> None:
        self._conn.close()


class Child:
    """The child's side of a `Worker`: `recv` the parent's messages, `send` (or `offer`) its own, `serve`."""

    def __init__(self, end: _Queues | _Pipe, stopping) -> None:
        self._end, self._stopping = end, stopping

    @property
    def stopping(self) -> bool:
        """Whether the parent has asked this child to end."""
        return self._stopping.is_set()

    def recv(self) -> Any:
        """The parent's next message; None once it asked us to stop or is gone."""
        try:
            return self._end.get(None)
        except (EOFError, OSError):
            return None  # the parent closed its end, even by dying: nothing is left to answer

    def pending(self) -> bool:
        """Whether a message from the parent waits to be read (deferred work yields to it)."""
        try:
            return self._end.pending()
        except (EOFError, OSError):
            return True  # the parent is gone: `recv` says so at once

    def send(self, msg: Any) -> None:
        """Send a message, waiting for room in a bounded queue however long."""
        self._end.put(msg)

    def offer(self, msg: Any, until: float = math.inf) -> bool:
        """Send unless the parent asks us to stop first or monotonic time `until` passes; whether it was sent."""
        while not self.stopping:
            wait = min(POLL_S, until - time.monotonic())
            if wait <= 0:
                return False
            try:
                self._end.put(msg, wait)
                return True
            except queue.Full:
                continue
        return False

    def serve(self, handle: Callable[[Any], Any]) -> None:
        """Answer each request with `handle(request)`, in order, until the parent asks us to stop."""
        while (request := self.recv()) is not None:
            self.send(handle(request))


class Worker:
    """A child process running `target(child, *args)`; verbs: `send`, `recv`, `stop`, `restart`."""

    def __init__(self, name: str, target: Callable[..., None], *args: Any, nice: int = 0, pipe: bool = False,
                 outbox_size: int = 0, inbox_size: int = INBOX_SIZE) -> None:
        """Start the child; it runs until its target returns or `stop`.

        Args:
            name: the process's name, also its kernel name and in log lines and errors ("dslp-sim").
            target: a module-level function, imported in the child after the process hygiene.
            nice: added to the child's niceness (a lower priority than the parent's).
            pipe: one duplex pipe instead of two queues (no feeder threads: for a strict request/reply).
            outbox_size: queues only: messages the child's `send` may leave unread before it waits (0: no limit).
            inbox_size: queues only: messages our `send` may leave unread before it waits for the child; bounded,
                so a child that falls behind holds up its sender instead of growing the memory.
        """
        self.name = name
        self.restarts = 0  # children started in place of one that died (`restart`)
        self._spec = (pickle.dumps((target, args)), nice, pipe, outbox_size, inbox_size)
        self._start()

    def _start(self) -> None:
        spec, nice, pipe, outbox_size, inbox_size = self._spec
        ctx = mp.get_context("spawn")
        self._stopping = ctx.Event()
        if pipe:
            mine, theirs = ctx.Pipe()
            self._end, child_end = _Pipe(mine), _Pipe(theirs)
        else:
            inbox, outbox = ctx.Queue(maxsize=inbox_size), ctx.Queue(maxsize=outbox_size)
            self._end, child_end = _Queues(outbox, inbox), _Queues(inbox, outbox)
        self._proc = ctx.Process(target=_main, name=self.name, daemon=True,
                                 args=(os.getpid(), self.name, nice, spec, child_end, self._stopping))
        self._proc.start()
        if pipe:
            theirs.close()  # the child's end is then its alone: our reads see EOF when it is gone
        else:  # the child's outbox is written by the child alone: one killed in the middle of a message then
            outbox._writer.close()  # reads as EOF, where our read of the rest would wait for ever

    @property
    def pid(self) -> int | None:
        """The child's process id."""
        return self._proc.pid

    @property
    def exitcode(self) -> int | None:
        """The child's exit code; None while it runs."""
        return self._proc.exitcode

    def is_alive(self) -> bool:
        """Whether the child still runs."""
        return self._proc.is_alive()

    def send(self, msg: Any) -> None:
        """Hand the child a message, waiting while its inbox is full; raises WorkerError when it is gone."""
        while True:
            try:
                self._end.put(msg, POLL_S)
                return
            except queue.Full:
                if not self._proc.is_alive():
                    raise self._exited() from None
            except OSError:  # BrokenPipeError
                raise self._exited() from None

    def recv(self, timeout_s: float | None = None) -> Any:
        """The child's next message, waiting at most timeout_s (None: as long as the child runs).

        Raises TimeoutError when nothing came in time, and WorkerError (or the child's own DslpError) when the
        child failed or exited without a message.
        """
        deadline = math.inf if timeout_s is None else time.monotonic() + timeout_s
        while True:
            if timeout_s is None and self._end.sees_exit:
                wait = None  # a pipe's read itself ends when the child dies: no need to look
            else:
                wait = max(0.0, min(POLL_S, deadline - time.monotonic()))
            try:
                msg = self._end.get(wait)
            except queue.Empty:
                if self._proc.is_alive():
                    if time.monotonic() >= deadline:
                        raise TimeoutError(f"nothing from the {self.name} process within {timeout_s} s") from None
                    continue
                msg = self._last()  # a message sent just before it exited is still read
            except (EOFError, OSError):
                raise self._exited() from None
            if isinstance(msg, _Failure):
                error = WorkerError(f"the {self.name} process failed: {msg.kind}: {msg.message}\n{msg.traceback}")
                if msg.error is not None:
                    raise msg.error from error
                raise error
            return msg

    def stop(self, timeout_s: float = 10.0) -> list:
        """Ask the child to end and wait for it, reading what it still sends; kill it after timeout_s.

        Returns the messages read meanwhile; a failure among them is logged.
        """
        self._stopping.set()
        left: list = []
        if self._proc.is_alive():
            try:
                self._end.put(None, timeout_s)  # the child's `recv` returns None
            except (OSError, queue.Full):  # BrokenPipeError: it has just exited; Full: it reads no more (killed below)
                pass
            deadline = time.monotonic() + timeout_s
            while self._proc.is_alive() and time.monotonic() < deadline:
                left += self._drain()  # the child's queue feeder must flush before the child can exit
            if self._proc.is_alive():
                log.warning("the %s process did not stop within %.0f s; killing it", self.name, timeout_s)
                self._proc.kill()  # it ignores SIGTERM (core/lifeline.py leave_group_signals_to_parent)
        self._proc.join()
        self._end.close()
        return left

    def restart(self, why: str) -> None:
        """Start a fresh child running the same target in place of this one, which died (`why`, the error that
        said so); one still running is killed first. Raises WorkerError instead once `MAX_RESTARTS` were spent."""
        self.stop(timeout_s=1.0)  # joins the dead one (kills one that still runs) and closes our ends
        if self.restarts >= MAX_RESTARTS:
            raise WorkerError(f"the {self.name} process died again after {self.restarts} restarts, the most a run "
                              f"allows: {why}")
        self.restarts += 1
        log.warning("%s: starting a new %s process, restart %d of at most %d this run", why, self.name,
                    self.restarts, MAX_RESTARTS)
        self._start()

    def _drain(self) -> list:
        try:
            msg = self._end.get(POLL_S)
        except queue.Empty:
            return []
        except (EOFError, OSError):
            self._proc.join(POLL_S)  # its end is closed: it is exiting
            return []
        if isinstance(msg, _Failure):
            log.warning("the %s process failed while stopping: %s: %s\n%s", self.name, msg.kind, msg.message,
                        msg.traceback)
            return []
        return [msg]

    def _last(self) -> Any:
        try:
            return self._end.get(0.0)
        except (queue.Empty, EOFError, OSError):
            raise self._exited() from None

    def _exited(self) -> WorkerError:
        self._proc.join(1.0)  # a pipe's EOF can come before the exit code
        return WorkerError(f"the {self.name} process exited (code {self._proc.exitcode}) without an answer; "
                           "see its log above")


def _main(parent_pid: int, name: str, nice: int, spec: bytes, end: _Queues | _Pipe, stopping) -> None:
    """The child process: its hygiene first, then the target; the exception that ends it goes to the parent."""
    libc = ctypes.CDLL(None)
    if hasattr(libc, "prctl"):  # Linux: `ps` and psutil then tell the children apart
        libc.prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)
    leave_group_signals_to_parent()  # the parent stops us in order (`stop`)
    exit_with_parent(parent_pid)  # blocked on a read, we would outlive a parent killed outright
    if nice:
        os.nice(nice)
    child = Child(end, stopping)
    try:
        target, args = pickle.loads(spec)  # imports the target's module, after the lines above
        target(child, *args)
    except Exception as e:  # raised again in the parent by its next `recv`
        child.send(_Failure(type(e).__name__, str(e), traceback.format_exc(), e if isinstance(e, DslpError) else None))
