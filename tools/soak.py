"""`python tools/soak.py --duration 30m`: the main job under a schedule of faults, and what survived them.

Runs `dslp-agent run` (simulated world, its own replay daemon and learner, a tiny learner config so
versions come every minute or two) on a private loopback bus, and meanwhile:

- every `--fault-every` seconds, in turn: SIGKILL the replay daemon and start it again on the same
  store; SIGKILL the learner once a version of it is live and start it again on the same output (it
  resumes from its checkpoint);
  SIGKILL the daemon and run it for a while with a "full disk" (`min_free_disk_mib` beyond the disk),
  so nothing is stored or acked and the agent's spool fills, then again normally; fill the disk under
  the agent's spool itself (a tmpfs of `--spool-disk-mib` the soak mounts for it) with a file until
  writes fail while the daemon is down, hold it full for a fault period, then delete the file and start
  the daemon again; and between those,
  SIGKILL one of the agent's worker children (`dslp-lanes`, `dslp-loops`, `dslp-odometry` in turn, found
  by their kernel names), which the agent starts again (core/worker.py), at most `MAX_RESTARTS` each;
- floods the bus with garbage, truncated and nonsensical samples (NaN poses, 600-char region keys, a
  seq of 2^63-1) and ill-typed weights announcements.

At the end it reports (JSON, and `--report PATH`): samples built, stored, acked and lost, duplicates
stored, refusals by reason, whether the agent drove to the end, the versions that went live after
each learner restart, the worker children killed and restarted, and the agent's memory over the run.
Mounting the spool's tmpfs needs root (or CAP_SYS_ADMIN); without it the soak says so, keeps the spool in
the run directory and skips that fault (tests/test_replay_client_faults.py fills a spool's disk without
root, with RLIMIT_FSIZE).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.bus import zenoh_config  # noqa: E402
from core.config import BusConfig  # noqa: E402
from core.worker import MAX_RESTARTS  # noqa: E402
from learner.weights import WeightsDir  # noqa: E402
from replay import codec  # noqa: E402
from replay.schema import LAYERS, MODEL_ANNOUNCE, REPLAY_SAMPLES, STATUS, Sample, Trajectory, key  # noqa: E402
from replay.store import ReplayReader  # noqa: E402
from replay.verify import verify  # noqa: E402

log = logging.getLogger("soak")

WORKERS = ("dslp-lanes", "dslp-loops", "dslp-odometry")  # the agent's children it restarts, killed in turn

TINY = """
[agent.samples]
region_size_m = 20.0

[learner]
min_train_samples = 8
retrain_every_samples = 8
steps_per_round = 2
first_round_steps = 2
val_max_samples = 4
publish = "always"

[learner.optim]
batch_size = 2
"""


def parse_duration(text: str) -> float:
    """"30m", "90s", "1h" or seconds."""
    units = {"s": 1, "m": 60, "h": 3600}
    return float(text[:-1]) * units[text[-1]] if text[-1] in units else float(text)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mount_tmpfs(path: Path, mib: int) -> str | None:
    """A tmpfs of `mib` MiB mounted at `path`; None, or why it could not be mounted."""
    path.mkdir(parents=True, exist_ok=True)
    try:
        out = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={mib}m", "tmpfs", str(path)],
                             capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as e:
        return str(e)
    return None if out.returncode == 0 else (out.stderr.strip() or f"mount exited with {out.returncode}")


def nonsense(seq: int, kind: str) -> bytes:
    """A sample of r1 that decodes and makes no sense, or bytes that do not decode."""
    n = 16
    pose = np.eye(4)
    region, robot_seq = "0_0", seq
    if kind == "nan_pose":
        pose[0, 3] = np.nan
    elif kind == "long_region":
        region = "x" * 600
    elif kind == "huge_seq":
        robot_seq = 2**63 - 1
    elif kind == "garbage":
        return os.urandom(64)
    layers = np.zeros((len(LAYERS), n, n), np.uint8)
    s = Sample("r1", robot_seq, 0, region, 0.2, pose, layers, layers, layers[0], layers[0], layers[0],
               (Trajectory(1, "car", np.zeros((3, 2), np.float32), np.zeros(3, np.float32), np.zeros(3, np.float32)),))
    blob = codec.encode(s)
    return blob[: len(blob) // 2] if kind == "truncated" else blob


class Soak:
    """The agent, its helpers, the flood and the schedule; `run` returns the report."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.dir = Path(args.out).resolve()
        self.dir.mkdir(parents=True, exist_ok=True)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.spool_disk = self.dir / "spool_disk"
        self.spool_disk_error = mount_tmpfs(self.spool_disk, args.spool_disk_mib)
        if self.spool_disk_error is not None:
            log.warning("the spool's own disk will not be filled: mounting a %d MiB tmpfs at %s failed (%s); run "
                        "the soak as root for that fault", args.spool_disk_mib, self.spool_disk, self.spool_disk_error)
        self.config = self.dir / "config.toml"
        self.config.write_text(self._config_text())
        self.run_dir = self.dir / "run"
        self.env = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE", PYTHONPATH=str(ROOT))
        self.status: dict = {}
        self.daemon_pid: int | None = None  # the one running now: the agent's child, then ours
        self.learner_pid: int | None = None
        self.helpers: list[subprocess.Popen] = []
        self.events: list[dict] = []
        self.restarts: list[dict] = []  # learner restarts: base version, first live version after, seconds
        self.agent_pid: int | None = None
        self.worker_kills = dict.fromkeys(WORKERS, 0)
        self._worker_turn = 0
        self.rss: list[float] = []
        self.flooded = 0
        self._stop = threading.Event()

    def _config_text(self, **replay: object) -> str:
        """The agent's and the helpers' config: the private bus, the tiny learner, [replay] with `replay` added."""
        if self.spool_disk_error is None:
            replay = {"spool_path": str(self.spool_disk / "replay_spool.lmdb"), **replay}
        table = "".join(f"{k} = {json.dumps(v)}\n" for k, v in replay.items())
        return f'[bus]\nhub_endpoint = "{self.endpoint}"\n' + TINY + "\n[replay]\n" + table

    def run(self) -> dict:
        duration_s = parse_duration(self.args.duration)
        cmd = [sys.executable, "-m", "agent.cli", "run", "--config", str(self.config), "--world", self.args.world,
               "--seed", str(self.args.seed), "--duration", f"{int(duration_s)}s", "--pace", "capped",
               "--out", str(self.run_dir)]
        with zenoh.open(zenoh_config(BusConfig(hub_endpoint=self.endpoint), listen=[self.endpoint],
                                     connect=[])) as session:
            status = session.declare_subscriber(key(STATUS, robot="r1"), self._on_status)
            agent = self._start(cmd, "agent")
            self.agent_pid = agent.pid
            flood = threading.Thread(target=self._flood, args=(session,), daemon=True)
            flood.start()
            t0 = time.monotonic()
            # the spool's disk is filled first, while its file holds only the few pages of a daemon that keeps
            # up: later outages reuse the pages the earlier ones grew it to (LMDB), and might never hit the wall
            faults = ("fill_spool_disk", "kill_worker", "kill_daemon", "kill_worker", "kill_learner", "kill_worker",
                      "full_disk", "kill_worker")
            next_fault, i = t0 + self.args.fault_every, 0
            signal.signal(signal.SIGTERM, lambda *_: agent.send_signal(signal.SIGTERM))  # end the drive, then report
            try:
                while agent.poll() is None:
                    time.sleep(0.5)
                    self._sample_rss(agent.pid)
                    self._watch_restarts()
                    learner_up = (self.status.get("learner", {}).get("state") == "up" or i > 0
                                  or time.monotonic() - t0 > 300)
                    if time.monotonic() >= next_fault and learner_up:  # the first fault once the learner is up
                        getattr(self, faults[i % len(faults)])()
                        i += 1
                        next_fault = time.monotonic() + self.args.fault_every
                    if time.monotonic() - t0 > duration_s * 3 + 600:
                        self.events.append({"t": round(time.monotonic() - t0), "what": "agent overran; SIGTERM"})
                        agent.send_signal(signal.SIGTERM)
            finally:
                self._stop.set()
                if agent.poll() is None:
                    agent.send_signal(signal.SIGTERM)
                code = agent.wait(timeout=300)
                for p in self.helpers:
                    p.send_signal(signal.SIGTERM)
                helper_codes = [p.wait(timeout=120) for p in self.helpers]
                status.undeclare()
                if self.spool_disk_error is None:
                    subprocess.run(["umount", str(self.spool_disk)], check=False)
        return self._report(code, helper_codes, time.monotonic() - t0)

    def _start(self, cmd: list[str], name: str) -> subprocess.Popen:
        out = (self.dir / f"{name}.log").open("ab")
        return subprocess.Popen(cmd, env=self.env, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)

    def _on_status(self, smp: zenoh.Sample) -> None:
        s = json.loads(smp.payload.to_string())
        self.status = s
        if self.daemon_pid is None:
            self.daemon_pid = s["replay"]["child_pid"]
        if self.learner_pid is None:
            self.learner_pid = s["learner"]["child_pid"]

    def _event(self, what: str) -> None:
        self.events.append({"unix_s": round(time.time(), 1), "what": what,
                            "model_version": self.status.get("model_version")})
        log.info("%s", what)

    def _kill(self, pid: int | None, what: str) -> None:
        if pid is None:
            return
        try:
            os.kill(pid, signal.SIGKILL)
            self._event(f"SIGKILL {what} (pid {pid})")
        except ProcessLookupError:
            self._event(f"{what} (pid {pid}) was already gone")
        time.sleep(self.args.restart_after)

    def _serve(self, config: Path) -> None:
        cmd = [sys.executable, "-m", "replay.cli", "serve", "--replay", str(self.run_dir / "replay"),
               "--config", str(config)]
        proc = self._start(cmd, "replay")
        self.helpers.append(proc)
        self.daemon_pid = proc.pid
        self._event(f"replay daemon started (pid {proc.pid}, {config.name})")

    def kill_daemon(self) -> None:
        self._kill(self.daemon_pid, "replay daemon")
        self._serve(self.config)  # the agent's own file: its child daemon read the same [replay] and [bus]

    def full_disk(self) -> None:
        full = self.dir / "replay_full_disk.toml"  # nothing is stored, nothing acked: the agent spools
        full.write_text(self._config_text(min_free_disk_mib=1 << 40))
        self._kill(self.daemon_pid, "replay daemon")
        self._serve(full)
        time.sleep(self.args.fault_every / 2)
        self._kill(self.daemon_pid, "replay daemon (full disk)")
        self._serve(self.config)

    def fill_spool_disk(self) -> None:
        if self.spool_disk_error is not None:
            self._event(f"spool disk not filled: {self.spool_disk_error}")
            return
        # the daemon stays down for twice a full-disk phase, so the spool must outgrow the pages its file already
        # holds (LMDB reuses those): its writes then fail for real
        self._kill(self.daemon_pid, "replay daemon")
        filler = self.spool_disk / "filler"
        with filler.open("wb", buffering=0) as f:  # unbuffered: nothing left to flush (and fail) at close
            try:
                while True:
                    f.write(bytes(1 << 20))
            except OSError as e:  # ENOSPC: the spool's next write fails too
                self._event(f"spool disk full ({e.strerror}, {filler.stat().st_size >> 20} MiB of filler)")
        time.sleep(self.args.fault_every)
        filler.unlink()
        self._event("spool disk freed")
        self._serve(self.config)

    def kill_learner(self) -> None:
        live = self.status.get("model_version", "untrained")
        published = self.restarts[-1]["live"] is not None if self.restarts else live != "untrained"
        if not published:  # killed again before its first version, a slow machine's learner would never publish
            self._event("learner kept: no version of it live yet")
            return
        self._kill(self.learner_pid, "learner")
        base = WeightsDir(self.run_dir / "learner" / "weights").latest()
        cmd = [sys.executable, "-m", "learner.cli", "--replay", str(self.run_dir / "replay"), "--out",
               str(self.run_dir / "learner"), "--config", str(self.config)]
        proc = self._start(cmd, "learner")
        self.helpers.append(proc)
        self.learner_pid = proc.pid
        self.restarts.append({"base": base.version if base else 0, "started_unix_s": time.time(), "live": None,
                              "seconds_to_live": None})
        self._event(f"learner started (pid {proc.pid}), resuming from v{base.version if base else 0}")

    def kill_worker(self) -> None:
        name = WORKERS[self._worker_turn % len(WORKERS)]
        self._worker_turn += 1
        if self.worker_kills[name] >= MAX_RESTARTS:  # one more death would end the run, by design
            self._event(f"{name} kept: killed {MAX_RESTARTS} times already, the restarts a run allows")
            return
        try:
            pids = [p.pid for p in psutil.Process(self.agent_pid).children() if p.name() == name]
        except psutil.NoSuchProcess:
            return
        if not pids:  # between a death and its restart
            self._event(f"{name} not running now; not killed")
            return
        self.worker_kills[name] += 1
        self._kill(pids[0], name)

    def _watch_restarts(self) -> None:
        live = self.status.get("model_version", "untrained")
        v = 0 if live == "untrained" else int(live[1:])
        for r in self.restarts:
            if r["live"] is None and v > r["base"]:
                r["live"], r["seconds_to_live"] = v, round(time.time() - r["started_unix_s"], 1)

    def _sample_rss(self, pid: int) -> None:
        try:
            me = psutil.Process(pid)
            if me.status() != psutil.STATUS_ZOMBIE:
                self.rss.append(me.memory_info().rss / 2**20)
        except psutil.NoSuchProcess:
            pass

    def _flood(self, session: zenoh.Session) -> None:
        kinds = ("garbage", "truncated", "nan_pose", "long_region", "huge_seq")
        bad_announcements = ['{"version": null}', '{"version": "9", "kind": 3}', "[1, 2]", "{"]
        i = 0
        while not self._stop.wait(1.0 / self.args.flood_hz):
            try:
                if i % 5 == 4:
                    session.put(MODEL_ANNOUNCE, bad_announcements[(i // 5) % len(bad_announcements)])
                else:
                    session.put(key(REPLAY_SAMPLES, robot="r1"), nonsense(10**6 + i, kinds[i % len(kinds)]))
                self.flooded += 1
            except zenoh.ZError:
                return
            i += 1

    def _report(self, code: int, helper_codes: list[int], wall_s: float) -> dict:
        summary = json.loads((self.run_dir / "summary.json").read_text()) if (self.run_dir / "summary.json").exists() \
            else {}
        reader = ReplayReader(self.run_dir / "replay")
        state = reader.state()
        keys = sorted(reader.newest_keys(len(reader)))
        reader.close()
        seqs = [s for r, s in keys if r == "r1"]
        built = summary.get("samples", 0)
        unacked, dropped = summary.get("samples_unacked"), summary.get("samples_dropped")
        # every sample the agent built is stored, still pending in its spool, or counted as dropped from it
        missing = sorted(set(range(built)) - set(seqs))
        return {
            "duration": self.args.duration, "wall_s": round(wall_s, 1), "agent_exit_code": code,
            "helper_exit_codes": helper_codes, "stopped_by": summary.get("stopped_by"), "error": summary.get("error"),
            "sim_time_s": summary.get("sim_time_s"), "frames": summary.get("frames"),
            "dropped_frames": summary.get("dropped_frames"),
            "samples_built": built, "samples_stored": len(seqs), "samples_unacked_at_end": unacked,
            "samples_dropped_from_spool": dropped, "missing_seqs": missing[:50],
            "replay_client_errors": summary.get("replay_client_errors"),
            "spool_disk": "filled" if self.spool_disk_error is None else f"not filled: {self.spool_disk_error}",
            "acked_samples_lost": max(len(missing) - (unacked or 0) - (dropped or 0), 0),
            "duplicate_seqs_stored": len(seqs) - len(set(seqs)), "store_resends_deduplicated": state.duplicates,
            "store_conflicts": state.conflicts, "store_verify_problems": verify(self.run_dir / "replay"),
            "flood_messages": self.flooded, "weights_refused": len(summary.get("versions_refused", [])),
            "versions_live": [e["version"] for e in summary.get("versions_live", [])],
            "learner_restarts": self.restarts, "worker_kills": self.worker_kills,
            "worker_restarts": summary.get("worker_restarts"), "events": self.events,
            "agent_rss_mib": {"first": round(self.rss[0], 1) if self.rss else None,
                              "max": round(max(self.rss), 1) if self.rss else None,
                              "last": round(self.rss[-1], 1) if self.rss else None},
        }


def main() -> None:
    """Parse arguments, run the soak, print and write the report."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", default="30m", help="the drive's sensor time: 30m, 300s, ...")
    p.add_argument("--out", default="soak_out", help="directory for the run, the logs and the report")
    p.add_argument("--world", default="grid")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--fault-every", type=float, default=60.0, help="seconds between faults")
    p.add_argument("--restart-after", type=float, default=5.0, help="seconds a killed process stays down")
    p.add_argument("--flood-hz", type=float, default=20.0, help="malformed messages per second")
    p.add_argument("--spool-disk-mib", type=int, default=512,
                   help="size of the tmpfs mounted for the agent's spool, which a fault fills (needs root)")
    p.add_argument("--report", default="", help="also write the report JSON here")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    report = Soak(args).run()
    text = json.dumps(report, indent=2)
    print(text)
    if args.report:
        Path(args.report).write_text(text)


if __name__ == "__main__":
    main()

