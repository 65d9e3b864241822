"""Alive counters: CounterTx for senders, CounterRx for receivers, Receiver for both checks at once.

The rule (the same in cdpr_protocol_rules.c): each CAN id is its own counter stream. A sender
starts at 0 after reset and adds 1 per frame it sends on that id, modulo 2 ** the counter signal's
length (the DBC: 8 bits for NMT, Emcy and TorqueCmd, 4 for Status, 16 for the SYNC count).
EncoderFb's counter is the SyncCount it answers with (12 bits), so its sender does not count. A
receiver accepts the first frame it sees on an id, then only a forward jump of 1..max_delta: the
DBC's ``CdprCounterMaxDelta`` of the frame (3 for TorqueCmd: up to 2 lost commands; 1 for the
rest). The same counter again is ``stale_counter``, a larger jump is ``skipped_counter``. A
rejected frame still becomes the new reference, so the stream resynchronises on the next frame.

Fail-safe frames (is_fail_safe: NMT ESTOP and DISARM) are applied despite a counter error, which
is still counted: acting on a stale stop is safe, ignoring a real one is not.
"""

from __future__ import annotations

import collections
import dataclasses
from typing import TypeVar

import can

from .codec import decode, message_frame_id
from .errors import ProtocolError, Reason
from .frames import spec_for_id
from .messages import EncoderFeedback, NmtCode, NmtCommand, ProtocolMessage

M = TypeVar("M", bound=ProtocolMessage)

# NMT commands applied despite a counter error: each only stops the drive.
FAIL_SAFE_COMMANDS = frozenset({NmtCode.ESTOP, NmtCode.DISARM})


def _modulus(msg: ProtocolMessage) -> int:
    return spec_for_id(message_frame_id(msg)).counter_modulus


def counter_verdict(last: int | None, value: int, modulus: int, max_delta: int = 1) -> Reason | None:
    """None to accept ``value`` after ``last`` (None: no frame seen yet), else why it is rejected."""
    if last is None:
        return None
    delta = (value - last) % modulus
    if delta == 0:
        return Reason.STALE_COUNTER
    if delta > max_delta:
        return Reason.SKIPPED_COUNTER
    return None


class CounterTx:
    """Stamps outgoing messages with the next counter of their CAN id."""

    def __init__(self) -> None:
        self._next: dict[int, int] = {}

    def stamp(self, msg: M) -> M:
        """``msg`` with its counter field (``count`` for Sync) set to this id's next value.

        An EncoderFeedback is returned as it is: its counter is the count of the SYNC it answers."""
        if isinstance(msg, EncoderFeedback):
            return msg
        fid = message_frame_id(msg)
        value = self._next.get(fid, 0)
        self._next[fid] = (value + 1) % _modulus(msg)
        return dataclasses.replace(msg, **{msg.COUNTER_FIELD: value})

    def reset(self) -> None:
        """Start every stream at 0 again, as a sender does after reset."""
        self._next.clear()


class CounterRx:
    """Checks the counters of received messages, one stream per CAN id.

    ``max_delta`` None is the protocol's rule: each frame's own ``CdprCounterMaxDelta`` from the DBC
    (AUTOSAR E2E's MaxDeltaCounter: up to max_delta - 1 lost frames tolerated). A number applies to
    every stream instead (a receiver that is more tolerant than the protocol, as the controller is).
    """

    def __init__(self, max_delta: int | None = None) -> None:
        if max_delta is not None and max_delta < 1:
            raise ValueError("max_delta must be >= 1")
        self.max_delta = max_delta
        self._last: dict[int, int] = {}

    def check(self, msg: ProtocolMessage) -> None:
        """Accept ``msg`` or raise ProtocolError(stale_counter | skipped_counter)."""
        fid = message_frame_id(msg)
        spec = spec_for_id(fid)
        value = getattr(msg, msg.COUNTER_FIELD)
        last = self._last.get(fid)
        self._last[fid] = value
        max_delta = spec.counter_max_delta if self.max_delta is None else self.max_delta
        reason = counter_verdict(last, value, spec.counter_modulus, max_delta)
        if reason is not None:
            raise ProtocolError(reason, fid, f"counter {last} -> {value}")

    def reset(self, frame_id: int | None = None) -> None:
        """Forget one stream (e.g. all of a node's after its Status says BOOT), or all of them."""
        if frame_id is None:
            self._last.clear()
        else:
            self._last.pop(frame_id, None)


def is_fail_safe(msg: ProtocolMessage) -> bool:
    """Frames applied despite a counter error: NMT ESTOP and DISARM. Acting on a stale e-stop or disarm
    is safe (the drive stops), ignoring a real one is not."""
    return isinstance(msg, NmtCommand) and msg.command in FAIL_SAFE_COMMANDS


class Receiver:
    """decode() + CounterRx + counting: what the firmware and the controller do with every frame.

    ``receive`` returns the message to apply or raises ProtocolError. ``violations`` counts every
    protocol violation by reason; ``rejected`` counts frames not applied (a fail-safe NMT with a bad
    counter is a violation but is applied, see is_fail_safe). ``max_delta``: as CounterRx's.
    """

    def __init__(self, max_delta: int | None = None) -> None:
        self.counters = CounterRx(max_delta)
        self.violations: collections.Counter[Reason] = collections.Counter()
        self.rejected = 0

    def receive(self, frame: can.Message) -> ProtocolMessage:
        try:
            msg = decode(frame)
        except ProtocolError as exc:
            self._count(exc, rejected=True)
            raise
        try:
            self.counters.check(msg)
        except ProtocolError as exc:
            fail_safe = is_fail_safe(msg)
            self._count(exc, rejected=not fail_safe)
            if not fail_safe:
                raise
        return msg

    def _count(self, exc: ProtocolError, rejected: bool) -> None:
        self.violations[exc.reason] += 1
        self.rejected += int(rejected)
