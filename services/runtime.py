"""Process set-up shared by the long-lived processes (API, worker) and ``handeye train``."""

from __future__ import annotations

import gc


def freeze_start_up_heap() -> None:
    """Put everything made so far (modules, torch, MuJoCo, an app) out of the cyclic garbage
    collector's sight, for good: it lives as long as the process, and a full collection then walks
    only what the work makes.

    Unfrozen, each full collection walked all of it, about 200 ms with the GIL held. Under load on
    the API that was /predict's p99 (296 ms against a p90 of 96 ms; frozen, 96 ms); in a 3-D job
    that trains in 5 s, one such pass was 4 % of its time. Garbage is collected first, so that
    none is kept for good. ``gc.unfreeze()`` undoes it (the tests start many apps in one process).
    """
    gc.collect()
    gc.freeze()
