"""The drive state machine every winch runs, as pure functions (the firmware and rig simulator share it).

    BOOT --first heartbeat--> DISARMED --ARM--> ARMED --DISARM--> DISARMED
    DISARMED, ARMED --fault bit--> FAULT --CLEAR_ERRORS (conditions gone)--> DISARMED
    any --ESTOP (NMT or hardware)--> ESTOP --CLEAR_ERRORS (e-stop released)--> DISARMED

A transition that is not listed leaves the state unchanged (for example ARM in FAULT): the
controller confirms every command by the state in the next Status and resends if needed.
"""

from __future__ import annotations

from .messages import FAULT_BITS, DriveState, ErrorBits, NmtCode


def after_nmt(state: DriveState, command: NmtCode, conditions: ErrorBits = ErrorBits.NONE) -> DriveState:
    """State after an accepted NMT command for this node; ``conditions`` are the causes still present."""
    if command is NmtCode.ESTOP:
        return DriveState.ESTOP
    if command is NmtCode.ARM and state is DriveState.DISARMED:
        return DriveState.ARMED
    if command is NmtCode.DISARM and state is DriveState.ARMED:
        return DriveState.DISARMED
    still_there = conditions & (FAULT_BITS | ErrorBits.ESTOP)
    if command is NmtCode.CLEAR_ERRORS and state in (DriveState.FAULT, DriveState.ESTOP) and not still_there:
        return DriveState.DISARMED
    return state


def after_fault(state: DriveState) -> DriveState:
    """State when a FAULT_BITS bit rises (an e-stop stays an e-stop)."""
    return state if state is DriveState.ESTOP else DriveState.FAULT


def after_heartbeat(state: DriveState) -> DriveState:
    """BOOT is reported in exactly one Status frame."""
    return DriveState.DISARMED if state is DriveState.BOOT else state


def errors_after_clear(errors: ErrorBits, conditions: ErrorBits) -> ErrorBits:
    """CLEAR_ERRORS clears every latched bit whose condition is gone."""
    return ErrorBits(errors & conditions)
