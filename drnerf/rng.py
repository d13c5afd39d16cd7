"""Random numbers from (key, stream) without recompiling kernels.

Every random number of a training run is a pure function of ``(seed, step, stream, lane)``:
:func:`step_key` hashes (seed, step) to a key, and :func:`uniform` / :func:`uniform_index` draw
one number per lane from a PCG32 seeded by TEA(hash(key, stream), lane) (Mitsuba's
independent-sampler seeding). The key enters kernels through ``dr.opaque``, so a new key reuses
the compiled kernels, and a resumed run draws exactly the numbers of an uninterrupted one:
there is no generator state to save.
"""
from __future__ import annotations

_MASK64 = (1 << 64) - 1


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


def step_key(seed: int, step: int) -> int:
    """A 32-bit random key for training step ``step`` of a run with ``seed``."""
    return _splitmix64((int(seed) << 32) ^ int(step)) & 0xFFFFFFFF


def sub_key(key: int, k: int) -> int:
    """A 32-bit key for part ``k`` of what ``key`` draws (a step's chunks of rays)."""
    return _splitmix64((int(key) << 32) ^ (int(k) + 1)) & 0xFFFFFFFF


def uniform(key: int, n: int, stream: int):
    """``mi.Float[n]`` of uniform numbers in [0, 1) for ``(key, stream)``."""
    return _pcg(key, n, stream).next_float32()


def uniform_index(key: int, n: int, stream: int, bound: int):
    """``mi.UInt32[n]`` uniform in {0, ..., bound - 1} for ``(key, stream)`` (exact for any
    bound < 2^32, unlike ``floor(u * bound)`` with a float32 u)."""
    return _pcg(key, n, stream).next_uint32_bounded(int(bound))


def _pcg(key: int, n: int, stream: int):
    import drjit as dr
    import mitsuba as mi

    k = _splitmix64((int(key) << 16) ^ int(stream)) & 0xFFFFFFFF
    v0, v1 = mi.sample_tea_32(dr.opaque(mi.UInt32, k), dr.arange(mi.UInt32, n))
    return mi.PCG32(n, mi.UInt64(v0), mi.UInt64(v1))
