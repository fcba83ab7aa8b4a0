"""Children that end with their parent, even one killed outright (process hygiene).

An agent killed with `kill -9` runs no clean-up, so each child it starts (the replay daemon, the
learner and the learner's data-loader workers, the simulator, the loop-closure process) watches
its parent itself: `exit_with_parent` at the child's start-up starts a thread that waits on a
pidfd of the parent (Linux 5.3+: the kernel wakes it when the parent exits, and a reused pid
cannot fool it; elsewhere the pid is polled), then sends this process SIGTERM, its clean
shutdown, and exits hard if it still runs `grace_s` later (a learner in the middle of a round).
Unlike `prctl(PR_SET_PDEATHSIG)`, this follows the parent process, not the thread that started
the child, and needs no code between fork and exec. A subprocess child learns its parent from
`DSLP_PARENT_PID`, set by `parent_env`; a multiprocessing child is given the pid.
"""

from __future__ import annotations

import logging
import os
import select
import signal
import threading
import time

log = logging.getLogger(__name__)

PARENT_ENV = "DSLP_PARENT_PID"
POLL_S = 1.0  # without pidfds: how often the parent's pid is looked at


def parent_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """`env` (default: this process's) with DSLP_PARENT_PID = this process: a child started with it ends with us."""
    return {**(os.environ if env is None else env), PARENT_ENV: str(os.getpid())}


def exit_with_parent(pid: int | None = None, grace_s: float = 3.0) -> int | None:
    """End this process when process `pid` ends; returns the pid watched, or None when there is none.

    Args:
        pid: the parent; None reads DSLP_PARENT_PID and removes it, so that our own children do not inherit it.
        grace_s: seconds between the SIGTERM and the hard exit.
    """
    if pid is None:
        text = os.environ.pop(PARENT_ENV, "")
        if not text:
            return None
        pid = int(text)
    try:
        fd: int | None = os.pidfd_open(pid)  # opened now, while the pid is surely still the parent's
    except ProcessLookupError:
        fd = -1  # gone already
    except (AttributeError, OSError):  # no pidfd on this system: poll the pid
        fd = None
    threading.Thread(target=_watch, args=(pid, fd, grace_s), name="parent-watch", daemon=True).start()
    return pid


def _watch(pid: int, fd: int | None, grace_s: float) -> None:
    if fd is None:
        while _alive(pid):
            time.sleep(POLL_S)
    elif fd >= 0:
        select.select([fd], [], [])  # readable once the process has exited
        os.close(fd)
    log.warning("parent process %d is gone: stopping", pid)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(grace_s)
    log.warning("still running %.0f s after the parent ended: exiting now", grace_s)
    os._exit(1)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def leave_group_signals_to_parent() -> None:
    """Ignore SIGINT and SIGTERM sent to the whole process group (Ctrl-C; `kill -TERM -PGID`; systemd's stop).

    For children the parent stops in order itself: one that died of the group's signal first made the
    parent's clean stop fail. `exit_with_parent` still ends such a child, hard, once the parent is gone.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
