"""Emulated CiA 301 / CiA 402 drives: one `Drive` per joint, a pure frame-in / frames-out library.

    from hil.drive import Drive, EDS_PATH
    d = Drive(node, values={0x6076: rated_torque_mNm})
    out = d.power_on(t_ns); out = d.on_frame(t_ns, msg); out = d.on_time(t_ns)
    d.set_actuals(pos, vel, torque); d.target_torque_counts; d.torque_enabled

The object dictionary is the shipped EDS (`EDS_PATH`, hil_drive.eds); a stock CANopen master (e.g. the
python `canopen` library with `BaseNode402(node, EDS_PATH)`) drives it. See `hil.drive.drive`.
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
    scaling_values,
)

__all__ = [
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
    "scaling_values",
]
