"""A fake UR controller for tests: a loopback subprocess that speaks enough RTDE (30004), the
dashboard server (29999), script upload (30003) and the Robotiq URCap gripper socket (63352) for
the unmodified ur_rtde clients to connect, run the ur_rtde control script's moves and report the
robot's state; it injects protective / emergency stops, dropped connections and silence.

Run it with `python -m soma_bt.cell.fake_ur` (see `--help`), or from Python with
`soma_bt.cell.fake_ur.launcher.FakeUr`.
"""
