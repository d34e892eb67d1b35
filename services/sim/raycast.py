"""Batched LiDAR ray casts in pybullet (the beam patterns and presets are ``aerotwin.core.lidar``).

Ray casts go to ``rayTestBatch`` in chunks of at most 16,383 rays: pybullet silently returns nothing
for a numpy batch of exactly 16,384 (measured with pybullet 3.2.7). Misses are dropped.
"""

from __future__ import annotations

import gc
from dataclasses import dataclass
from operator import itemgetter

import numpy as np

MAX_RAYS_PER_BATCH = 16_383
_FRACTION = itemgetter(2)  # rayTestBatch result: (body, link, hit fraction, position, normal)


@dataclass
class RayCaster:
    """Batched ray casts against one pybullet client (each sim has its own DIRECT client)."""

    client: int
    num_threads: int = 1

    def cast(self, origins: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """Hit fraction along each ray in [0, 1]; 1.0 (exactly) for a miss. origins/ends (N, 3)."""
        import pybullet as p

        n = len(ends)
        frac = np.empty(n)
        if origins.shape != ends.shape:  # one origin for every ray
            full = np.empty_like(ends)
            full[:] = origins
            origins = full
        # pybullet answers with a tuple of tuples per ray (~10 objects each), freed right after reading
        # the hit fraction; letting the cyclic GC scan them costs more than the cast for large batches.
        gc_was_on = gc.isenabled()
        gc.disable()
        try:
            for s in range(0, n, MAX_RAYS_PER_BATCH):
                e = min(n, s + MAX_RAYS_PER_BATCH)
                res = p.rayTestBatch(origins[s:e], ends[s:e], numThreads=self.num_threads, physicsClientId=self.client)
                if len(res) != e - s:  # pybullet's silent failure mode: never let it pass as "all misses"
                    raise RuntimeError(f"rayTestBatch returned {len(res)} results for {e - s} rays")
                frac[s:e] = np.fromiter(map(_FRACTION, res), float, e - s)  # a miss has fraction 1.0
                del res
        finally:
            if gc_was_on:
                gc.enable()
        return frac
