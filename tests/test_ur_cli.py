"""`soma-bt cell init --backend ur`, `cell check --backend ur` and `run --backend ur` refusing
a bad cell file before anything connects."""

from __future__ import annotations

import re

import pytest
from test_ur_helpers import rtde_listener

from soma_bt.cell.cli import REAL_MAX_JOINT_TCP_SPEED_MPS, REAL_MAX_STRIKE_SPEED_MPS
from soma_bt.cell.config import CellConfig, load_cell_config
from soma_bt.cell.ur.backend import ur_config_problems
from soma_bt.cli import main


def test_init_writes_a_commented_real_cell_file(tmp_path, capsys):
    path = tmp_path / "real.toml"
    assert main(["cell", "init", "--backend", "ur", "--robot-host", "10.20.30.40",
                 "-o", str(path)]) == 0
    text = path.read_text()
    lines = text.splitlines()
    keys = [i for i, line in enumerate(lines) if re.match(r"^\w+ = ", line)]
    assert len(keys) > 50
    assert all(lines[i - 1].startswith("# ") for i in keys)        # every key commented
    assert "REAL cell" in lines[0]
    cfg = load_cell_config(path)
    assert cfg.ur.robot_host == "10.20.30.40"
    assert cfg.safety.max_strike_speed_mps == REAL_MAX_STRIKE_SPEED_MPS
    assert cfg.safety.max_strike_speed_mps < CellConfig().safety.max_strike_speed_mps
    assert cfg.safety.max_joint_tcp_speed_mps == REAL_MAX_JOINT_TCP_SPEED_MPS
    assert cfg.safety.max_joint_tcp_speed_mps == cfg.safety.max_speed_mps
    assert ur_config_problems(cfg) == []
    assert main(["cell", "check", "--backend", "ur", str(path)]) == 0
    assert main(["cell", "init", "--backend", "ur", "--robot-host", "h", "-o",
                 str(path)]) == 2                                  # exists, no --force
    capsys.readouterr()


@pytest.mark.parametrize("argv, message", [
    (["cell", "init", "--backend", "ur"], "--robot-host HOST is required"),
    (["cell", "init", "--backend", "ur", "--robot-host", "no host!"], "ur.robot_host"),
    (["cell", "init", "--robot-host", "10.0.0.1"], "needs --backend ur"),
])
def test_init_refuses_bad_arguments(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_check_backend_ur_adds_the_real_cell_checks(tmp_path, capsys):
    path = tmp_path / "c.toml"
    path.write_text('[ur]\nrobot_host = "127.0.0.1"\nconnect_timeout_s = 0.5\n')
    assert main(["cell", "check", str(path)]) == 0
    assert main(["cell", "check", "--backend", "ur", str(path)]) == 2
    assert f"{path}: ur.connect_timeout_s: must be >= 1.0 s" in capsys.readouterr().out


@pytest.mark.parametrize("body, key", [
    ('[ur]\nrobot_host = "127.0.0.1"\nconnect_timeout_s = 0.5\n', "ur.connect_timeout_s"),
    ('[ur]\nrobot_host = "not a host"\n', "ur.robot_host"),
    ('[ur]\nrobot_host = "127.0.0.1"\n[safety]\nmax_strike_speed_mps = 9.0\n',
     "safety.max_strike_speed_mps"),
    ('[ur]\nrobot_host = "127.0.0.1"\nwatchdog = 1\n', "ur.watchdog"),
])
def test_run_refuses_a_bad_cell_file_before_connecting(tmp_path, capsys, body, key):
    path = tmp_path / "bad.toml"
    with rtde_listener() as (host, listener):
        path.write_text(body.replace("127.0.0.1", host))
        code = main(["run", "--backend", "ur", "--cell", str(path), "--no-recording", "--quiet",
                     "--summary", str(tmp_path / "s.json"), "--hsv", "builtin"])
        with pytest.raises(BlockingIOError):
            listener.accept()                                      # nobody connected
    err = capsys.readouterr().err
    assert code == 2 and f"{path}: {key}" in err
    assert len(err.strip().splitlines()) == 1                       # one clear line
    assert not (tmp_path / "s.json").exists()
