"""xArm return codes, controller errors and warnings, as readable text.

The SDK (`xarm-python-sdk`) reports failure by return codes, not exceptions: `(code, value)`
for reads, `code` for writes. Codes from `xarm.x3.code.APIState` and `XCONF.UxbusState`;
controller codes (C<n> errors, W<n> warnings) from `xarm.core.config.x_code`, with the ones the
bridge meets written out here so the text does not depend on the SDK being installed.
"""

from __future__ import annotations

API_CODES = {
    -1: "not connected",
    -2: "not ready (not enabled, or mode/state not set)",
    -3: "API exception (bad parameter)",
    -6: "Cartesian limit",
    -7: "joint angle limit",
    -8: "out of range",
    -9: "emergency stop",
    1: "uncleared controller error",
    2: "uncleared controller warning",
    3: "reply timeout",
    8: "socket write failed",
    9: "not ready to move",
    10: "result invalid or execution failed",
    12: "parameter error",
    102: "end effector (gripper) has a fault",
}

CONTROLLER_ERRORS = {
    1: "emergency stop button pushed",
    2: "emergency IO triggered",
    3: "three-state switch emergency stop",
    21: "kinematic error",
    22: "self-collision",
    23: "joint angle limit",
    24: "speed limit",
    25: "planning error",
    31: "collision (abnormal current)",
    35: "safety boundary limit",
    38: "abnormal joint angle",
    40: "no IK solution",
}

CONTROLLER_WARNINGS = {
    11: "controller buffer full",
    12: "instruction parameter error",
    13: "instruction does not exist",
    14: "instruction has no solution",
    15: "modbus buffer full",
}


def _sdk_title(kind: str, code: int) -> str | None:
    try:
        from xarm.core.config import x_code

        return getattr(x_code, kind)(code).title["en"]
    except Exception:  # the SDK's table is a convenience; never fail on it
        return None


def describe_controller_error(code: int) -> str:
    """Readable text for a controller error code, e.g. `C35 safety boundary limit`."""
    if code == 0:
        return ""
    text = CONTROLLER_ERRORS.get(code) or _sdk_title("ControllerError", code) or "controller error"
    return f"C{code} {text}"


def describe_controller_warning(code: int) -> str:
    """Readable text for a controller warning code, e.g. `W14 instruction has no solution`."""
    if code == 0:
        return ""
    text = CONTROLLER_WARNINGS.get(code) or _sdk_title("ControllerWarn", code) or "controller warning"
    return f"W{code} {text}"


def describe_api_code(code: int) -> str:
    """Readable text for an SDK return code."""
    return f"API code {code}: {API_CODES.get(code, 'unknown')}"
