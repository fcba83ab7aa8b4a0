"""Hot-swap, the fetching half: keep the newest announcement, fetch and verify it off the loop.

One watcher per version line (agent/weights/manifest.py `KINDS`): DSLP nets on `dslp/model/announce`,
world models on `dslp/world_model/announce`. The zenoh callback only stores the last few
announcements (an advanced subscriber with history, so an agent that starts late still learns the
current version). One worker thread parses them, takes the newest that parses, reads the bytes
from the learner's directory when that is local (no copy through the bus), else asks the queryable,
checks hash and signature (one hash pass), loads the bytes into a spare network it built while idle (building one is the
slowest step on a loaded machine), runs a probe inference, and offers the model with its
`Arrival` (the seconds of each step). A bad version is refused with a log line and the
current weights stay (docs/architecture.md, "Weights"). With a key the signature is checked first,
on the announcement as it came; a version must then come from the live one's lineage (its parent
the live version or a newer one). Every error of one announcement is caught, logged and counted:
the worker never dies of one.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from zenoh.ext import HistoryConfig, declare_advanced_subscriber

from agent.weights.check import NETS, Arrival, build, compare_with_live, load_model, probe
from agent.weights.manifest import KINDS, SENT_ATTACHMENT, Manifest, check_bytes
from core.errors import DslpError, WeightsError
from replay.schema import key

log = logging.getLogger(__name__)

_KEEP_REFUSED = 100  # refusals kept with their reasons; `refused_total` counts them all
_PENDING = 16  # announcements kept until the worker looks at them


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

    Networks are typed `Any` here: torch stays in the model modules (docs/architecture.md, Conventions); this
    one only passes them on.
    """

    def __init__(self, session: zenoh.Session, offer: Callable[[Any, Manifest, Arrival], None], *,
                 current: int, hmac_key: bytes | None, timeout_s: float, local_dirs: Sequence[Path] = (),
                 kind: str = "dslp", model_args: dict | None = None,
                 crops: Callable[[], Sequence[np.ndarray]] = tuple,
                 reference: Callable[[], tuple[np.ndarray, np.ndarray] | None] = lambda: None) -> None:
        """`model_args`: those of the live network, for the first spare (None: build one when a version comes);
        `crops`: recent (9, N, N) BEV crops of the live map, for the probe (agent/weights/check.py `probe`);
        `reference`: the newest DSLP input and the live trained model's SLP on it, for `compare_with_live`."""
        self._crops, self._reference = crops, reference
        self._session, self._offer, self._key, self._timeout_s = session, offer, hmac_key, timeout_s
        self._kind = KINDS[kind]
        self._kind_name = kind
        self._local_dirs = tuple(local_dirs)
        self._current = current  # newest version offered so far; 0 = none
        self._spare_args = model_args  # the next spare is built with these
        self._spare: Any | None = None  # a network nobody uses, for the next version to load into
        # announcements not yet looked at (text, received monotonic, sent unix, received unix): a few, so that
        # garbage arriving after a good one cannot push it out unseen
        self._pending: deque[tuple[str, float, float | None, float]] = deque(maxlen=_PENDING)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closed = threading.Event()
        self.refused: deque[dict] = deque(maxlen=_KEEP_REFUSED)  # the newest refusals, for status and summary
        self.refused_total = 0  # refusals ever: a flood of bad announcements must not grow the memory
        self.errors = 0  # unexpected errors the worker caught and carried on after (each also in `refused`)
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
        # a zenoh thread: store it and wake the worker, nothing else
        with self._lock:
            self._pending.append((sample.payload.to_string(), time.monotonic(), sent_unix_s(sample), time.time()))
        self._wake.set()

    def _work(self) -> None:
        while not self._closed.is_set():
            if self._spare is None and self._spare_args is not None:
                self._spare = self._build_spare()
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                pending = list(self._pending)
                self._pending.clear()
            if pending and not self._closed.is_set():
                try:
                    self._consider_newest(pending)
                except Exception as e:  # the last guard: one announcement never ends the watcher
                    self.errors += 1
                    log.exception("%s announcement failed unexpectedly; the current weights stay", self._kind.label)
                    self._refuse(f"{type(e).__name__}: {e}")

    def _consider_newest(self, pending: list[tuple[str, float, float | None, float]]) -> None:
        """Parse every pending announcement (the signature first, then the typed fields); consider the newest."""
        best: tuple[Manifest, float, float | None, float] | None = None
        for text, *times in pending:
            try:
                manifest = Manifest.from_json(text, self._key)
            except WeightsError as e:
                log.warning("%s announcement refused: %s", self._kind.label, e)
                self._refuse(str(e))
                continue
            if best is None or manifest.version > best[0].version:
                best = (manifest, *times)
        if best is not None:
            self._consider(*best)

    def _consider(self, manifest: Manifest, received_s: float, sent_unix: float | None, received_unix: float) -> None:
        phases = {"transit": max(received_unix - sent_unix, 0.0)} if sent_unix is not None else {}
        phases["queued"] = time.monotonic() - received_s
        try:
            if manifest.kind != self._kind_name or manifest.version <= self._current:
                log.info("announcement of %s v%d ignored: live is v%d", manifest.kind, manifest.version,
                         self._current)
                return
            if self._current and (manifest.parent is None or manifest.parent < self._current):
                raise WeightsError(f"v{manifest.version} descends from v{manifest.parent}, not from the live "
                                   f"v{self._current}: another lineage")
            blob, source = self._fetch_checked(manifest, phases)
            t0 = time.monotonic()
            spare, self._spare = self._spare, None  # used once: a refused load may leave it half-written
            model = load_model(blob, manifest, spare)
            t1 = time.monotonic()
            probe(model, manifest, list(self._crops()))
            compare_with_live(model, manifest, self._reference())
            phases |= {"load": t1 - t0, "probe": time.monotonic() - t1}
        except (DslpError, zenoh.ZError, RuntimeError, OSError, ValueError) as e:  # torch's load errors too
            log.warning("%s weights refused, the current ones stay: %s", self._kind.label, e)
            self._refuse(str(e))
            return
        self._current, self._spare_args = manifest.version, manifest.model_args
        self._offer(model, manifest, Arrival(received_s, source, {k: round(v, 4) for k, v in phases.items()}))

    def _refuse(self, why: str) -> None:
        self.refused.append({"error": why, "unix_s": round(time.time(), 3)})
        self.refused_total += 1

    def _build_spare(self) -> Any | None:
        try:
            return build(self._kind_name, self._spare_args).to(memory_format=NETS[self._kind_name].live_layout)
        except (WeightsError, RuntimeError) as e:  # the next version brings its own args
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
