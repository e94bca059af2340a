"""CiA 402 / CiA 301 facts both ends of the bus need: statuswords, state decoding, EMCY codes."""
from __future__ import annotations

import canopen

CSP = 8   # modes of operation 0x6060: cyclic synchronous position

# statusword per state: (bits). Bit 4 voltage enabled, bit 9 remote.
STATUSWORD = {
    "NOT READY TO SWITCH ON": 0x0000,
    "SWITCH ON DISABLED": 0x0240,
    "READY TO SWITCH ON": 0x0231,
    "SWITCHED ON": 0x0233,
    "OPERATION ENABLED": 0x0237,
    "QUICK STOP ACTIVE": 0x0217,
    "FAULT REACTION ACTIVE": 0x021F,
    "FAULT": 0x0218,
}
SW_TARGET_FOLLOWED = 0x1000   # CSP: drive follows the command value
SW_FOLLOWING_ERROR = 0x2000

EMCY_FOLLOWING_ERROR = 0x8611
EMCY_POSITION_LIMIT = 0x8612   # "reference limit"
EMCY_DESCRIPTIONS = {EMCY_FOLLOWING_ERROR: "following error", EMCY_POSITION_LIMIT: "target outside position limits",
                     0x2310: "continuous over-current", 0x4310: "drive over-temperature",
                     0x5441: "safe torque off", 0x8130: "heartbeat/lifeguard error"}


def emcy_text(code: int) -> str:
    return EMCY_DESCRIPTIONS.get(code) or canopen.emcy.EmcyError(code, 0, b"", 0).get_desc() or "error"


STATE_BY_SW = (  # (mask, value, name) as CiA 402 decodes the statusword
    (0x4F, 0x00, "NOT READY TO SWITCH ON"), (0x4F, 0x40, "SWITCH ON DISABLED"),
    (0x6F, 0x21, "READY TO SWITCH ON"), (0x6F, 0x23, "SWITCHED ON"), (0x6F, 0x27, "OPERATION ENABLED"),
    (0x4F, 0x0F, "FAULT REACTION ACTIVE"), (0x4F, 0x08, "FAULT"), (0x6F, 0x07, "QUICK STOP ACTIVE"))


def state_name(sw: int) -> str:
    for mask, value, name in STATE_BY_SW:
        if sw & mask == value:
            return name
    return "UNKNOWN"
