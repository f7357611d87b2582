"""The counter-based RNG of docs/tracker-kernel.md as Warp functions (uint32 arithmetic wraps,
as in C). Imports warp: colloc/tracker/warp.py loads it only through ``kernels()``.

A ``wp.func`` is compiled into the module of each kernel that calls it, under that module's
options (warp_kernels.py sets ``fuse_fp=False``); this module sets the same options so that a
kernel defined here would round the same way.
"""

from colloc.tracker.warp import import_warp

wp = import_warp()
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

GOLDEN = wp.constant(wp.uint32(0x9E3779B9))
PARTICLE_MUL = wp.constant(wp.uint32(0x85EBCA6B))
MIX_1 = wp.constant(wp.uint32(0x7FEB352D))
MIX_2 = wp.constant(wp.uint32(0x846CA68B))
NORMAL_SCALE = wp.constant(wp.float32(float.fromhex("0x1.bb688cp-8")))  # 1/sqrt(21845)
UNIFORM_SCALE = wp.constant(wp.float32(2.0**-24))


@wp.func
def mix32(x: wp.uint32):
    x = x ^ (x >> wp.uint32(16))
    x = x * MIX_1
    x = x ^ (x >> wp.uint32(15))
    x = x * MIX_2
    x = x ^ (x >> wp.uint32(16))
    return x


@wp.func
def frame_key(seed: wp.uint32, frame: wp.uint32):
    return mix32(mix32(seed ^ GOLDEN) ^ frame)


@wp.func
def particle_key(fkey: wp.uint32, g: wp.uint32):
    return mix32(fkey ^ (g * PARTICLE_MUL))


@wp.func
def draw(pkey: wp.uint32, k: wp.uint32):
    return mix32(pkey + k * GOLDEN)


@wp.func
def uniform(h: wp.uint32):
    return wp.float32(h >> wp.uint32(8)) * UNIFORM_SCALE


@wp.func
def normal(h: wp.uint32):
    # Irwin-Hall over the four bytes: exact in integers.
    b = (h & wp.uint32(0xFF)) + ((h >> wp.uint32(8)) & wp.uint32(0xFF))
    b = b + ((h >> wp.uint32(16)) & wp.uint32(0xFF)) + (h >> wp.uint32(24))
    return wp.float32(wp.int32(b) - 510) * NORMAL_SCALE
