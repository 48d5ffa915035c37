"""The Monte Carlo draws of a campaign: pure functions of the spec.

Each key draws from a stream of its own, seeded by ``(monte_carlo.seed, crc32(key))``: adding
or removing a key changes no other key's values, and the same spec draws the same values on
any machine (numpy's PCG64 is portable).
"""

from __future__ import annotations

import zlib

import numpy as np

from pumhil.offline.campaign.spec import Distribution, MonteCarlo

#: rejection rounds for a truncated normal (the spec refuses bounds holding < 1e-3 of it)
MAX_ROUNDS = 100


def key_stream(seed: int, key: str) -> np.random.Generator:
    """The random stream of one key."""
    return np.random.default_rng([seed, zlib.crc32(key.encode())])


def draw(d: Distribution, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` values of ``d``: uniform on [min, max), or normal(mean, std) kept within
    [min, max] by rejection (values outside are drawn again)."""
    if d.dist == "uniform":
        assert d.min is not None and d.max is not None  # Distribution.validate
        return rng.uniform(d.min, d.max, n)
    assert d.mean is not None and d.std is not None
    lo = -np.inf if d.min is None else d.min
    hi = np.inf if d.max is None else d.max
    out = np.empty(0)
    for _ in range(MAX_ROUNDS):
        x = rng.normal(d.mean, d.std, max(2 * (n - out.size), 16))
        out = np.concatenate([out, x[(x >= lo) & (x <= hi)]])
        if out.size >= n:
            return out[:n]
    raise RuntimeError(f"normal({d.mean}, {d.std}) within [{d.min}, {d.max}]: too few draws inside")


def draws(mc: MonteCarlo) -> list[dict[str, float]]:
    """The ``n`` samples, each ``{key: value}`` in the spec's key order."""
    cols = {key: draw(d, mc.n, key_stream(mc.seed, key)) for key, d in mc.vary.items()}
    return [{key: float(v[i]) for key, v in cols.items()} for i in range(mc.n)]


__all__ = ["draw", "draws", "key_stream"]
