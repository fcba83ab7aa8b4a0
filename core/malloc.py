"""Keep freed heap memory in the process instead of handing it back to the OS after every sample.

Every insert and every read moves about 0.8 MiB through fresh allocations (the codec's array copies,
LMDB's dirty pages, the payload copy). glibc trims the top of the heap as soon as more than about
twice the last large block lies free there, so each read or insert paid page faults to get that
memory back, and a read cost clearly more CPU than once the heap kept it (docs/measurements.md).
With fixed thresholds the heap keeps what it has; the process's memory stays at its peak, which for
the replay daemon and a learner's readers is a few batches of samples.
"""

from __future__ import annotations

import ctypes
import logging

log = logging.getLogger(__name__)

# mallopt(3) parameters of glibc's malloc.h
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_MMAP_MAX = -4
TRIM_THRESHOLD_BYTES = 64 << 20  # free heap top kept before trimming: a batch of 32 samples (27 MiB) and then some
MMAP_THRESHOLD_BYTES = 4 << 20  # blocks from this size up get their own mapping (a sample's largest is ~0.9 MiB)
TRAINER_TRIM_THRESHOLD_BYTES = (1 << 31) - 1  # mallopt takes an int: more than a training step frees at the top

_done = False


def keep_freed_memory() -> None:
    """Fix glibc's trim and mmap thresholds for this process (once; a no-op on other C libraries)."""
    global _done
    if _done:
        return
    _done = True
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    # Setting either threshold turns off glibc's adaptive ones, so both are set (mallopt(3), M_MMAP_THRESHOLD).
    if mallopt is None or not (mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
                               and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)):
        log.debug("mallopt unavailable or refused: heap thresholds left as they are")


def keep_large_blocks() -> None:
    """Keep every freed block in the heap, the large ones too, for a trainer (a no-op on other C libraries).

    A training step frees and reallocates its activations, tens of MiB each; as their own mappings every
    one paid its page faults again each step, a third of a CPU training step (tools/bench_train.py). The
    process keeps its peak, which for a trainer is one step's activations. Overrides `keep_freed_memory`.
    """
    global _done
    _done = True  # keep_freed_memory's lower trim threshold, set later, would hand the heap top back again
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    if mallopt is None or not (mallopt(_M_MMAP_MAX, 0) and mallopt(_M_TRIM_THRESHOLD, TRAINER_TRIM_THRESHOLD_BYTES)):
        log.debug("mallopt unavailable or refused: heap thresholds left as they are")
