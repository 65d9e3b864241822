"""CRC-8/AUTOSAR and the frame checksum that binds a payload to its CAN id.

CRC-8/AUTOSAR: polynomial 0x2F, init 0xFF, no reflection, final XOR 0xFF (catalogue check value
0xDF for b"123456789"). It is the CRC of AUTOSAR E2E profile 2, chosen over SAE J1850 (0x1D)
because 0x2F detects every 1-, 2- and 3-bit error over the 72 protected bits of an 8-byte frame
(Hamming distance 4; 0x1D misses some 3-bit errors there; tests/protocol checks this).

The frame checksum is computed over the 11-bit id as two bytes (low byte first) followed by
payload bytes 1..DLC-1, and is sent in byte 0. Including the id means a frame replayed or
misrouted under another node's id fails the check.
"""

from __future__ import annotations

_POLY = 0x2F


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def crc8_autosar(data: bytes | bytearray) -> int:
    """CRC-8/AUTOSAR of ``data``."""
    crc = 0xFF
    for byte in data:
        crc = _TABLE[crc ^ byte]
    return crc ^ 0xFF


def frame_crc(frame_id: int, data: bytes | bytearray) -> int:
    """Checksum of a frame: CRC-8/AUTOSAR over id (2 bytes, little-endian) + data[1:]."""
    return crc8_autosar(bytes((frame_id & 0xFF, (frame_id >> 8) & 0xFF)) + bytes(data[1:]))


def seal(frame_id: int, data: bytes | bytearray) -> bytes:
    """``data`` with its checksum written into byte 0."""
    out = bytearray(data)
    out[0] = frame_crc(frame_id, out)
    return bytes(out)
