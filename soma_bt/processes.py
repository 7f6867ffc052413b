"""Child processes started by soma_bt (rollout workers, benchmark workers)."""

from __future__ import annotations

import os
import sys
import threading
import time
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


def exit_with_parent(poll_s: float = 0.5) -> None:
    """End this process within `poll_s` of its parent's end (a thread watches the parent pid).
    For a child whose parent may be killed outright (SIGKILL, the OOM killer) and whose work
    is worthless without it: a benchmark worker left running its run to the end under init,
    where a rerun started at once could run the same run twice, in parallel. (The ur_rtde link
    and the fake controller watch their parent in their own loops, to shut down cleanly.)"""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
