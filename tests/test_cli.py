"""The top-level CLI: sub-commands are wired and bad input exits 2 with one clear line."""

import signal
import subprocess
import sys

import pytest

from soma_bt.cli import main


def test_cell_init_writes_a_valid_commented_file(tmp_path, capsys):
    out = tmp_path / "cell.toml"
    assert main(["cell", "init", "-o", str(out)]) == 0
    assert out.read_text().count("# ") > 40
    assert main(["cell", "check", str(out)]) == 0
    assert main(["cell", "init", "-o", str(out)]) == 2  # refuses to overwrite


def test_cell_check_reports_key_and_reason(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[safety]\nmax_speed_mps = -1\n")
    assert main(["cell", "check", str(bad)]) == 2
    assert f"{bad}: safety.max_speed_mps: must be >= " in capsys.readouterr().out


def test_demo_refuses_bad_formation_before_anything_runs(tmp_path, capsys):
    bad = tmp_path / "f.toml"
    bad.write_text('name = "x"\nlayers = ["""\nVVQ\n"""]\n')
    assert main(["demo", "--formation", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "Q" in capsys.readouterr().out
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("command", ["demo", "perceive"])
def test_a_formation_the_cell_cannot_set_up_is_refused_before_it_is_built(tmp_path, capsys,
                                                                          command):
    big = tmp_path / "f.toml"
    big.write_text('name = "x"\ncube_size = 0.03\nlayers = ["""\nVV\nV.\n"""]\n')
    assert main([command, "--formation", str(big), "--out", str(tmp_path / "o")]) == 2
    assert "cube_size 0.03 m differs from the cell's" in capsys.readouterr().out
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv", [
    ["formation", "random", "--pieces", "3", "-o", "f.toml"],
    ["perceive", "--formation", "three-a", "--out", "o"],
    ["demo", "--formation", "three-a", "--out", "o"],
    ["estimate", "--out", "p.toml"],
])
def test_a_negative_seed_is_refused_naming_the_option(tmp_path, capsys, monkeypatch, argv):
    # numpy's generators take no negative seed: these crashed with a traceback
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as done:
        main([*argv, "--seed", "-1"])
    assert done.value.code == 2
    assert "argument --seed: must be 0 or more, got -1" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_console_script_entry_point_runs():
    proc = subprocess.run([sys.executable, "-m", "soma_bt.cli", "formation", "list"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "seven-a" in proc.stdout


def test_ctrl_c_while_the_commands_load_is_an_interrupt_not_a_traceback():
    # building the parser imports every command's module: a Ctrl-C then printed a
    # KeyboardInterrupt traceback from inside an import and died by the signal. The Ctrl-C
    # comes as soon as the first of those modules is in (Python's import-time lines say so):
    # after a fixed 0.3 s, a fast, warm machine had already listed the formations. An attempt
    # where the command still finished first says nothing, and is made again. The command
    # starts with SIGINT at its default, as from a terminal: a `make test` started in the
    # background of a shell script runs with SIGINT ignored, children inherit that, and this
    # test then saw exit 0 in every try.
    interrupted = 0
    for _ in range(5):
        proc = subprocess.Popen([sys.executable, "-X", "importtime", "-m", "soma_bt.cli",
                                 "formation", "list"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        lines = []
        for line in proc.stderr:
            lines.append(line)
            if line.rstrip().endswith("| soma_bt.demo"):      # build_parser's first import
                break
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=60)
        err = "".join(lines) + rest
        if proc.returncode == 0:
            continue                                          # done before the Ctrl-C
        interrupted += 1
        assert "Traceback" not in err, err
        assert proc.returncode == 130 and err.strip().splitlines()[-1] == "interrupted", err
    assert interrupted


def test_output_piped_into_a_reader_that_stops_early_is_no_crash():
    # `soma-bt tree show hybrid | head -1`: the reader closes the pipe before the command
    # writes; the command must end quietly, not with a BrokenPipeError traceback.
    proc = subprocess.Popen([sys.executable, "-m", "soma_bt.cli", "tree", "show", "hybrid"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    _, err = proc.communicate(timeout=60)
    assert b"Traceback" not in err and b"BrokenPipeError" not in err, err.decode()
    assert proc.returncode == 1
