"""Shared set-up for the tests of the ur backend against the loopback fake controller."""

import re
from pathlib import Path


def ur_cell_file(tmp_path: Path) -> Path:
    """A real-cell file for the fake controller on 127.0.0.1, with a 0.3 s command deadline
    (the tests' faults must end quickly)."""
    from soma_bt.cell.cli import real_cell_config
    from soma_bt.cell.config import config_to_toml

    cfg = real_cell_config("127.0.0.1")
    cfg.ur.command_timeout_s = 0.3
    path = tmp_path / "cell.toml"
    path.write_text(config_to_toml(cfg), encoding="utf-8")
    return path


def parse_fake_state(reply: str) -> dict[str, str]:
    """The fake controller's `fake state` reply, key by key (q, tcp, commands, last, ...)."""
    return dict(re.findall(r"(\w+)=(\S+)", reply))
