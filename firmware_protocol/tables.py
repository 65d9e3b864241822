"""The Markdown tables of README.md, made from the DBC and busload (tools/gen_c_codec.py pastes them)."""

from __future__ import annotations

import re

from .busload import bus_load, format_frames, format_summary
from .frames import BROADCAST_KINDS, FrameKind, all_specs, node_ids

README_RATES_HZ = (100.0, 200.0, 500.0)
README_BITRATE_BPS = 1_000_000
README_NODES = 4


def _representatives() -> list:
    first = node_ids()[0]
    return [s for s in all_specs() if s.kind in BROADCAST_KINDS or s.node == first]


def frame_table() -> str:
    """One row per frame kind: ids, DLC, sender, receivers, timing, purpose."""
    last = node_ids()[-1]
    rows = [
        "| frame | id(s) | DLC | sender | receivers | sent | purpose |",
        "|---|---|---:|---|---|---|---|",
    ]
    for spec in _representatives():
        msg = spec.message
        if spec.kind in BROADCAST_KINDS:
            ids, name = f"0x{spec.frame_id:03X}", msg.name
        else:
            ids = f"0x{spec.frame_id:03X}-0x{spec.frame_id - spec.node + last:03X}"
            name = f"{spec.kind.value}_N<n>"
        sender = (
            msg.senders[0] if spec.kind in BROADCAST_KINDS or msg.senders[0] == "Controller" else "Winch<n>"
        )
        receivers = sorted({r for s in msg.signals for r in s.receivers})
        if len(receivers) > 1:
            receivers_text = "all winches"
        else:
            receivers_text = "Winch<n>" if receivers[0].startswith("Winch") else receivers[0]
        sent = {
            FrameKind.NMT: "event",
            FrameKind.SYNC: "every cycle",
            FrameKind.EMERGENCY: "event",
            FrameKind.ENCODER_FEEDBACK: "on SYNC",
            FrameKind.TORQUE_COMMAND: "every cycle",
            FrameKind.STATUS: f"every {msg.cycle_time} ms",
        }[spec.kind]
        purpose = re.sub(r"winch 1\b", "winch n", msg.comment.split(". ")[0].rstrip("."))
        rows.append(f"| {name} | {ids} | {spec.length} | {sender} | {receivers_text} | {sent} | {purpose} |")
    return "\n".join(rows)


def _range_text(sig) -> str:
    return f"{sig.minimum:.10g} .. {sig.maximum:.10g}"


def signal_tables() -> str:
    """One table per frame kind with every signal's position, type, scaling and range."""
    out = []
    for spec in _representatives():
        title = (
            spec.message.name
            if spec.kind in BROADCAST_KINDS
            else f"{spec.kind.value}_N<n> (same for every n)"
        )
        out += [
            f"#### {title}: id 0x{spec.frame_id - spec.node:03X} + n, DLC {spec.length}"
            if spec.kind not in BROADCAST_KINDS
            else f"#### {title}: id 0x{spec.frame_id:03X}, DLC {spec.length}",
            "",
            "| signal | start bit | bits | type | scale | unit | range | meaning |",
            "|---|---:|---:|---|---:|---|---|---|",
        ]
        for sig in spec.message.signals:
            kind = f"{'int' if sig.is_signed else 'uint'}{sig.length}"
            out.append(
                f"| {sig.name} | {sig.start} | {sig.length} | {kind} | {sig.scale:g} | {sig.unit or ''} "
                f"| {_range_text(sig)} | {sig.comment or ''} |"
            )
        out.append("")
    return "\n".join(out).rstrip() + "\n"


def busload_section() -> str:
    loads = [bus_load(README_BITRATE_BPS, r, README_NODES) for r in README_RATES_HZ]
    detail = next(load for load in loads if load.rate_hz == 200.0)
    command = "python -m firmware_protocol.busload --bitrate 1000000 --rate-hz 100 200 500 --nodes 4"
    return f"```\n$ {command}\n```\n\n" + format_summary(loads) + "\n\n" + format_frames(detail) + "\n"


SECTIONS = {"frames": frame_table, "signals": signal_tables, "busload": busload_section}


def fill_readme(text: str) -> str:
    """README text with every generated section replaced by its current content."""
    for name, make in SECTIONS.items():
        pattern = re.compile(
            rf"(<!-- BEGIN GENERATED {name} -->\n).*?(<!-- END GENERATED {name} -->)", re.DOTALL
        )
        text, count = pattern.subn(
            lambda m, make=make: m.group(1) + make().rstrip("\n") + "\n" + m.group(2), text
        )
        if count != 1:
            raise ValueError(f"README.md needs exactly one generated section {name!r}")
    return text
