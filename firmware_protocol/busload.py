"""Bus-load budget of the protocol on classic CAN with 11-bit ids, counting worst-case bit stuffing.

Per control cycle: one SYNC, one EncoderFb and one TorqueCmd per winch. Per heartbeat period
(the DBC's GenMsgCycleTime of Status): one Status per winch. Events are budgeted at the most the
protocol allows (the DBC's CdprInhibitTimeMs: one NMT per 10 ms, one EMCY per winch per 100 ms).

    python -m firmware_protocol.busload --bitrate 1000000 --rate-hz 100 200 500 --nodes 4
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass

from .frames import BROADCAST_KINDS, FrameKind, frame_id, message_attribute, node_ids, spec_for_id

# SOF, 11-bit id, RTR, IDE, r0, 4-bit DLC and the 15-bit CRC: the bits that bit stuffing applies to.
_STUFFED_OVERHEAD_BITS = 34
# CRC delimiter, ACK slot + delimiter, 7-bit EOF, 3-bit intermission: never stuffed.
_FIXED_TAIL_BITS = 13


def frame_bits_worst_case(dlc: int) -> int:
    """Bits on the wire for a classic 11-bit-id data frame, with the most stuff bits possible.

    A stuff bit follows every 5 equal bits; it counts towards the next run, so worst case one per
    4 bits after the first: floor((g - 1) / 4) for g stuffed bits (135 bits for 8 bytes).
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN DLC is 0..8, not {dlc}")
    stuffed = _STUFFED_OVERHEAD_BITS + 8 * dlc
    return stuffed + (stuffed - 1) // 4 + _FIXED_TAIL_BITS


@dataclass(frozen=True)
class FrameBudget:
    """One frame kind's share of the bus."""

    name: str
    ids: str
    dlc: int
    bits: int  # per frame, worst-case stuffing
    frames_per_s: float
    why: str

    @property
    def bits_per_s(self) -> float:
        return self.bits * self.frames_per_s


@dataclass(frozen=True)
class BusLoad:
    bitrate_bps: int
    rate_hz: float
    nodes: int
    frames: tuple[FrameBudget, ...]

    @property
    def bits_per_s(self) -> float:
        return sum(f.bits_per_s for f in self.frames)

    @property
    def load_fraction(self) -> float:
        return self.bits_per_s / self.bitrate_bps


def _budget(kind: FrameKind, nodes: int, frames_per_node_s: float, why: str) -> FrameBudget:
    if kind in BROADCAST_KINDS:
        first = frame_id(kind)
        ids, count = f"0x{first:03X}", 1
    else:
        first = frame_id(kind, 1)
        ids, count = f"0x{first:03X}-0x{frame_id(kind, nodes):03X}", nodes
    dlc = spec_for_id(first).length
    return FrameBudget(kind.value, ids, dlc, frame_bits_worst_case(dlc), frames_per_node_s * count, why)


def bus_load(
    bitrate_bps: int,
    rate_hz: float,
    nodes: int,
    heartbeat_hz: float | None = None,
    include_events: bool = True,
) -> BusLoad:
    """Worst-case bus load of the protocol; ``heartbeat_hz`` defaults to the DBC's Status cycle."""
    if nodes not in node_ids():
        raise ValueError(f"the DBC defines nodes {node_ids()[0]}..{node_ids()[-1]}, not {nodes}")
    if bitrate_bps <= 0 or rate_hz <= 0:
        raise ValueError("bitrate and control rate must be positive")
    if heartbeat_hz is None:
        heartbeat_hz = 1000.0 / message_attribute(FrameKind.STATUS, "GenMsgCycleTime")
    frames = [
        _budget(FrameKind.SYNC, nodes, rate_hz, "per cycle"),
        _budget(FrameKind.ENCODER_FEEDBACK, nodes, rate_hz, "per cycle per winch"),
        _budget(FrameKind.TORQUE_COMMAND, nodes, rate_hz, "per cycle per winch"),
        _budget(FrameKind.STATUS, nodes, heartbeat_hz, "heartbeat per winch"),
    ]
    if include_events:
        for kind in (FrameKind.NMT, FrameKind.EMERGENCY):
            inhibit_ms = message_attribute(kind, "CdprInhibitTimeMs")
            frames.append(_budget(kind, nodes, 1000.0 / inhibit_ms, f"event, <= 1 per {inhibit_ms} ms"))
    return BusLoad(bitrate_bps, rate_hz, nodes, tuple(frames))


def format_frames(load: BusLoad) -> str:
    """The frame list of one operating point as a Markdown table."""
    lines = [
        f"Bus load at {load.bitrate_bps} bit/s, {load.rate_hz:g} Hz control, {load.nodes} winches "
        "(worst-case bit stuffing):",
        "",
        "| frame | ids | DLC | bits | frames/s | kbit/s | load | rate |",
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for f in load.frames:
        lines.append(
            f"| {f.name} | {f.ids} | {f.dlc} | {f.bits} | {f.frames_per_s:g} | {f.bits_per_s / 1000:.1f} "
            f"| {100 * f.bits_per_s / load.bitrate_bps:.2f} % | {f.why} |"
        )
    lines.append(
        f"| **total** | | | | {sum(f.frames_per_s for f in load.frames):g} | {load.bits_per_s / 1000:.1f} "
        f"| **{100 * load.load_fraction:.1f} %** | |"
    )
    return "\n".join(lines)


def format_summary(loads: Sequence[BusLoad]) -> str:
    """One line per operating point as a Markdown table."""
    lines = [
        "| control rate | bitrate | winches | kbit/s | bus load |",
        "|---:|---:|---:|---:|---:|",
    ]
    for load in loads:
        lines.append(
            f"| {load.rate_hz:g} Hz | {load.bitrate_bps} | {load.nodes} | {load.bits_per_s / 1000:.1f} "
            f"| {100 * load.load_fraction:.1f} % |"
        )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The CLI options (``cdpr-hil protocol`` uses the same)."""
    parser.add_argument("--bitrate", type=int, default=1_000_000, help="CAN bitrate in bit/s")
    parser.add_argument("--rate-hz", type=float, nargs="+", default=[200.0], help="control rate(s) in Hz")
    parser.add_argument("--nodes", type=int, default=4, help="number of winches")
    parser.add_argument(
        "--heartbeat-hz", type=float, default=None, help="Status rate (default: from the DBC)"
    )
    parser.add_argument("--no-events", action="store_true", help="leave NMT and EMCY out of the budget")


def run(args: argparse.Namespace) -> int:
    """Print the frame list per control rate and a summary; exit status 0."""
    rates = args.rate_hz if isinstance(args.rate_hz, (list, tuple)) else [args.rate_hz]
    loads = [bus_load(args.bitrate, r, args.nodes, args.heartbeat_hz, not args.no_events) for r in rates]
    for load in loads:
        print(format_frames(load))
        print()
    print(format_summary(loads))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m firmware_protocol.busload", description=__doc__.split("\n")[0]
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
