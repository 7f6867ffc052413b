"""The safety envelope refuses out-of-envelope motions, naming the limit."""

import numpy as np
import pytest

from soma_bt.cell.config import CellConfig
from soma_bt.cell.safety import SafetyEnvelope, SafetyError

ENV = SafetyEnvelope.from_config(CellConfig())
INSIDE = [np.array([0.0, 0.4, 0.1]), np.array([0.1, 0.5, 0.05])]


def test_a_move_inside_the_envelope_passes():
    ENV.check_move(INSIDE, 0.2, 1.0)
    ENV.check_strike(INSIDE, 1.2, 8.0)


@pytest.mark.parametrize("call, limit", [
    (lambda: ENV.check_move(INSIDE, 0.8, 1.0), "max_speed_mps"),
    (lambda: ENV.check_move(INSIDE, 0.2, 9.0), "max_accel_mps2"),
    (lambda: ENV.check_move(INSIDE, 0.0, 1.0), "max_speed_mps"),
    (lambda: ENV.check_move(INSIDE, float("nan"), 1.0), "max_speed_mps"),
    (lambda: ENV.check_strike(INSIDE, 2.0, 8.0), "max_strike_speed_mps"),
    (lambda: ENV.check_strike(INSIDE, 1.0, 80.0), "max_strike_accel_mps2"),
    (lambda: ENV.check_move([np.array([0.0, 0.4, -0.01])], 0.1, 1.0), "tcp_box"),
    (lambda: ENV.check_move([np.array([2.0, 0.4, 0.1])], 0.1, 1.0), "tcp_box"),
    (lambda: ENV.check_move([np.array([np.nan, 0.4, 0.1])], 0.1, 1.0), "tcp_box"),
])
def test_out_of_envelope_is_refused(call, limit):
    with pytest.raises(SafetyError) as err:
        call()
    assert err.value.limit == limit
    assert limit in str(err.value)
