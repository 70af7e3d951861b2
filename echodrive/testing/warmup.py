"""Compile the simulator's kernels once, before a test session starts processes.

numba compiles a kernel on first use and caches it on disk. A test that
starts ``echodrive emulate`` or ``echodrive train`` as a child process waits
a bounded time for it, and on a cold cache the child would spend that time
compiling. Compiling in the test process first fills the cache every child
then loads. ``ECHODRIVE_TEST_WARMUP=0`` skips it, for a quick run of tests
that start no such child.
"""

from __future__ import annotations

import os
import sys
import time

__all__ = ["warm_sim_kernels"]

_done = False


def warm_sim_kernels() -> float:
    """Run each compiled entry point of the simulator once; returns the seconds it took."""
    global _done
    if _done or os.environ.get("ECHODRIVE_TEST_WARMUP") == "0":
        return 0.0
    start = time.monotonic()
    print(
        "echodrive: loading the simulator's compiled kernels "
        "(compiled once and cached; a cold cache takes minutes)",
        file=sys.stderr,
        flush=True,
    )
    import numpy as np

    from echodrive.sim import UrbanEnv, UrbanVectorEnv

    env = UrbanEnv(max_steps=3)
    env.reset(seed=0)
    env.step(0)
    env.step_twist(0.0, 1.0)
    env.world.place_ego(0, *env.world.ego[0])
    env.close()
    # Below 16 environments the vector env runs the serial driver, from 16 the parallel one.
    for n, mode in ((2, "next_step"), (16, "same_step")):
        vec = UrbanVectorEnv(n, max_steps=2, autoreset_mode=mode)
        vec.reset(seed=0)
        for _ in range(3):
            vec.step(np.zeros(n, dtype=np.int64))
        vec.reset()
        vec.close()
    _done = True
    return time.monotonic() - start
