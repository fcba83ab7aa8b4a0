"""Publishing weights versions on the bus: an announcement, and the bytes on request (docs/architecture.md, Contracts).

One publisher per version line (agent/weights/manifest.py `KINDS`): DSLP nets on `dslp/model/announce`
and `dslp/model/weights/<version>`, world models on `dslp/world_model/announce` and
`dslp/world_model/weights/<version>`. The announcement carries the manifest as JSON
through an advanced publisher that caches the newest one, so an agent that starts later still
learns the current version (docs/libraries.md §1), and the learner's wall clock at the put as its
attachment, so the agent can time the transit. The queryable answers with the
safetensors bytes. `dslp/alive/learner/<zid>` is a liveliness token, declared by the DSLP
publisher: an agent that sees none starts its own learner, and one that sees it go (a crash,
`kill -9`) says so in its status.
"""

from __future__ import annotations

import logging
import time

import zenoh
from zenoh.ext import CacheConfig, declare_advanced_publisher

from agent.weights.manifest import KINDS, SENT_ATTACHMENT, Manifest
from core.errors import WeightsError
from learner.weights import WeightsDir
from replay.schema import LEARNER_ALIVE, key

log = logging.getLogger(__name__)


class WeightsPublisher:
    """Announces versions of one weights directory (one version line) and serves their bytes."""

    def __init__(self, session: zenoh.Session, weights: WeightsDir, *, alive: bool = True) -> None:
        """`alive`: declare the learner's liveliness token (one per learner: its DSLP publisher's)."""
        self._weights = weights
        kind = KINDS[weights.kind]
        self._announce = declare_advanced_publisher(session, kind.announce_key, cache=CacheConfig(max_samples=1),
                                                    publisher_detection=True)
        self._queryable = session.declare_queryable(key(kind.weights_key, version="*"), self._on_query, complete=True)
        self._token = (session.liveliness().declare_token(key(LEARNER_ALIVE, zid=str(session.zid())))
                       if alive else None)  # last: up = ready

    def announce(self, manifest: Manifest) -> None:
        """Tell every agent that `manifest.version` is live."""
        self._announce.put(manifest.to_json(), encoding=zenoh.Encoding.APPLICATION_JSON,
                           attachment=f"{SENT_ATTACHMENT}{time.time():.6f}")
        log.info("announced %s weights v%d", self._weights.kind, manifest.version)

    def close(self) -> None:
        """Undeclare the token, the publisher and the queryable."""
        if self._token is not None:
            self._token.undeclare()
        self._queryable.undeclare()
        self._announce.undeclare()

    def _on_query(self, query: zenoh.Query) -> None:
        # runs on a zenoh thread: read the file and reply, nothing else
        name = str(query.key_expr).rsplit("/", 1)[-1]
        try:
            query.reply(query.key_expr, self._weights.read_bytes(int(name)))
        except (ValueError, WeightsError) as e:
            query.reply_err(f"no weights version {name!r}: {e}")
