"""Publishing weights versions on the bus: an announcement, and the bytes on request (DESIGN.md, Contracts).

`dslp/model/announce` carries the manifest as JSON through an advanced publisher that caches the
newest one, so an agent that starts later still learns the current version (LIBRARIES.md 1).
`dslp/model/weights/<version>` is a queryable that answers with the safetensors bytes.
`dslp/alive/learner/<zid>` is a liveliness token: an agent that sees none starts its own learner,
and one that sees it go (a crash, `kill -9`) says so in its status.
"""

from __future__ import annotations

import logging

import zenoh
from zenoh.ext import CacheConfig, declare_advanced_publisher

from learner.weights import Manifest, WeightsDir
from replay.errors import WeightsError
from replay.schema import LEARNER_ALIVE, MODEL_ANNOUNCE, MODEL_WEIGHTS, key

log = logging.getLogger(__name__)


class WeightsPublisher:
    """Announces versions of one weights directory and serves their bytes."""

    def __init__(self, session: zenoh.Session, weights: WeightsDir) -> None:
        self._weights = weights
        self._announce = declare_advanced_publisher(session, MODEL_ANNOUNCE, cache=CacheConfig(max_samples=1),
                                                    publisher_detection=True)
        self._queryable = session.declare_queryable(key(MODEL_WEIGHTS, version="*"), self._on_query, complete=True)
        self._token = session.liveliness().declare_token(key(LEARNER_ALIVE, zid=str(session.zid())))  # last: up = ready

    def announce(self, manifest: Manifest) -> None:
        """Tell every agent that `manifest.version` is live."""
        self._announce.put(manifest.to_json(), encoding=zenoh.Encoding.APPLICATION_JSON)
        log.info("announced weights v%d", manifest.version)

    def close(self) -> None:
        """Undeclare the token, the publisher and the queryable."""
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
