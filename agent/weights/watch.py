"""Hot-swap, the fetching half: keep the newest announcement, fetch and verify it off the loop (STYLE.md).

One watcher per version line (agent/weights/manifest.py `KINDS`): DSLP nets on `dslp/model/announce`,
world models on `dslp/world_model/announce` (issue 8). The zenoh callback only stores the newest
announcement (an advanced subscriber with history, so an agent that starts late still learns the
current version). One worker thread parses it, reads the bytes from the learner's directory when
that is local (no copy through the bus), else asks the queryable, checks hash and signature (one
hash pass), loads the bytes into a spare network it built while idle (building one is the
slowest step on a loaded machine), runs a probe inference, and offers the model with its
`Arrival` (the seconds of each step, issue 7). A bad version is refused with a log line and the
current weights stay.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import zenoh
from zenoh.ext import HistoryConfig, declare_advanced_subscriber

from agent.weights.check import NETS, Arrival, build, load_model, probe
from agent.weights.manifest import KINDS, SENT_ATTACHMENT, Manifest, check_bytes
from core.errors import WeightsError
from replay.schema import key

log = logging.getLogger(__name__)


def hmac_key_from_env(name: str) -> bytes | None:
    """The weights HMAC key from the environment variable `name`, or None when it is unset or empty."""
    value = os.environ.get(name, "")
    return value.encode() if value else None


def sent_unix_s(sample: zenoh.Sample) -> float | None:
    """The learner's send time carried by an announcement, or None (an older learner sends none)."""
    text = sample.attachment.to_string() if sample.attachment is not None else ""
    try:
        return float(text.removeprefix(SENT_ATTACHMENT)) if text.startswith(SENT_ATTACHMENT) else None
    except ValueError:
        return None


class WeightsWatcher:
    """Verb: `close`. Verified versions of `kind` go to `offer(model, manifest, arrival)`.

    Networks are typed `Any` here: torch stays in the model modules (STYLE.md), this one only passes them on.
    """

    def __init__(self, session: zenoh.Session, offer: Callable[[Any, Manifest, Arrival], None], *,
                 current: int, hmac_key: bytes | None, timeout_s: float, local_dirs: Sequence[Path] = (),
                 kind: str = "dslp", model_args: dict | None = None) -> None:
        """`model_args`: those of the live network, for the first spare (None: build one when a version comes)."""
        self._session, self._offer, self._key, self._timeout_s = session, offer, hmac_key, timeout_s
        self._kind = KINDS[kind]
        self._kind_name = kind
        self._local_dirs = tuple(local_dirs)
        self._current = current  # newest version offered so far; 0 = none
        self._spare_args = model_args  # the next spare is built with these
        self._spare: Any | None = None  # a network nobody uses, for the next version to load into
        self._newest: tuple[str, float, float | None, float] | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closed = threading.Event()
        self.refused: list[dict] = []
        self._thread = threading.Thread(target=self._work, name=f"weights-{kind}", daemon=True)
        self._thread.start()
        self._sub = declare_advanced_subscriber(
            session, self._kind.announce_key, self._on_announce,
            history=HistoryConfig(detect_late_publishers=True, max_samples=1),
        )

    def close(self) -> None:
        """Undeclare the subscriber and join the worker."""
        self._sub.undeclare()
        self._closed.set()
        self._wake.set()
        self._thread.join(10.0)

    def _on_announce(self, sample: zenoh.Sample) -> None:
        # a zenoh thread: store the newest and wake the worker, nothing else
        with self._lock:
            self._newest = (sample.payload.to_string(), time.monotonic(), sent_unix_s(sample), time.time())
        self._wake.set()

    def _work(self) -> None:
        while not self._closed.is_set():
            if self._spare is None and self._spare_args is not None:
                self._spare = self._build_spare()
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                newest, self._newest = self._newest, None
            if newest is not None and not self._closed.is_set():
                self._consider(*newest)

    def _consider(self, text: str, received_s: float, sent_unix: float | None, received_unix: float) -> None:
        phases = {"transit": max(received_unix - sent_unix, 0.0)} if sent_unix is not None else {}
        phases["queued"] = time.monotonic() - received_s
        try:
            manifest = Manifest.from_json(text)
            if manifest.kind != self._kind_name or manifest.version <= self._current:
                log.info("announcement of %s v%d ignored: live is v%d", manifest.kind, manifest.version,
                         self._current)
                return
            blob, source = self._fetch_checked(manifest, phases)
            t0 = time.monotonic()
            spare, self._spare = self._spare, None  # used once: a refused load may leave it half-written
            model = load_model(blob, manifest, spare)
            t1 = time.monotonic()
            probe(model, manifest)
            phases |= {"load": t1 - t0, "probe": time.monotonic() - t1}
        except WeightsError as e:
            log.warning("%s weights refused, the current ones stay: %s", self._kind.label, e)
            self.refused.append({"error": str(e), "unix_s": round(time.time(), 3)})
            return
        self._current, self._spare_args = manifest.version, manifest.model_args
        self._offer(model, manifest, Arrival(received_s, source, {k: round(v, 4) for k, v in phases.items()}))

    def _build_spare(self) -> Any | None:
        try:
            return build(self._kind_name, self._spare_args).to(memory_format=NETS[self._kind_name].live_layout)
        except WeightsError as e:  # the next version brings its own args
            log.info("no spare %s built: %s", self._kind.label, e)
            self._spare_args = None
            return None

    def _fetch_checked(self, manifest: Manifest, phases: dict[str, float]) -> tuple[bytes, str]:
        """Checked bytes and where they came from: a local file if one matches the manifest, else the bus."""
        name = f"{self._kind.prefix}{manifest.version:06d}.safetensors"
        for path in (d / name for d in self._local_dirs):
            t0 = time.monotonic()
            try:
                blob = path.read_bytes()
            except OSError:
                continue
            t1 = time.monotonic()
            try:
                check_bytes(blob, manifest, self._key)
            except WeightsError as e:  # another learner's file of that number: ask the bus
                log.info("local %s does not match the announcement (%s); fetching from the bus", path, e)
                continue
            phases |= {"fetch": t1 - t0, "check": time.monotonic() - t1}
            return blob, "file"
        t0 = time.monotonic()
        blob = self._query(manifest.version)
        t1 = time.monotonic()
        check_bytes(blob, manifest, self._key)
        phases |= {"fetch": t1 - t0, "check": time.monotonic() - t1}
        return blob, "bus"

    def _query(self, version: int) -> bytes:
        where = key(self._kind.weights_key, version=str(version))
        for reply in self._session.get(where, timeout=self._timeout_s):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            raise WeightsError(f"weights v{version}: the learner answered {reply.err.payload.to_string()!r}")
        raise WeightsError(f"weights v{version}: no learner answered on {where} within {self._timeout_s} s")
