"""Child processes started by soma_bt (rollout workers, benchmark workers)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def main_script_hidden() -> Iterator[None]:
    """Processes started in the block do not import the caller's main script.

    multiprocessing's forkserver and spawn children import the parent's `__main__` (its file,
    or the module run with `-m`) before they run their target. A script without the
    `if __name__ == "__main__":` guard would then run its whole task again in every child: a
    Python tree built around the singulation subtree ran four times for one, and on the real
    cell each copy would connect to the robot. soma_bt's children run soma_bt code only
    (targets and arguments are pickled by reference to soma_bt modules), so they need none of
    it: while the block runs, `__main__` shows multiprocessing neither a file nor a spec."""
    main = sys.modules.get("__main__")
    if main is None:
        yield
        return
    saved = {k: main.__dict__[k] for k in ("__file__", "__spec__") if k in main.__dict__}
    main.__dict__.pop("__file__", None)
    main.__dict__["__spec__"] = None
    try:
        yield
    finally:
        main.__dict__.pop("__spec__", None)
        main.__dict__.update(saved)
