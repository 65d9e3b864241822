"""Decoder fuzzing: random frames raise nothing but ProtocolError and never decode out of range."""

from __future__ import annotations

import contextlib

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import firmware_protocol as fp
from firmware_protocol.codec import raw_signals
from firmware_protocol.crc import seal
from firmware_protocol.frames import all_specs, spec_for_id

KNOWN_IDS = [s.frame_id for s in all_specs()]
FUZZ = settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _assert_in_range(msg):
    # raw_signals re-checks every field against its DBC range and raises if one is outside.
    raw = raw_signals(msg)
    assert fp.decode(fp.encode(msg)) == msg
    if isinstance(msg, fp.Status):
        assert isinstance(msg.state, fp.DriveState)
        assert fp.TORQUE_MIN_NM <= msg.torque_nm <= fp.TORQUE_MAX_NM
    if isinstance(msg, fp.TorqueCommand):
        assert fp.TORQUE_MIN_NM <= msg.torque_nm <= fp.TORQUE_MAX_NM
    if isinstance(msg, fp.NmtCommand):
        assert isinstance(msg.command, fp.NmtCode) and 0 <= msg.target_node <= fp.MAX_NODES
    return raw


def _decode_or_protocol_error(frame):
    try:
        msg = fp.decode(frame)
    except fp.ProtocolError as exc:
        assert isinstance(exc.reason, fp.Reason)
        assert exc.frame_id == frame.arbitration_id
        return None
    _assert_in_range(msg)
    return msg


frame_ids = st.one_of(st.integers(0, 0x7FF), st.sampled_from(KNOWN_IDS))


@FUZZ
@given(
    fid=frame_ids,
    data=st.binary(max_size=12),
    extended=st.booleans(),
    remote=st.booleans(),
    fd=st.booleans(),
)
def test_random_frames(fid, data, extended, remote, fd):
    frame = can.Message(
        arbitration_id=fid, data=data, is_extended_id=extended, is_remote_frame=remote, is_fd=fd
    )
    _decode_or_protocol_error(frame)


@FUZZ
@given(fid=st.integers(0, 0x1FFFFFFF), data=st.binary(max_size=8))
def test_random_extended_ids_are_unknown(fid, data):
    frame = can.Message(arbitration_id=fid, data=data, is_extended_id=True)
    assert _decode_or_protocol_error(frame) is None


@FUZZ
@given(fid=st.sampled_from(KNOWN_IDS), data=st.binary(min_size=1, max_size=9))
def test_random_payloads_with_a_valid_crc(fid, data):
    # Sealing gets past the CRC, so what is exercised here are the DLC and range checks.
    frame = can.Message(arbitration_id=fid, data=seal(fid, data), is_extended_id=False)
    try:
        msg = fp.decode(frame)
    except fp.ProtocolError as exc:
        right_length = len(data) == spec_for_id(fid).length
        assert exc.reason is (fp.Reason.OUT_OF_RANGE if right_length else fp.Reason.BAD_DLC)
        return
    _assert_in_range(msg)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(frame_ids, st.binary(min_size=1, max_size=8), st.booleans()), max_size=30))
def test_receiver_only_raises_protocol_errors(frames):
    rx = fp.Receiver()
    for fid, data, sealed in frames:
        payload = seal(fid, data) if sealed else data
        with contextlib.suppress(fp.ProtocolError):
            _assert_in_range(rx.receive(can.Message(arbitration_id=fid, data=payload, is_extended_id=False)))
    assert sum(rx.violations.values()) >= rx.rejected
