"""Shared set-up for the tests of the ur backend against the loopback fake controller."""

import random
import re
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

RTDE_PORT = 30004


def ur_cell_file(tmp_path: Path, host: str = "127.0.0.1") -> Path:
    """A real-cell file for the fake controller on `host`, with a 0.3 s command deadline
    (the tests' faults must end quickly)."""
    from soma_bt.cell.cli import real_cell_config
    from soma_bt.cell.config import config_to_toml

    cfg = real_cell_config(host)
    cfg.ur.command_timeout_s = 0.3
    path = tmp_path / "cell.toml"
    path.write_text(config_to_toml(cfg), encoding="utf-8")
    return path


def parse_fake_state(reply: str) -> dict[str, str]:
    """The fake controller's `fake state` reply, key by key (q, tcp, commands, last, ...)."""
    return dict(re.findall(r"(\w+)=(\S+)", reply))


def fake_joints(fake: object) -> list[float]:
    """The fake controller's joint positions now (rad), from its `fake state` reply."""
    state = parse_fake_state(fake.dashboard("fake state"))  # type: ignore[attr-defined]
    return [float(v) for v in state["q"].split(",")]


@contextmanager
def rtde_listener() -> Iterator[tuple[str, socket.socket]]:
    """A listener on the RTDE port, where ur_rtde connects first, on a loopback address of
    its own (127.0.0.2-254, never the fakes' 127.0.0.1, so it is never busy); yields (host,
    socket). `socket.accept()` raising BlockingIOError then says nobody connected."""
    for last in random.sample(range(2, 255), 20):
        host = f"127.0.0.{last}"
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((host, RTDE_PORT))
        except OSError:
            listener.close()
            continue
        listener.listen(4)
        listener.setblocking(False)
        try:
            yield host, listener
        finally:
            listener.close()
        return
    raise RuntimeError(f"no loopback address has the RTDE port {RTDE_PORT} free")


def skip_if_ports_busy() -> None:
    """Skip the test, saying why, when the standard UR ports are taken on 127.0.0.1 (the
    unmodified ur_rtde clients talk to those alone)."""
    from soma_bt.cell.fake_ur.launcher import busy_ports

    busy = busy_ports()
    if busy:
        pytest.skip(f"standard UR ports busy on 127.0.0.1 ({', '.join(busy)}): the unmodified "
                    "ur_rtde clients only talk to 30004 / 29999 / 30003")
