"""The replay client's worker survives a spool it cannot write (a full disk) and its outbox stays bounded."""

import os
import subprocess
import sys
import textwrap

import pytest
from replay_support import ROOT, bus_config

pytestmark = pytest.mark.timeout(120)

# A child process whose files may not grow past 1 MiB (RLIMIT_FSIZE, SIGXFSZ ignored: writes fail with EFBIG),
# so the spool's disk is "full" for real; then the limit is lifted, as when the disk frees up.
CHILD = textwrap.dedent("""
    import resource, signal, sys, time
    from pathlib import Path
    from core.bus import open_session
    from core.config import BusConfig
    from replay.client import ReplayClient
    from replay.config import ReplayConfig
    from tests.replay_support import make_sample, wait_for

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    spool = Path(sys.argv[2])
    with open_session(BusConfig(hub_endpoint=sys.argv[1])) as session:
        client = ReplayClient(session, "r1", spool, ReplayConfig(spool_max_samples=12, resend_after_s=0.5))
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        resource.setrlimit(resource.RLIMIT_FSIZE, (spool.stat().st_size + (1 << 20), hard))
        for i in range(8):
            client.send(make_sample("r1", i, n=160))  # ~0.4 MB each: the spool outgrows 1 MiB
            time.sleep(0.1)
        wait_for(lambda: client.errors > 0, what="a spool write error")
        assert client._worker.is_alive(), "the worker died"
        for i in range(8, 40):
            client.send(make_sample("r1", i, n=16))  # the outbox and the unwritten list stay within 12
        time.sleep(0.5)
        assert client._outbox.qsize() <= 12 and len(client._unwritten) <= 12, "unbounded"
        assert client.lost > 0 and client._worker.is_alive()
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))  # the disk frees up
        wait_for(lambda: not client._unwritten, what="the spool written again")
        assert client.pending == len(client._spool) == 12 and client._worker.is_alive()
        print("errors", client.errors, "lost", client.lost, "pending", client.pending)
        client.close()
""")


def test_a_spool_write_error_does_not_kill_the_worker(tmp_path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", CHILD, bus_config().hub_endpoint, str(tmp_path / "spool.lmdb")],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=100)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "errors" in out.stdout, out.stdout
