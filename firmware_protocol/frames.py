"""The DBC, loaded once, and what the codec needs from it: frame kinds, ids, lengths, raw limits.

The id scheme follows CiA 301's predefined connection set: ``id = function base + node id``, so
priority on the bus follows the frame's kind (NMT, then SYNC, EMCY, feedback, command, status)
and never the node number. Everything here is read from the DBC; nothing is hard-coded twice.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from enum import StrEnum
from importlib import resources
from pathlib import Path

import cantools
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage

from .errors import ProtocolError, Reason

DBC_PATH = Path(str(resources.files(__package__) / "cdpr_protocol.dbc"))


class FrameKind(StrEnum):
    """A frame's kind; the value is the DBC message name (per-node kinds add ``_N<node>``)."""

    NMT = "NMT"
    SYNC = "SYNC"
    EMERGENCY = "Emcy"
    ENCODER_FEEDBACK = "EncoderFb"
    TORQUE_COMMAND = "TorqueCmd"
    STATUS = "Status"


BROADCAST_KINDS = frozenset({FrameKind.NMT, FrameKind.SYNC})
_PER_NODE_NAME = re.compile(r"^(?P<kind>[A-Za-z]+)_N(?P<node>[0-9]+)$")


@dataclass(frozen=True, eq=False)  # eq=False: holds a dict and a cantools object
class FrameSpec:
    """One DBC message as the codec sees it. ``node`` is 0 for the broadcast frames."""

    frame_id: int
    kind: FrameKind
    node: int
    length: int
    message: DbcMessage
    raw_limits: dict[str, tuple[int, int]]  # signal name -> inclusive raw [min, max] from the DBC
    counter_signal: str  # the frame's alive counter: Counter; SYNC's Count; EncoderFb's SyncCount
    counter_modulus: int  # 2 ** the counter signal's length
    counter_max_delta: int  # a receiver accepts a forward jump of 1..this (the DBC's CdprCounterMaxDelta)


def _raw_limits(message: DbcMessage) -> dict[str, tuple[int, int]]:
    limits = {}
    for sig in message.signals:
        if sig.is_signed:
            type_lo, type_hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
        else:
            type_lo, type_hi = 0, (1 << sig.length) - 1
        lo = type_lo if sig.minimum is None else round((sig.minimum - sig.offset) / sig.scale)
        hi = type_hi if sig.maximum is None else round((sig.maximum - sig.offset) / sig.scale)
        if sig.scale < 0:
            lo, hi = hi, lo
        limits[sig.name] = (max(lo, type_lo), min(hi, type_hi))
    return limits


# The counter signal of the frame kinds that have no ``Counter``: SYNC's count is its own alive counter,
# and EncoderFb (one frame per SYNC) carries the low bits of the count of the SYNC it answers.
COUNTER_SIGNALS = {FrameKind.SYNC: "Count", FrameKind.ENCODER_FEEDBACK: "SyncCount"}
MAX_DELTA_ATTRIBUTE = "CdprCounterMaxDelta"


def _max_delta(message: DbcMessage) -> int:
    attrs = message.dbc.attributes if message.dbc is not None else {}
    if MAX_DELTA_ATTRIBUTE in attrs:
        return int(attrs[MAX_DELTA_ATTRIBUTE].value)
    return int(database().dbc.attribute_definitions[MAX_DELTA_ATTRIBUTE].default_value)


def _spec(message: DbcMessage) -> FrameSpec:
    match = _PER_NODE_NAME.match(message.name)
    if match:
        kind, node = FrameKind(match["kind"]), int(match["node"])
    else:
        kind, node = FrameKind(message.name), 0
    counter_signal = COUNTER_SIGNALS.get(kind, "Counter")
    counter = message.get_signal_by_name(counter_signal)
    return FrameSpec(
        frame_id=message.frame_id,
        kind=kind,
        node=node,
        length=message.length,
        message=message,
        raw_limits=_raw_limits(message),
        counter_signal=counter_signal,
        counter_modulus=1 << counter.length,
        counter_max_delta=_max_delta(message),
    )


@functools.cache
def database() -> Database:
    """The protocol's DBC (strictly checked by cantools: no overlapping signals)."""
    return cantools.database.load_file(str(DBC_PATH), strict=True)


@functools.cache
def _specs() -> dict[int, FrameSpec]:
    return {msg.frame_id: _spec(msg) for msg in database().messages}


@functools.cache
def _ids() -> dict[tuple[FrameKind, int], int]:
    return {(spec.kind, spec.node): spec.frame_id for spec in _specs().values()}


def all_specs() -> tuple[FrameSpec, ...]:
    """Every frame of the protocol, in id order."""
    return tuple(sorted(_specs().values(), key=lambda s: s.frame_id))


def spec_for_id(frame_id: int) -> FrameSpec:
    """The frame with this 11-bit id; ProtocolError(unknown_id) if there is none."""
    try:
        return _specs()[frame_id]
    except KeyError:
        raise ProtocolError(Reason.UNKNOWN_ID, frame_id, "not in the DBC") from None


def frame_id(kind: FrameKind, node: int = 0) -> int:
    """The id of a frame kind for a node (node 0 for NMT and SYNC)."""
    try:
        return _ids()[(kind, node)]
    except KeyError:
        raise ProtocolError(Reason.UNKNOWN_ID, None, f"no {kind.value} frame for node {node}") from None


@functools.cache
def node_ids() -> tuple[int, ...]:
    """Node ids the DBC defines every per-node frame for (1..MAX_NODES)."""
    nodes = {spec.node for spec in _specs().values() if spec.kind not in BROADCAST_KINDS}
    return tuple(sorted(nodes))


def counter_rule(kind: FrameKind) -> tuple[int, int]:
    """(modulus, max_delta) of a frame kind's alive counter, from the DBC (the same for every node)."""
    node = 0 if kind in BROADCAST_KINDS else node_ids()[0]
    spec = spec_for_id(frame_id(kind, node))
    return spec.counter_modulus, spec.counter_max_delta


def signal_range(kind: FrameKind, signal: str) -> tuple[float, float]:
    """Physical [min, max] of a signal, from the DBC (the same for every node)."""
    node = 0 if kind in BROADCAST_KINDS else node_ids()[0]
    sig = spec_for_id(frame_id(kind, node)).message.get_signal_by_name(signal)
    return float(sig.minimum), float(sig.maximum)


def signal_resolution(kind: FrameKind, signal: str) -> float:
    """A signal's physical resolution (its DBC scale): one raw step."""
    node = 0 if kind in BROADCAST_KINDS else node_ids()[0]
    return abs(float(spec_for_id(frame_id(kind, node)).message.get_signal_by_name(signal).scale))


def protocol_version() -> str:
    """The protocol's version, the number at the end of the DBC's VERSION string ("1.1")."""
    match = re.search(r"(\d+)\.(\d+)$", database().version or "")
    if match is None:
        raise ValueError(f"the DBC's VERSION {database().version!r} does not end in <major>.<minor>")
    return match.group(0)


def network_attribute(name: str) -> int:
    """A DBC network attribute such as ``CdprWatchdogMs``."""
    return int(database().dbc.attributes[name].value)


def message_attribute(kind: FrameKind, name: str) -> int:
    """A DBC message attribute (``GenMsgCycleTime``, ``CdprInhibitTimeMs``) of a frame kind; 0 if unset."""
    node = 0 if kind in BROADCAST_KINDS else node_ids()[0]
    attrs = spec_for_id(frame_id(kind, node)).message.dbc.attributes
    return int(attrs[name].value) if name in attrs else 0
