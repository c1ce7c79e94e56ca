"""Random streams and ids derived from (seed, object, stage), never from worker order.

Every random draw in a build comes from `stage_rng(seed, object_id, stage)`, so the content of
a dataset depends on its seed and config alone, not on the number of workers or on which object
finishes first. Ids are 63-bit hashes of their parents, unique across a dataset.
"""

from __future__ import annotations

import hashlib

import numpy as np


def _digest(*parts: object) -> bytes:
    text = "/".join(str(p) for p in parts)
    return hashlib.sha256(text.encode()).digest()


def derive_id(*parts: object) -> int:
    """A positive int64 id from its parents, e.g. derive_id("pose", object_id, 3)."""
    return int.from_bytes(_digest(*parts)[:8], "little") & 0x7FFF_FFFF_FFFF_FFFF


def stage_rng(seed: int, object_id: int, stage: str) -> np.random.Generator:
    """The generator for one pipeline stage of one object."""
    words = np.frombuffer(_digest(seed, object_id, stage)[:16], dtype=np.uint32)
    return np.random.default_rng(np.random.SeedSequence(words.tolist()))
