"""Hot-swap, the fetching half: keep the newest announcement, fetch and verify it off the loop (STYLE.md).

The zenoh callback on `dslp/model/announce` only stores the newest announcement (an advanced
subscriber with history, so an agent that starts late still learns the current version). One
worker thread parses it, reads the bytes from the learner's directory when it is local, else asks
the queryable `dslp/model/weights/<version>`, verifies them (agent/weights_check.py) and offers
the model to the inference thread, which swaps it between two inferences. A bad version is
refused with a log line and the current weights stay.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import zenoh
from zenoh.ext import HistoryConfig, declare_advanced_subscriber

from agent.inference import LiveModel, live_model
from agent.weights_check import Manifest, verify
from replay.errors import WeightsError
from replay.schema import MODEL_ANNOUNCE, MODEL_WEIGHTS, key

log = logging.getLogger(__name__)


def hmac_key_from_env(name: str) -> bytes | None:
    """The weights HMAC key from the environment variable `name`, or None when it is unset or empty."""
    value = os.environ.get(name, "")
    return value.encode() if value else None


class WeightsWatcher:
    """Verb: `close`. Verified versions go to `offer(model, announced_monotonic_s)`."""

    def __init__(self, session: zenoh.Session, offer: Callable[[LiveModel, float], None], *,
                 current: int, hmac_key: bytes | None, timeout_s: float, local_dir: Path | None = None) -> None:
        self._session, self._offer, self._key, self._timeout_s = session, offer, hmac_key, timeout_s
        self._local_dir = local_dir
        self._current = current  # newest version offered so far; 0 = none
        self._newest: tuple[str, float] | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closed = threading.Event()
        self.refused: list[dict] = []
        self._thread = threading.Thread(target=self._work, name="weights", daemon=True)
        self._thread.start()
        self._sub = declare_advanced_subscriber(
            session, MODEL_ANNOUNCE, self._on_announce,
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
            self._newest = (sample.payload.to_string(), time.monotonic())
        self._wake.set()

    def _work(self) -> None:
        while not self._closed.is_set():
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                newest, self._newest = self._newest, None
            if newest is not None and not self._closed.is_set():
                self._consider(*newest)

    def _consider(self, text: str, announced_s: float) -> None:
        try:
            manifest = Manifest.from_json(text)
            if manifest.kind != "dslp" or manifest.version <= self._current:
                log.info("announcement of %s v%d ignored: live is v%d", manifest.kind, manifest.version,
                         self._current)
                return
            model = verify(self._fetch(manifest.version), manifest, hmac_key=self._key)
        except WeightsError as e:
            log.warning("weights refused, the current ones stay: %s", e)
            self.refused.append({"error": str(e), "unix_s": round(time.time(), 3)})
            return
        self._current = manifest.version
        self._offer(live_model(model, manifest), announced_s)

    def _fetch(self, version: int) -> bytes:
        if self._local_dir is not None:
            path = self._local_dir / f"v{version:06d}.safetensors"
            if path.is_file():
                return path.read_bytes()
        for reply in self._session.get(key(MODEL_WEIGHTS, version=str(version)), timeout=self._timeout_s):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            raise WeightsError(f"weights v{version}: the learner answered {reply.err.payload.to_string()!r}")
        raise WeightsError(f"weights v{version}: no learner answered on {key(MODEL_WEIGHTS, version=str(version))} "
                           f"within {self._timeout_s} s")
