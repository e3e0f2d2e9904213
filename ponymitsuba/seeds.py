"""Seeds derived from a run's seed, for the trainer and the fit.

Two derivations, each fixed because results on a fixed seed depend on it:

* `derive_seed(*parts)`: a hash of the parts, for the trainer's streams (data order, the loader,
  the renderer per step and rank): streams named by strings never collide.
* `numbered_seed(seed, stream)`: ``seed * 100003 + stream``, the fit's renderer seeds (its
  numbered streams are `ponymitsuba.train.fit.schedule.SeedStream`). Streams of one seed are
  distinct numbers, but a stream k of seed s and stream k + 100003 of seed s - 1 coincide, and
  the fit's step counter runs through the same numbers as its named streams.
"""

from __future__ import annotations

import hashlib

__all__ = ["derive_seed", "numbered_seed"]

_STRIDE = 100003  # a prime, larger than any stream number the fit uses


def derive_seed(*parts) -> int:
    """A 31-bit seed that is a fixed function of `parts` (stable across processes and Python runs)."""
    digest = hashlib.blake2b(repr(parts).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & 0x7FFFFFFF


def numbered_seed(seed: int, stream: int) -> int:
    """The seed of numbered stream `stream` of the run seeded `seed`: ``seed * 100003 + stream``."""
    return int(seed) * _STRIDE + int(stream)
