"""Counters (sender and receiver), the Receiver, and the drive state machine."""

from __future__ import annotations

import pytest

import firmware_protocol as fp
from firmware_protocol import statemachine as sm
from firmware_protocol.counters import counter_verdict

DS, NMT, EB = fp.DriveState, fp.NmtCode, fp.ErrorBits


def test_counter_tx_wraps_per_id():
    tx = fp.CounterTx()
    got = [tx.stamp(fp.TorqueCommand(1, 0.0)).counter for _ in range(18)]
    assert got == list(range(16)) + [0, 1]
    assert tx.stamp(fp.TorqueCommand(2, 0.0)).counter == 0  # another node: another stream
    assert [tx.stamp(fp.Sync(0)).count for _ in range(257)][-2:] == [255, 0]
    tx.reset()
    assert tx.stamp(fp.TorqueCommand(1, 0.0)).counter == 0


def test_counter_rx_rules():
    rx = fp.CounterRx()
    seq = [5, 6, 6, 7, 9, 10, 10, 11]
    verdicts = []
    for c in seq:
        try:
            rx.check(fp.TorqueCommand(1, 0.0, c))
            verdicts.append("ok")
        except fp.ProtocolError as exc:
            verdicts.append(exc.reason.value)
    assert verdicts == ["ok", "ok", "stale_counter", "ok", "skipped_counter", "ok", "stale_counter", "ok"]


def test_counter_rx_streams_are_per_id_and_resettable():
    rx = fp.CounterRx()
    rx.check(fp.TorqueCommand(1, 0.0, 3))
    rx.check(fp.TorqueCommand(2, 0.0, 3))  # another id: first frame, accepted
    with pytest.raises(fp.ProtocolError):
        rx.check(fp.TorqueCommand(1, 0.0, 3))
    rx.reset(fp.frame_id(fp.FrameKind.TORQUE_COMMAND, 1))
    rx.check(fp.TorqueCommand(1, 0.0, 3))
    rx.reset()
    rx.check(fp.TorqueCommand(2, 0.0, 3))


def test_sync_count_is_a_mod_256_counter():
    rx = fp.CounterRx()
    for count in (254, 255, 0, 1):
        rx.check(fp.Sync(count))
    with pytest.raises(fp.ProtocolError, match="skipped_counter"):
        rx.check(fp.Sync(17))


def test_max_delta():
    assert counter_verdict(0, 3, 16, max_delta=3) is None
    assert counter_verdict(0, 4, 16, max_delta=3) is fp.Reason.SKIPPED_COUNTER
    assert counter_verdict(None, 9, 16) is None
    with pytest.raises(ValueError):
        fp.CounterRx(max_delta=0)


def test_receiver_counts_and_rejects():
    rx, tx = fp.Receiver(), fp.CounterTx()
    frames = [fp.encode(tx.stamp(fp.TorqueCommand(1, 0.1))) for _ in range(3)]
    assert rx.receive(frames[0]).torque_nm == 0.1
    with pytest.raises(fp.ProtocolError, match="skipped_counter"):
        rx.receive(frames[2])
    with pytest.raises(fp.ProtocolError, match="stale_counter"):
        rx.receive(frames[2])
    bad = frames[1]
    bad.data[0] ^= 1
    with pytest.raises(fp.ProtocolError, match="bad_crc"):
        rx.receive(bad)
    assert rx.rejected == 3
    assert rx.violations == {fp.Reason.SKIPPED_COUNTER: 1, fp.Reason.STALE_COUNTER: 1, fp.Reason.BAD_CRC: 1}


def test_estop_is_applied_despite_a_counter_error():
    rx = fp.Receiver()
    rx.receive(fp.encode(fp.NmtCommand(NMT.ARM, 0, counter=4)))
    with pytest.raises(fp.ProtocolError):
        rx.receive(fp.encode(fp.NmtCommand(NMT.DISARM, 0, counter=4)))
    estop = rx.receive(fp.encode(fp.NmtCommand(NMT.ESTOP, 0, counter=9)))
    assert estop.command is NMT.ESTOP
    assert rx.rejected == 1 and rx.violations[fp.Reason.STALE_COUNTER] == 1
    assert rx.violations[fp.Reason.SKIPPED_COUNTER] == 1


@pytest.mark.parametrize(
    ("state", "command", "conditions", "after"),
    [
        (DS.DISARMED, NMT.ARM, EB.NONE, DS.ARMED),
        (DS.ARMED, NMT.DISARM, EB.NONE, DS.DISARMED),
        (DS.FAULT, NMT.ARM, EB.NONE, DS.FAULT),
        (DS.ESTOP, NMT.ARM, EB.NONE, DS.ESTOP),
        (DS.BOOT, NMT.ARM, EB.NONE, DS.BOOT),
        (DS.ESTOP, NMT.DISARM, EB.NONE, DS.ESTOP),
        (DS.ARMED, NMT.ESTOP, EB.NONE, DS.ESTOP),
        (DS.FAULT, NMT.ESTOP, EB.NONE, DS.ESTOP),
        (DS.FAULT, NMT.CLEAR_ERRORS, EB.NONE, DS.DISARMED),
        (DS.FAULT, NMT.CLEAR_ERRORS, EB.OVERTEMP, DS.FAULT),
        (DS.ESTOP, NMT.CLEAR_ERRORS, EB.NONE, DS.DISARMED),
        (DS.ESTOP, NMT.CLEAR_ERRORS, EB.ESTOP, DS.ESTOP),  # hardware e-stop still pressed
        (DS.ARMED, NMT.CLEAR_ERRORS, EB.NONE, DS.ARMED),
        (DS.ESTOP, NMT.CLEAR_ERRORS, EB.BAD_FRAME, DS.DISARMED),  # a warning does not hold the latch
    ],
)
def test_after_nmt(state, command, conditions, after):
    assert sm.after_nmt(state, command, conditions) is after


def test_faults_heartbeat_and_clear():
    assert sm.after_fault(DS.ARMED) is DS.FAULT
    assert sm.after_fault(DS.DISARMED) is DS.FAULT
    assert sm.after_fault(DS.ESTOP) is DS.ESTOP
    assert sm.after_heartbeat(DS.BOOT) is DS.DISARMED
    assert sm.after_heartbeat(DS.ARMED) is DS.ARMED
    latched = EB.WATCHDOG | EB.OVERTEMP | EB.BAD_FRAME
    assert sm.errors_after_clear(latched, EB.OVERTEMP) == EB.OVERTEMP
    assert not fp.FAULT_BITS & (EB.BAD_FRAME | EB.ESTOP)
    assert set(fp.EMCY_CODE_BY_BIT) == {b for b in EB if b.name != "NONE"}
