"""The counter-based RNG of docs/tracker-kernel.md in NumPy (uint32, wrapping arithmetic)."""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint32(0x9E3779B9)
_PARTICLE_MUL = np.uint32(0x85EBCA6B)
_NORMAL_SCALE = np.float32(float.fromhex("0x1.bb688cp-8"))  # 1/sqrt(21845)
_UNIFORM_SCALE = np.float32(2.0**-24)


def mix32(x):
    x = np.asarray(x, dtype=np.uint32)
    with np.errstate(over="ignore"):
        x = x ^ (x >> np.uint32(16))
        x = x * np.uint32(0x7FEB352D)
        x = x ^ (x >> np.uint32(15))
        x = x * np.uint32(0x846CA68B)
        x = x ^ (x >> np.uint32(16))
    return x


def frame_key(seed: int, frame: int) -> np.uint32:
    return mix32(mix32(np.uint32(seed & 0xFFFFFFFF) ^ _GOLDEN) ^ np.uint32(frame & 0xFFFFFFFF))


def particle_key(fkey, g):
    with np.errstate(over="ignore"):
        return mix32(np.uint32(fkey) ^ (np.asarray(g, dtype=np.uint32) * _PARTICLE_MUL))


def draw(pkey, k: int):
    with np.errstate(over="ignore"):
        return mix32(np.asarray(pkey, dtype=np.uint32) + np.uint32(k) * _GOLDEN)


def uniform(h):
    return (np.asarray(h, dtype=np.uint32) >> np.uint32(8)).astype(np.float32) * _UNIFORM_SCALE


def normal(h):
    h = np.asarray(h, dtype=np.uint32)
    b = (h & 0xFF) + ((h >> 8) & 0xFF) + ((h >> 16) & 0xFF) + (h >> 24)
    return (b.astype(np.int32) - 510).astype(np.float32) * _NORMAL_SCALE
