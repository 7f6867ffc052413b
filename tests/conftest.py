"""Suite-wide set-up: every test runs with Rerun logging on. `RERUN=off` in the caller's
environment silently turns recordings off, and the tests that read recordings back would then
fail for a reason that is not theirs."""

import pytest


@pytest.fixture(autouse=True)
def rerun_on(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("RERUN", raising=False)
