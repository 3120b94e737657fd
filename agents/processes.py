"""Worker processes that die with their parent.

A process killed by ``SIGKILL`` runs no cleanup, so its evaluation-pool or ``SubprocVecEnv``
workers would live on as orphans (and with them multiprocessing's resource tracker, which
exits only when every process holding its pipe is gone). :func:`die_with_parent` runs first
in each worker: on Linux it asks the kernel for ``SIGKILL`` when the parent dies
(``prctl(PR_SET_PDEATHSIG)``), elsewhere a daemon thread polls ``os.getppid()`` and exits
the worker when the parent has changed (the orphan was re-parented).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

#: ``PR_SET_PDEATHSIG`` from ``<linux/prctl.h>``.
PR_SET_PDEATHSIG = 1
#: Seconds between two parent checks of the portable fallback.
POLL_INTERVAL_S = 0.5


def die_with_parent(parent_pid: int) -> str:
    """Make the calling process exit when process ``parent_pid`` (its parent) dies.

    Returns the mechanism used: ``"prctl"`` (Linux), ``"poll"`` (the fallback thread) or
    ``"none"`` when the caller *is* ``parent_pid`` (an in-process env, nothing to do). If
    the parent is already gone when this runs, the process exits at once (code 1).
    """
    if os.getpid() == parent_pid:
        return "none"
    if os.getppid() != parent_pid:
        os._exit(1)
    if sys.platform.startswith("linux") and _prctl_pdeathsig():
        # the parent may have died between the check above and prctl: check again
        if os.getppid() != parent_pid:
            os._exit(1)
        return "prctl"
    threading.Thread(target=_poll_parent, args=(parent_pid,), name="die-with-parent", daemon=True).start()
    return "poll"


def _prctl_pdeathsig() -> bool:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _poll_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(POLL_INTERVAL_S)
    os._exit(1)


def pool_worker_init(parent_pid: int) -> None:
    """``multiprocessing.Pool`` initializer: die with the parent, leave Ctrl-C to the parent.

    A terminal's Ctrl-C reaches the whole process group; the parent alone handles it
    (writes the partial summary, then ends the workers), so workers ignore ``SIGINT``.
    """
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def warmup_kernels() -> None:
    """Compile (or load from numba's on-disk cache) the kernels an episode runs, here, before
    workers start: the shield's solver (:func:`safety.solver.warmup`), the joint-space shield's
    kernels (``safety._arm_kernels``) and the env's arm ground truth
    (``occlusion_ibvs_env._arm_kernels``), by one ``prcbc_robust`` step of ``OcclusionIBVS-v0``
    in joint space, and the env's compiled step (``occlusion_ibvs_env._vector_kernels``, the
    default ``step_backend`` of twist mode) by one plain step. Without it, every worker of a
    fresh checkout compiles the same kernels at the same time (each a minute or more on a
    loaded 2-core machine); with a warm cache it costs about a second."""
    import gymnasium as gym
    import numpy as np

    import occlusion_ibvs_env  # noqa: F401  (registers the scenes)
    from safety import PrCBCSafetyWrapper
    from safety.solver import warmup

    warmup()
    env = PrCBCSafetyWrapper(gym.make("OcclusionIBVS-v0", action_space="joint_velocity"), mode="prcbc_robust",
                             space="joint")
    plain = gym.make("OcclusionIBVS-v0")
    try:
        for e in (env, plain):
            e.reset(seed=0)
            e.step(np.zeros(6, np.float32))
    finally:
        env.close()
        plain.close()
