"""The daemon's lifecycle (hil/daemon/lifecycle.py): the ros2_control states, arming, a latched fault."""
from __future__ import annotations

import cantools
import pytest

from hil.daemon.lifecycle import FaultCode, Lifecycle, State
from tests.procs import ROOT


def _active() -> Lifecycle:
    life = Lifecycle()
    life.configure()
    life.arm()
    life.activate()
    return life


def test_the_only_way_to_command_is_configure_then_activate():
    life = Lifecycle()
    assert life.state is State.UNCONFIGURED and not life.commanding
    with pytest.raises(RuntimeError, match="cannot go to active from unconfigured"):
        life.activate()
    life.configure()
    assert life.state is State.INACTIVE and not life.commanding
    life.activate()
    assert life.commanding
    with pytest.raises(RuntimeError, match="cannot go to inactive from active"):
        life.configure()  # configure is once: from unconfigured alone
    life.deactivate()
    assert life.state is State.INACTIVE and not life.commanding


def test_arming_is_for_one_start_and_only_while_inactive():
    life = Lifecycle()
    with pytest.raises(RuntimeError, match="cannot arm in unconfigured"):
        life.arm()
    life = _active()
    assert life.armed
    with pytest.raises(RuntimeError, match="cannot arm in active"):
        life.arm()
    life.deactivate()
    assert not life.armed  # every start is armed anew


def test_a_fault_latches_first_cause_wins_and_only_a_reset_leaves_it():
    life = _active()
    assert life.fault(1.5, FaultCode.STALE_ENCODER, "no EncoderPosition frame arrived for 51.0 ms")
    assert not life.fault(1.6, FaultCode.TRACKING_ERROR, "later")   # latched: not recorded
    assert life.state is State.FAULT and not life.commanding and not life.armed
    assert life.fault_code is FaultCode.STALE_ENCODER
    assert [f.as_dict() for f in life.faults] == [
        {"t_s": 1.5, "code": "stale_encoder", "reason": "no EncoderPosition frame arrived for 51.0 ms"}]
    with pytest.raises(RuntimeError, match="cannot go to active from fault"):
        life.activate()
    life.reset()
    assert life.state is State.INACTIVE and life.fault_code is FaultCode.NONE
    assert len(life.faults) == 1   # the record stays
    with pytest.raises(RuntimeError, match="cannot go to inactive from inactive"):
        life.reset()


def test_finalized_takes_no_fault():
    life = _active()
    life.finalize()
    assert life.state is State.FINALIZED and not life.fault(2.0, FaultCode.BUS_ERROR, "closed")
    assert life.faults == []


def test_the_numbers_are_the_dbcs_value_tables():
    # the status frame carries State and FaultCode as they are: both enums must match dbc/vccs.dbc's VAL_ tables
    msg = cantools.database.load_file(ROOT / "dbc" / "vccs.dbc").get_message_by_name("ControllerStatus")
    for signal, enum in (("LifecycleState", State), ("FaultCode", FaultCode)):
        table = {int(k): str(v) for k, v in msg.get_signal_by_name(signal).choices.items()}
        assert table == {m.value: m.name.lower() for m in enum}, signal
