"""An ordered map over forked worker processes, for the searches `trfcd train` runs after the optimiser.

The function is inherited by the forked workers, not pickled, so it may close over large recorded runs; only the
items and the results cross the process boundary (multiprocessing's own pipe between this process and its
children). The results come back in the items' order, so a search gives the same answer with any worker count.
Training-side only: the daemon never forks.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterable
from typing import Any

_TASK: Callable[[Any], Any] | None = None


def _call(item: Any) -> Any:
    assert _TASK is not None
    return _TASK(item)


def fork_map(
    fn: Callable[[Any], Any], items: Iterable[Any], workers: int = 1, progress: str | None = None
) -> list[Any]:
    """[fn(item) for item in items], over `workers` forked processes when there is more than one item.

    progress: a tqdm description for a progress bar (None: no bar).
    """
    from tqdm import tqdm

    global _TASK
    todo = list(items)
    bar = dict(desc=progress, total=len(todo), disable=progress is None, leave=False)
    if workers <= 1 or len(todo) < 2:
        return [fn(item) for item in tqdm(todo, **bar)]
    _TASK = fn
    try:
        with mp.get_context("fork").Pool(min(workers, len(todo))) as pool:
            return list(tqdm(pool.imap(_call, todo), **bar))
    finally:
        _TASK = None
