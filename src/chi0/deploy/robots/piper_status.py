"""Reading a Piper's state through `piper_sdk`: faults, firmware limits, the bus, across SDK versions.

What the arm reports, and what the driver makes of it:

* `arm_faults(sdk)` — every reason the arm must not be commanded now, as short strings: it left CAN
  control (teach button, standby after an e-stop and resume), its status is not normal (e-stop,
  collision, joint communication, limit, over-temperature …), the status frame's `err_code` bits
  (joint angle limit, joint communication) and each joint driver's status bits (collision
  protection, stall, driver error, over-current, over-temperature, low voltage, not enabled).
* `firmware_limits(sdk)` — the joint limits stored in the arm (the SDK's `0x472` query, answered
  with `0x473`), queried one motor at a time. `GetCurrentMotorAngleLimitMaxVel` is read rather
  than `GetAllMotorAngleLimitMaxSpd`: piper_sdk 0.6.2 reuses one receive message object, so the
  "all motors" table there holds six references to the last answer.
* `can_bus_open(sdk)` — whether `CreateCanBus` opened the channel: piper_sdk 0.6.0/0.6.1 keep one
  python-can bus as `.bus`, 0.6.2 a receive and a send bus (`.recv_bus`, `.send_bus`).
* `SendFailures` counts failed frame sends: the SDK logs a failed send and returns nothing, so the
  driver wraps the bus object's `SendCanMessage` to see the status code it returns.
"""

from __future__ import annotations

import math
import time
from typing import Any

__all__ = ["SDK_VERSIONS_TESTED", "SendFailures", "arm_faults", "can_bus_open", "firmware_limits",
           "sdk_version", "status_summary"]

SDK_VERSIONS_TESTED = ("0.6.0", "0.6.1", "0.6.2")
"""piper_sdk versions this driver's tests have run against (the pin in pyproject.toml allows these)."""

CAN_CTRL = 0x01
_TEACH_ACTIVE = (0x01, 0x03, 0x04, 0x05, 0x07)  # recording, executing, paused, resumed, moving to start
_DRIVER_FAULTS = ("collision_status", "stall_status", "driver_error_status", "driver_overcurrent",
                  "driver_overheating", "motor_overheating", "voltage_too_low")


def sdk_version() -> str:
    try:
        from importlib.metadata import version

        return version("piper_sdk")
    except Exception:  # not installed as a distribution (e.g. on sys.path only)
        return "unknown"


def _name(value: Any) -> str:
    n = getattr(value, "name", None)
    return f"{n} (0x{int(value):02X})" if n else f"0x{int(value):02X}"


def status_summary(sdk: Any) -> dict[str, Any]:
    """The status frame (0x2A1) as plain values, for logs, results and the dry run."""
    st = sdk.GetArmStatus()
    s = st.arm_status
    return {"ctrl_mode": _name(s.ctrl_mode), "arm_status": _name(s.arm_status), "mode_feed": _name(s.mode_feed),
            "teach_status": _name(s.teach_status), "motion_status": _name(s.motion_status),
            "err_code": f"0x{int(s.err_code):04X}", "age_s": _age(st.time_stamp),
            "drivers_enabled": list(sdk.GetArmEnableStatus())}


def _age(stamp: float) -> float:
    return math.inf if not stamp or stamp <= 0 else max(0.0, time.time() - float(stamp))


def arm_faults(sdk: Any, *, expect_enabled: bool = True, expect_can_ctrl: bool = True) -> list[str]:
    """Every reason the arm must not be commanded, read from the SDK's last status and driver frames."""
    out: list[str] = []
    s = sdk.GetArmStatus().arm_status
    mode = int(s.ctrl_mode)
    if mode == 0x02:
        out.append("teach mode (the teach button was pressed)")
    elif expect_can_ctrl and mode != CAN_CTRL:
        out.append(f"left CAN control (ctrl_mode {_name(s.ctrl_mode)})")
    if int(s.arm_status) != 0x00:
        out.append(f"arm_status {_name(s.arm_status)}")
    if int(s.teach_status) in _TEACH_ACTIVE:
        out.append(f"teach_status {_name(s.teach_status)}")
    err = int(s.err_code)
    for j in range(6):
        if err & (1 << j):
            out.append(f"j{j + 1} communication error (err_code 0x{err:04X})")
        if err & (1 << (8 + j)):
            out.append(f"j{j + 1} angle limit exceeded (err_code 0x{err:04X})")
    low = sdk.GetArmLowSpdInfoMsgs()
    for j in range(1, 7):
        foc = getattr(low, f"motor_{j}").foc_status
        for flag in _DRIVER_FAULTS:
            if getattr(foc, flag, False):
                out.append(f"j{j} {flag.replace('_status', '').replace('_', ' ')}")
        if expect_enabled and not foc.driver_enable_status:
            out.append(f"j{j} driver not enabled")
    return out


def firmware_limits(sdk: Any, timeout_s: float = 0.5) -> list[tuple[float, float] | None]:
    """The joint limits stored in the firmware, in radians per joint (None where it did not answer)."""
    out: list[tuple[float, float] | None] = []
    for motor in range(1, 7):
        before = sdk.GetCurrentMotorAngleLimitMaxVel().time_stamp
        sdk.SearchMotorMaxAngleSpdAccLimit(motor, 0x01)
        deadline = time.monotonic() + timeout_s
        got = None
        while time.monotonic() < deadline:
            fb = sdk.GetCurrentMotorAngleLimitMaxVel()
            lim = fb.current_motor_angle_limit_max_vel
            if fb.time_stamp != before and int(lim.motor_num) == motor:
                lo, hi = math.radians(lim.min_angle_limit / 10.0), math.radians(lim.max_angle_limit / 10.0)
                got = (lo, hi) if hi > lo else None  # an unset table answers 0/0: not a limit
                break
            time.sleep(0.005)
        out.append(got)
    return out


def can_bus_open(sdk: Any) -> bool:
    bus = sdk.GetCanBus()
    if bus is None:
        return False
    if hasattr(bus, "recv_bus"):  # piper_sdk 0.6.2
        return bus.recv_bus is not None and getattr(bus, "send_bus", bus.recv_bus) is not None
    return getattr(bus, "bus", None) is not None  # piper_sdk 0.6.0 / 0.6.1


class SendFailures:
    """Counts failed sends (total and in a row) by wrapping the SDK bus object's `SendCanMessage`."""

    def __init__(self, sdk: Any) -> None:
        self.total = 0
        self.in_a_row = 0
        self.last_status: Any = None
        bus = sdk.GetCanBus()
        ok = bus.CAN_STATUS.SEND_MESSAGE_SUCCESS
        original = bus.SendCanMessage

        def counted(*args: Any, **kwargs: Any) -> Any:
            status = original(*args, **kwargs)
            if status is ok:
                self.in_a_row = 0
            else:
                self.total += 1
                self.in_a_row += 1
                self.last_status = status
            return status

        bus.SendCanMessage = counted
