"""Emulated CiA 301 / CiA 402 drives: one `Drive` per joint, a pure frame-in / frames-out library.

    from hil.drive import Drive, EDS_PATH
    d = Drive(node, values={0x6076: rated_torque_mNm})
    out = d.power_on(t_ns); out = d.on_frame(t_ns, msg); out = d.on_time(t_ns)
    d.set_actuals(pos, vel, torque); d.target_torque_counts; d.torque_enabled

The object dictionary is the shipped EDS (`EDS_PATH`, hil_drive.eds); a stock CANopen master (e.g. the
python `canopen` library with `BaseNode402(node, EDS_PATH)`) drives it. See `hil.drive.drive`. The packed
and fd layouts have one multi-axis drive (node 1, axis a at 0x6000 + 0x800 * a) whose EDS is generated
per layout from the same file (`multi_axis_eds(layout)`, `write_eds(layout, path)`; hil.drive.eds).
"""

from .drive import (
    ABORT_LENGTH,
    ABORT_NO_OBJECT,
    ABORT_NOT_MAPPABLE,
    ABORT_READ_ONLY,
    ABORT_STATE,
    EDS_PATH,
    EMCY_COMMUNICATION,
    EMCY_ERROR_RESET,
    EMCY_HEARTBEAT,
    EMCY_PDO_LENGTH,
    EMCY_PDO_LENGTH_EXCEEDED,
    EMCY_RPDO_TIMEOUT,
    FAULT,
    FAULT_REACTION_ACTIVE,
    MODE_CST,
    NOT_READY_TO_SWITCH_ON,
    OPERATION_ENABLED,
    QUICK_STOP_ACTIVE,
    READY_TO_SWITCH_ON,
    STATUSWORD,
    SWITCH_ON_DISABLED,
    SWITCHED_ON,
    Drive,
    DriveSet,
    can_emulate,
    scaling_values,
)
from .eds import AXIS_OFFSET, multi_axis_eds, write_eds

__all__ = [
    "AXIS_OFFSET",
    "ABORT_LENGTH",
    "ABORT_NOT_MAPPABLE",
    "ABORT_NO_OBJECT",
    "ABORT_READ_ONLY",
    "ABORT_STATE",
    "EDS_PATH",
    "EMCY_COMMUNICATION",
    "EMCY_ERROR_RESET",
    "EMCY_HEARTBEAT",
    "EMCY_PDO_LENGTH",
    "EMCY_PDO_LENGTH_EXCEEDED",
    "EMCY_RPDO_TIMEOUT",
    "FAULT",
    "FAULT_REACTION_ACTIVE",
    "MODE_CST",
    "NOT_READY_TO_SWITCH_ON",
    "OPERATION_ENABLED",
    "QUICK_STOP_ACTIVE",
    "READY_TO_SWITCH_ON",
    "STATUSWORD",
    "SWITCHED_ON",
    "SWITCH_ON_DISABLED",
    "Drive",
    "DriveSet",
    "can_emulate",
    "multi_axis_eds",
    "scaling_values",
    "write_eds",
]
