"""Which samples the replay store gives up when it is full: a recent tier plus a reservoir of all history.

Continual learning must not forget old places, so a FIFO buffer will not do. The store
holds two tiers:

- the *recent* tier: the newest `recent_share` of the capacity, in insertion order, never evicted;
- the *reservoir*: the rest, a uniform sample of every sample that ever left the recent tier. Each
  sample leaving the recent tier is the k-th to do so; it is admitted with probability M / k (M the
  reservoir's size) and then replaces a uniformly chosen member, else it is evicted itself
  (Vitter's Algorithm R), so each of the k is in the reservoir with probability M / k.
- Regions are protected: a sample whose region has `region_floor` samples or fewer in the store is
  always admitted, and the victim is drawn only among members of regions that have more. Only when
  every region is at its floor does the draw fall back to all members.

Capacity is `capacity_samples`, lowered to what `capacity_bytes` holds at the current mean sample size.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

log = logging.getLogger(__name__)

_DRAWS = 64  # rejection draws before the victim search falls back to a scan of the reservoir


class Member(NamedTuple):
    """A stored sample as the policy sees it."""

    key: bytes
    region: str


class Holdings(Protocol):
    """What the policy needs from the store, inside one write transaction (store.py implements it)."""

    count: int  # samples stored
    bytes: int  # their total size
    recent_count: int  # samples in the recent tier
    graduated: int  # samples that ever left the recent tier (Algorithm R's k)

    def region_count(self, region: str) -> int: ...
    def graduate(self) -> Member: ...  # the oldest recent sample moves to the reservoir
    def random_reservoir_member(self, rng: np.random.Generator) -> Member | None: ...  # may miss: None
    def reservoir_members(self) -> Iterator[Member]: ...
    def evict(self, key: bytes) -> None: ...


@dataclass(frozen=True, slots=True)
class EvictionPolicy:
    """Keeps a store within capacity: recent tier, reservoir of history, protected regions."""

    capacity_samples: int
    capacity_bytes: int
    recent_share: float
    region_floor: int

    def capacity(self, h: Holdings) -> int:
        """Samples the store may hold now: the sample cap, or fewer where the byte cap binds first."""
        if h.count == 0:
            return self.capacity_samples
        by_bytes = int(self.capacity_bytes * h.count // max(h.bytes, 1))
        return max(1, min(self.capacity_samples, by_bytes))

    def enforce(self, h: Holdings, rng: np.random.Generator) -> None:
        """Graduate and evict until both tiers are within their sizes; call after each insert."""
        cap = self.capacity(h)
        recent_cap = int(self.recent_share * cap)
        reservoir_cap = cap - recent_cap
        while h.recent_count > recent_cap:
            g = h.graduate()
            if h.count - h.recent_count <= reservoir_cap:
                continue  # the reservoir is still filling: keep everything
            protected = h.region_count(g.region) <= self.region_floor
            admit = protected or rng.random() * h.graduated < reservoir_cap  # P = M / k
            victim = self._victim(h, rng, exclude=g.key) if admit else None
            h.evict(victim.key if victim is not None else g.key)
        while h.count > cap:  # the byte cap shrank the capacity
            victim = self._victim(h, rng, exclude=b"")
            if victim is None:
                break
            h.evict(victim.key)

    def _victim(self, h: Holdings, rng: np.random.Generator, exclude: bytes) -> Member | None:
        """A uniform draw among reservoir members of unprotected regions (else among all of them)."""
        for _ in range(_DRAWS):
            m = h.random_reservoir_member(rng)
            if m is not None and m.key != exclude and h.region_count(m.region) > self.region_floor:
                return m
        members = [m for m in h.reservoir_members() if m.key != exclude]
        eligible = [m for m in members if h.region_count(m.region) > self.region_floor]
        if not eligible:
            log.debug("all reservoir regions are at the floor (%d samples): any may go", self.region_floor)
            eligible = members
        return eligible[int(rng.integers(len(eligible)))] if eligible else None
