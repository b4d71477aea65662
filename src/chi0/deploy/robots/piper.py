"""AgileX Piper arms as a chi0 `Robot`, through AgileX's `piper_sdk` (`pip install 'chi0[piper]'`).

One `PiperArm` per CAN channel; `PiperRobot` puts one or two of them (and optional cameras) behind the
`Robot` protocol in chi0's dual-arm layout `[left j1..j6, left gripper, right j1..j6, right gripper]`
(the joint order `chi0 data mirror --robot piper` maps). Units at this boundary are chi0's: radians and
a gripper opening in [0, 1]; the SDK's are 0.001° and µm (0.001 mm) of gripper stroke.

What the driver guarantees, because a real arm is on the other end (docs/deploy.md, "Piper"):

* **Connect** opens and checks the cameras first, then each arm: feedback must flow, the arm must be
  out of teach mode and fault-free (an arm left in a quick stop *at its rest pose* is reset; one
  raised is refused), the firmware's stored joint limits are read, the motors are enabled in a
  loop until every driver reports enabled, and CAN control is confirmed by the status frame.
* **Every command** is clamped to the tighter of the SDK's `JointCtrl` table and the firmware's
  limits, and rate-limited to `max_joint_speed_rad_s` from the last command actually sent (so
  the end of a hold ramps instead of jumping); `MotionCtrl_2` (CAN control, MOVE J, the speed
  rate) is re-sent before each command as the SDK demos and piper_ros do.
* **Every tick reads the status**: a fault (teach button, e-stop, collision, err_code, a joint
  driver's error bits), a lost bus (no feedback for `bus_timeout_s`, or `max_send_errors` failed
  sends in a row), a hold on stale feedback longer than `max_hold_s`, a camera whose frame stops
  changing for `camera_timeout_s`, or an uncaught exception in any thread makes the robot hold
  and end the episode (`done`, `fault` and `info["stopped"]` carry the reason).
* **Stopping** (`close()`, also on Ctrl-C, SIGTERM, an exception and at exit) is: move to
  `rest_pose` at `park_speed_rad_s`, then the SDK's quick stop (damped joints, not a bare
  disable), then disable — repeated until every driver reports disabled or `disable_timeout_s`
  passes, which is logged as an error. A disabled Piper drops under gravity: it is never disabled
  raised. Between episodes of one run the arms stay enabled and hold their pose.
"""

from __future__ import annotations

import atexit
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chi0.deploy.robots.cameras import check_camera_frames, open_cameras
from chi0.deploy.robots.guards import StopGuard, signals_deferred
from chi0.deploy.robots.piper_status import (
    SDK_VERSIONS_TESTED,
    SendFailures,
    arm_faults,
    can_bus_open,
    firmware_limits,
    sdk_version,
    status_summary,
)
from chi0.keys import STATE_KEY
from chi0.utils import get_logger

__all__ = [
    "PIPER_GRIPPER_STROKE_UM",
    "PIPER_JOINT_LIMITS_RAD",
    "PIPER_REST_POSE_RAD",
    "PiperArm",
    "PiperConfig",
    "PiperRobot",
    "parse_piper_spec",
    "piper_dry_run",
    "piper_sdk_available",
]

log = get_logger(__name__)

PIPER_JOINT_LIMITS_RAD: tuple[tuple[float, float], ...] = (
    (-2.6179, 2.6179),  # j1 base yaw        [-150°, 150°]
    (0.0, 3.14),  # j2 shoulder pitch         [0°, 180°]
    (-2.967, 0.0),  # j3 elbow pitch          [-170°, 0°]
    (-1.745, 1.745),  # j4 forearm roll       [-100°, 100°]
    (-1.22, 1.22),  # j5 wrist pitch          [-70°, 70°]
    (-2.09439, 2.09439),  # j6 wrist roll     [-120°, 120°]
)
"""The joint ranges documented in `piper_sdk`'s `C_PiperInterface_V2.JointCtrl` (radians)."""

PIPER_REST_POSE_RAD: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
"""The Piper's zero pose: folded onto its base, where it rests unpowered (the SDK's go-zero demo
target, `JointCtrl(0, 0, 0, 0, 0, 0)`). Parking here before disabling is what keeps it from falling."""

PIPER_GRIPPER_STROKE_UM = 70_000
"""Full gripper stroke in the SDK's unit (0.001 mm): `piper_sdk`'s gripper range [0, 0.07] m."""

_MDEG_PER_RAD = 180_000.0 / math.pi
ENABLE_ALL_MOTORS = 7  # the SDK's motor number for "every joint"
GRAVITY_JOINTS = (1, 2, 4)  # j2, j3, j5: what a disabled arm drops on


def piper_sdk_available() -> bool:
    try:
        import can  # noqa: F401
        import piper_sdk  # noqa: F401
    except ImportError:
        return False
    return True


def _import_sdk() -> Any:
    try:
        from piper_sdk import C_PiperInterface_V2
    except ImportError as exc:
        raise ImportError(f"piper: the Piper driver needs piper_sdk and python-can: "
                          f"pip install 'chi0[piper]' ({exc})") from exc
    return C_PiperInterface_V2


def joints_to_sdk(rad: np.ndarray) -> list[int]:
    """Radians → the SDK's integer 0.001° (after clamping to the documented limits)."""
    return [round(float(v) * _MDEG_PER_RAD) for v in rad]


def joints_from_sdk(mdeg: list[int]) -> np.ndarray:
    return np.asarray(mdeg, dtype=np.float64) / _MDEG_PER_RAD


class PiperFault(RuntimeError):
    """The arm cannot be (or stay) commanded: the message says why, in one line."""

    one_line = True  # the CLI prints it as `chi0: error: ...`, without a traceback


@dataclass(frozen=True)
class PiperConfig:
    """One Piper arm (or a pair). Defaults suit a 1 Mbit/s SocketCAN adapter per arm at 50 Hz."""

    arms: dict[str, str] = field(default_factory=lambda: {"left": "can_left", "right": "can_right"})
    """Arm name → CAN channel, in layout order (left first)."""
    interface: str = "socketcan"
    """python-can interface; `virtual` runs against `chi0.deploy.robots.piper_fake` without hardware."""
    bitrate: int = 1_000_000
    control_rate_hz: float = 50.0
    enable_timeout_s: float = 5.0
    stale_after_s: float = 0.1
    """Feedback older than this (five 200 Hz feedback periods at the default) counts as lost: hold."""
    speed_percent: int = 30
    """The firmware's motion speed rate (1-100) for joint commands (MOVE J via CAN); 30 is piper_ros's."""
    gripper_effort: int = 1000
    """Gripper torque in the SDK's unit (0.001 N·m), 0-5000."""
    max_joint_speed_rad_s: float = 1.5
    """Driver-side joint velocity limit, from the last command sent (covers callers without a safety layer)."""
    max_gripper_speed: float = 2.0
    """Gripper opening change per second (full strokes/s)."""
    max_hold_s: float = 0.5
    """A hold on stale feedback longer than this ends the run with the stop sequence."""
    bus_timeout_s: float = 0.5
    """No feedback frame for this long means the CAN bus is lost: the run ends."""
    max_send_errors: int = 5
    """Failed frame sends in a row that mean the CAN bus is lost."""
    camera_timeout_s: float = 1.0
    """A camera whose frame has not changed for this long (unplugged, frozen) ends the run."""
    rest_pose: tuple[float, ...] = PIPER_REST_POSE_RAD
    """Joint targets (rad) the stop sequence parks at before the quick stop and the disable."""
    park_speed_rad_s: float = 0.5
    park_speed_percent: int = 20
    park_tolerance_rad: float = 0.03
    park_timeout_s: float = 15.0
    damped_settle_s: float = 5.0
    """After the quick stop, wait this long at most for a raised arm to sink to its rest."""
    disable_timeout_s: float = 2.0
    query_firmware_limits: bool = True
    cameras: dict[str, str] = field(default_factory=dict)
    """Camera name → device (`/dev/v4l/by-id/…`, `…@640x480@30`) or `fake`; see `chi0.deploy.robots.cameras`."""
    task: str = ""
    leader: bool = False
    """Leader (master) arms for teleoperation: never enabled or commanded; their state is the joint and
    gripper commands they broadcast (0x155-0x159), which is what a leader arm puts on its CAN bus."""

    def __post_init__(self) -> None:  # a PiperConfig that exists is a valid one (chi0.utils.config)
        if not self.arms:
            raise ValueError("piper: no arms given (expected e.g. piper:left=can_left,right=can_right)")
        if not 1 <= self.speed_percent <= 100:
            raise ValueError(f"piper: speed must be a percentage in 1..100, got {self.speed_percent}")
        if len(self.rest_pose) != 6:
            raise ValueError(f"piper: rest_pose needs 6 joint angles in rad, got {len(self.rest_pose)}")


def _sdk_limits() -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([lim[0] for lim in PIPER_JOINT_LIMITS_RAD] + [0.0], np.float32)
    hi = np.array([lim[1] for lim in PIPER_JOINT_LIMITS_RAD] + [1.0], np.float32)
    return lo, hi


def arm_limits() -> tuple[np.ndarray, np.ndarray]:
    """The SDK table's limits for one arm `[j1..j6, gripper]` (a connected arm may be tighter)."""
    return _sdk_limits()


class PiperArm:
    """One arm on one CAN channel: enable, read feedback and status in chi0 units, send limited commands,
    and stop (park, quick stop, confirmed disable)."""

    def __init__(self, name: str, channel: str, config: PiperConfig) -> None:
        self.name, self.channel, self.config = name, channel, config
        self.sdk: Any = None
        self.enabled = False
        self.last_command: np.ndarray | None = None
        self._last_send_t = 0.0
        self.clamped = 0
        self.rate_limited = 0
        self.limits = _sdk_limits()
        self.firmware_limits: list[tuple[float, float] | None] = []
        self.sends: SendFailures | None = None

    # -- connection --------------------------------------------------------------------------------
    def open(self) -> None:
        """Open the bus and wait for feedback (reads only: nothing is enabled)."""
        cfg = self.config
        if cfg.interface == "socketcan" and not os.path.exists(f"/sys/class/net/{self.channel}"):
            raise ValueError(f"piper: CAN channel {self.channel!r} (arm {self.name!r}) does not exist; bring it up "
                             f"with `bash can_activate.sh {self.channel} {cfg.bitrate} <usb port>` (docs/deploy.md)")
        sdk_cls = _import_sdk()
        # can_auto_init=False + CreateCanBus: the SDK's own hook for choosing the python-can interface.
        sdk = sdk_cls(self.channel, judge_flag=False, can_auto_init=False)
        sdk.CreateCanBus(self.channel, bustype=cfg.interface, expected_bitrate=cfg.bitrate, judge_flag=False)
        if not can_bus_open(sdk):
            _forget_sdk(self.channel)
            raise ValueError(f"piper: could not open CAN channel {self.channel!r} on interface {cfg.interface!r}")
        self.sends = SendFailures(sdk)
        sdk.ConnectPort(piper_init=False)
        self.sdk = sdk
        deadline = time.monotonic() + cfg.enable_timeout_s
        while self.feedback_age() >= cfg.stale_after_s:  # first hear the arm: where is it now?
            if time.monotonic() > deadline:
                self._disconnect()
                raise TimeoutError(f"piper: no feedback from arm {self.name!r} on CAN channel {self.channel!r} "
                                   f"within {cfg.enable_timeout_s:g} s (powered? CAN cable on that channel?)")
            time.sleep(0.01)

    def connect(self) -> None:
        """Open, check, read the firmware limits, enable (confirmed) and take CAN control (confirmed)."""
        cfg = self.config
        self.open()
        sdk = self.sdk
        if cfg.leader:
            log.info("piper: leader arm %s on %s connected (read only)", self.name, self.channel)
            return
        try:
            self._check_before_enable()
            if cfg.query_firmware_limits:
                self._read_firmware_limits()
            deadline = time.monotonic() + cfg.enable_timeout_s
            self.enabled = True  # from the first enable frame on, stopping means the stop sequence
            while True:
                sdk.EnableArm(ENABLE_ALL_MOTORS)
                # enable the gripper where it is: an enable at 0 would close it
                sdk.GripperCtrl(sdk.GetArmGripperMsgs().gripper_state.grippers_angle, cfg.gripper_effort, 0x01, 0)
                if all(sdk.GetArmEnableStatus()) and self.feedback_age() < cfg.stale_after_s:
                    break
                if time.monotonic() > deadline:
                    raise TimeoutError(f"piper: arm {self.name!r} on CAN channel {self.channel!r} did not report "
                                       f"enabled within {cfg.enable_timeout_s:g} s (emergency stop engaged? "
                                       f"another controller on the bus?)")
                time.sleep(0.02)
            while True:  # CAN control, confirmed by the status frame (the arm holds: no target yet)
                sdk.MotionCtrl_2(0x01, 0x01, int(cfg.speed_percent), 0x00)
                if int(sdk.GetArmStatus().arm_status.ctrl_mode) == 0x01:
                    break
                if time.monotonic() > deadline:
                    raise TimeoutError(f"piper: arm {self.name!r} on {self.channel!r} did not enter CAN control "
                                       f"within {cfg.enable_timeout_s:g} s (status: {status_summary(sdk)})")
                time.sleep(0.02)
        except BaseException:
            self.stop()
            raise
        self.send(self.state())  # the first target is where the arm is: entering CAN mode never moves it
        log.info("piper: arm %s on %s enabled (limits %s)", self.name, self.channel,
                 "firmware ∩ SDK" if any(self.firmware_limits) else "SDK table")

    def _check_before_enable(self) -> None:
        sdk = self.sdk
        if int(sdk.GetArmStatus().arm_status.arm_status) == 0x01:  # left in a quick stop (e.g. by our last stop)
            if self.height() > self.config.park_tolerance_rad * 3:
                raise PiperFault(f"piper: arm {self.name!r} on {self.channel!r} is in a quick stop away from its "
                                 f"rest pose ({self.height():.2f} rad up): lower it by hand to rest, then restart")
            log.warning("piper: arm %s is in a quick stop at rest: resetting it before enabling", self.name)
            sdk.MotionCtrl_1(0x02, 0x00, 0x00)  # resume = reset: safe only because it rests on its base
            deadline = time.monotonic() + self.config.enable_timeout_s
            while int(sdk.GetArmStatus().arm_status.arm_status) != 0 and time.monotonic() < deadline:
                time.sleep(0.02)
        faults = arm_faults(sdk, expect_enabled=False, expect_can_ctrl=False)
        if faults:
            raise PiperFault(f"piper: arm {self.name!r} on {self.channel!r} reports {'; '.join(faults)}: "
                             f"not enabling (clear it on the arm, see docs/deploy.md)")

    def _read_firmware_limits(self) -> None:
        self.firmware_limits = firmware_limits(self.sdk)
        lo, hi = _sdk_limits()
        for j, lim in enumerate(self.firmware_limits):
            if lim is not None:
                lo[j], hi[j] = max(lo[j], lim[0]), min(hi[j], lim[1])
        if not all(self.firmware_limits):
            missing = [f"j{j + 1}" for j, lim in enumerate(self.firmware_limits) if lim is None]
            log.warning("piper: arm %s: the firmware did not answer the limit query for %s; using the SDK table there",
                        self.name, ", ".join(missing))
        self.limits = (lo, hi)

    def close(self) -> None:
        """The stop sequence (followers), then close the bus. Safe to call twice, and before connect."""
        if self.sdk is not None:
            if not self.config.leader:
                self.stop()
            self._disconnect()

    def _disconnect(self) -> None:
        sdk, self.sdk = self.sdk, None
        if sdk is not None:
            try:
                sdk.DisconnectPort()
            finally:
                _forget_sdk(self.channel)

    # -- feedback ----------------------------------------------------------------------------------
    def feedback_age(self) -> float:
        """Seconds since the oldest of the joint and gripper feedback frames (inf before the first)."""
        if self.sdk is None:
            return math.inf
        if self.config.leader:
            stamps = (self.sdk.GetArmJointCtrl().time_stamp, self.sdk.GetArmGripperCtrl().time_stamp)
        else:
            stamps = (self.sdk.GetArmJointMsgs().time_stamp, self.sdk.GetArmGripperMsgs().time_stamp,
                      self.sdk.GetArmStatus().time_stamp)
        if min(stamps) <= 0:
            return math.inf
        return max(0.0, time.time() - min(stamps))

    def state(self) -> np.ndarray:
        """`[j1..j6, gripper]`: radians and the gripper opening in [0, 1]."""
        if self.config.leader:
            js = self.sdk.GetArmJointCtrl().joint_ctrl
            grip_um = self.sdk.GetArmGripperCtrl().gripper_ctrl.grippers_angle
        else:
            js = self.sdk.GetArmJointMsgs().joint_state
            grip_um = self.sdk.GetArmGripperMsgs().gripper_state.grippers_angle
        mdeg = [js.joint_1, js.joint_2, js.joint_3, js.joint_4, js.joint_5, js.joint_6]
        grip = grip_um / PIPER_GRIPPER_STROKE_UM
        return np.append(joints_from_sdk(mdeg), np.clip(grip, 0.0, 1.0)).astype(np.float32)

    def height(self) -> float:
        """How far the gravity-loaded joints are from the rest pose (rad): what a disable would drop."""
        q = self.state()
        rest = self.config.rest_pose
        return float(max(abs(q[j] - rest[j]) for j in GRAVITY_JOINTS))

    def rest_goal(self) -> np.ndarray:
        """The rest pose inside this arm's limits, with the gripper where it is (7 values)."""
        target = np.append(np.asarray(self.config.rest_pose, np.float32), self.state()[6])
        return np.clip(target, *self.limits).astype(np.float32)

    def at(self, goal: np.ndarray, tol: float | None = None) -> bool:
        tol = self.config.park_tolerance_rad if tol is None else tol
        return bool(np.abs(self.state()[:6] - goal[:6]).max() <= tol)

    def drivers_enabled(self) -> bool:
        return self.sdk is not None and any(self.sdk.GetArmEnableStatus())

    def faults(self) -> list[str]:
        if self.sdk is None or self.config.leader:
            return []
        return arm_faults(self.sdk)

    def bus_problem(self) -> str | None:
        """Why the bus counts as lost (no feedback for `bus_timeout_s`, failed sends in a row), or None."""
        cfg = self.config
        age = self.feedback_age()
        if age > cfg.bus_timeout_s:
            return f"CAN bus lost on {self.channel!r} (arm {self.name}): no feedback for {age:.2f} s"
        if self.sends is not None and self.sends.in_a_row >= cfg.max_send_errors:
            return (f"CAN bus lost on {self.channel!r} (arm {self.name}): {self.sends.in_a_row} sends failed in a "
                    f"row ({self.sends.last_status})")
        return None

    # -- commands ----------------------------------------------------------------------------------
    def clamp(self, command: np.ndarray) -> np.ndarray:
        lo, hi = self.limits
        out = np.clip(command, lo, hi)
        if not np.array_equal(out, command):
            self.clamped += 1
        return out

    def send(self, command: np.ndarray, *, speed_rad_s: float | None = None, speed_percent: int | None = None,
             take_control: bool = True) -> None:
        """Send `[j1..j6, gripper]`: clamped, rate-limited from the last command sent. Non-finite input
        repeats the last command. `take_control=False` sends no `MotionCtrl_2` (after a fault the
        driver does not pull the arm back into CAN control)."""
        if self.config.leader:
            raise RuntimeError(f"piper: arm {self.name!r} on {self.channel!r} is a leader arm: it is read, never commanded")
        cfg = self.config
        command = np.asarray(command, dtype=np.float32)
        if command.shape != (7,):
            raise ValueError(f"piper: arm {self.name!r} command must have shape (7,), got {command.shape}")
        if not np.isfinite(command).all():
            if self.last_command is None:
                return
            command = self.last_command
        command = self.clamp(command)
        now = time.monotonic()
        if self.last_command is not None:
            dt = min(max(now - self._last_send_t, 0.0), 2.0 / cfg.control_rate_hz)
            v = cfg.max_joint_speed_rad_s if speed_rad_s is None else speed_rad_s
            step = np.full(7, v * dt, np.float32)
            step[6] = cfg.max_gripper_speed * dt
            limited = np.clip(command, self.last_command - step, self.last_command + step)
            if not np.array_equal(limited, command):
                self.rate_limited += 1
            command = limited
        if take_control:
            self.sdk.MotionCtrl_2(0x01, 0x01, int(cfg.speed_percent if speed_percent is None else speed_percent), 0x00)
        self.sdk.JointCtrl(*joints_to_sdk(command[:6]))
        self.sdk.GripperCtrl(round(float(command[6]) * PIPER_GRIPPER_STROKE_UM), cfg.gripper_effort, 0x01, 0)
        self.last_command = command
        self._last_send_t = now

    def hold(self, *, take_control: bool = True) -> None:
        """Repeat the last command sent (never a new target)."""
        if self.last_command is not None and self.sdk is not None:
            self.send(self.last_command, take_control=take_control)

    # -- stopping ----------------------------------------------------------------------------------
    def can_park(self) -> str | None:
        """Why this arm cannot be driven to its rest pose now (None: it can)."""
        if self.sdk is None or not self.enabled or not all(self.sdk.GetArmEnableStatus()):
            return "not enabled"
        if self.feedback_age() >= self.config.stale_after_s:
            return "no fresh feedback (where the arm is is unknown)"
        mode = int(self.sdk.GetArmStatus().arm_status.ctrl_mode)
        status = int(self.sdk.GetArmStatus().arm_status.arm_status)
        if mode == 0x02:
            return "in teach mode (the operator has it)"
        if status in (0x01, 0x07):
            return "in a quick stop" if status == 0x01 else "in collision protection"
        if self.sends is not None and self.sends.in_a_row >= self.config.max_send_errors:
            return "its sends fail"
        return None

    def stop(self) -> None:
        """This arm alone: park, quick stop, confirmed disable (`PiperRobot` runs both arms together)."""
        stop_arms([self], self.config)


def _park_blocker(arm: PiperArm, cfg: PiperConfig) -> str | None:
    """Why `arm` cannot be parked; stale feedback younger than `bus_timeout_s` is a blip, not a reason."""
    why = arm.can_park()
    if why is not None and why.startswith("no fresh feedback") and arm.feedback_age() < cfg.bus_timeout_s:
        return None
    return why


def stop_arms(arms: list[PiperArm], cfg: PiperConfig) -> dict[str, Any]:
    """The stop sequence for `arms` together: park at the rest pose (limited speed), quick stop
    (damped), then disable until confirmed. Returns what happened per arm (for the result file)."""
    report: dict[str, Any] = {}
    arms = [a for a in arms if a.sdk is not None and not a.config.leader]
    if not arms:
        return report
    with signals_deferred("the stop sequence"):
        period = 1.0 / cfg.control_rate_hz
        # 1. park: to the rest pose at the park speed (arms that cannot be driven are left to step 2)
        parking = {}
        for arm in arms:
            why = _park_blocker(arm, cfg)
            if why is None:
                parking[arm.name] = arm
            else:
                if arm.enabled:
                    log.warning("piper: arm %s not parked: %s; the quick stop lowers it", arm.name, why)
                report[arm.name] = {"parked": False, "why": why}
        deadline = time.monotonic() + cfg.park_timeout_s
        while parking and time.monotonic() < deadline:
            for name, arm in list(parking.items()):
                if arm.feedback_age() >= cfg.stale_after_s and _park_blocker(arm, cfg) is None:
                    arm.hold()  # a feedback blip: hold, and go on once it is back
                    continue
                goal = arm.rest_goal()
                arm.send(goal, speed_rad_s=cfg.park_speed_rad_s, speed_percent=cfg.park_speed_percent)
                settled = arm.last_command is not None and np.allclose(arm.last_command[:6], goal[:6], atol=1e-4)
                if settled and arm.at(goal):
                    report[name] = {"parked": True}
                    del parking[name]
                elif (why := _park_blocker(arm, cfg)) is not None:
                    report[name] = {"parked": False, "why": why}
                    log.error("piper: arm %s: parking interrupted: %s", name, why)
                    del parking[name]
            time.sleep(period)
        for name, arm in parking.items():
            report[name] = {"parked": False, "why": f"not at rest within {cfg.park_timeout_s:g} s"}
            log.error("piper: arm %s did not reach its rest pose within %g s (%.2f rad up)",
                      name, cfg.park_timeout_s, arm.height())
        # 2. quick stop: damped joints (the SDK maintainers' advice over a bare disable); an arm left
        #    raised (not parked) sinks to its rest under damping before it is disabled
        live = [a for a in arms if a.enabled and a.drivers_enabled()]
        for arm in live:
            arm.sdk.MotionCtrl_1(0x01, 0x00, 0x00)
            report.setdefault(arm.name, {})["damped"] = True
        sinking = [a for a in live if a.sends is None or a.sends.in_a_row < cfg.max_send_errors]
        deadline = time.monotonic() + cfg.damped_settle_s
        while time.monotonic() < deadline and any(
                a.feedback_age() < cfg.bus_timeout_s and a.height() > cfg.park_tolerance_rad for a in sinking):
            time.sleep(period)
        # 3. disable, confirmed
        deadline = time.monotonic() + cfg.disable_timeout_s
        pending = [a for a in arms if a.enabled]
        while pending:
            for arm in pending:
                arm.sdk.DisableArm(ENABLE_ALL_MOTORS)
                arm.sdk.GripperCtrl(0, 0, 0x00, 0)
            time.sleep(0.02)
            still = []
            for arm in pending:
                fresh = arm.feedback_age() < cfg.stale_after_s
                if fresh and not any(arm.sdk.GetArmEnableStatus()):
                    arm.enabled = False
                    report.setdefault(arm.name, {})["disabled"] = True
                    log.info("piper: arm %s on %s parked, damped and disabled", arm.name, arm.channel)
                else:
                    still.append(arm)
            pending = still
            if pending and time.monotonic() > deadline:
                for arm in pending:
                    report.setdefault(arm.name, {})["disabled"] = False
                    log.error("piper: ARM %s ON %s DID NOT CONFIRM DISABLED within %g s (feedback age %.2f s): "
                              "check it, power it off at its switch", arm.name.upper(), arm.channel,
                              cfg.disable_timeout_s, arm.feedback_age())
                    arm.enabled = False
                break
    return report


def _forget_sdk(channel: str) -> None:
    """`C_PiperInterface_V2` is a per-channel singleton: drop ours so a reconnect starts clean."""
    try:
        from piper_sdk import C_PiperInterface_V2
    except ImportError:
        return
    with C_PiperInterface_V2._lock:
        C_PiperInterface_V2._instances.pop(channel, None)


class PiperRobot:
    """One or two Piper arms (plus cameras) as a chi0 `Robot`; use it as a context manager."""

    def __init__(self, config: PiperConfig | None = None) -> None:
        self.config = config or PiperConfig()  # validated when built
        self.arms = [PiperArm(name, ch, self.config) for name, ch in self.config.arms.items()]
        self.cameras: dict[str, Any] = {}
        self.task = self.config.task
        self.steps = 0
        self.stale_ticks = 0
        self.info: dict[str, Any] = {}
        self.fault: str | None = None
        self.stop_report: dict[str, Any] = {}
        self.connected = False
        self._stale_reported = False
        self._hold_since: float | None = None
        self._period = 1.0 / float(self.config.control_rate_hz)
        self._last_state: np.ndarray | None = None
        self._guard = StopGuard(self._thread_died)

    @property
    def control_period(self) -> float:
        return self._period

    @property
    def action_dim(self) -> int:
        return 7 * len(self.arms)

    @property
    def camera_names(self) -> list[str]:
        return list(self.config.cameras)

    @property
    def action_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-arm limits (the firmware's where they are tighter, once connected)."""
        return (np.concatenate([a.limits[0] for a in self.arms]), np.concatenate([a.limits[1] for a in self.arms]))

    @property
    def done(self) -> bool:
        """True once a fault ended the episode (the control loop stops on it)."""
        return self.fault is not None

    def connect(self) -> None:
        """Cameras first (opened and giving frames), then each arm; any failure stops what was enabled."""
        if self.connected:
            return
        atexit.register(self.close)
        self._guard.install()
        try:
            if self.config.cameras:
                self.cameras = open_cameras(self.config.cameras)
                check_camera_frames(self.cameras)
            for arm in self.arms:
                arm.connect()
        except BaseException:
            self.close()
            raise
        self.connected = True

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> dict[str, Any]:
        """Connect (first call), start a new episode: counters cleared, the arm stays where it is."""
        self.connect()
        self._check(time.monotonic())  # between episodes nobody ticks: read the status now
        if self.fault is not None:
            raise PiperFault(f"piper: not starting an episode: {self.fault}")
        self.steps = self.stale_ticks = 0
        self._stale_reported = False
        self._hold_since = None
        self.info = {"feedback_stale": False, "stale_ticks": 0, "stopped": None}
        return self.observe()

    def end_episode(self) -> None:
        """Between episodes: the arms stay enabled at their last target (one connection per run)."""
        log.info("piper: episode over after %d ticks; arms hold their pose", self.steps)

    def _thread_died(self, reason: str) -> None:
        self._set_fault(reason)

    def _set_fault(self, reason: str) -> None:
        if self.fault is None:
            self.fault = reason
            log.error("piper: stopping the run: %s", reason)

    def _feedback_fresh(self) -> bool:
        return all(arm.feedback_age() < self.config.stale_after_s for arm in self.arms)

    def _check(self, now: float) -> None:
        """Status, bus and camera checks of one tick: the first problem becomes the run's fault."""
        for arm in self.arms:
            problem = arm.bus_problem()
            if problem:
                self._set_fault(problem)
                return
            faults = arm.faults()
            if faults and arm.feedback_age() < self.config.stale_after_s:
                self._set_fault(f"arm {arm.name} on {arm.channel!r}: {'; '.join(faults)}")
                return
        if self._hold_since is not None and now - self._hold_since > self.config.max_hold_s:
            self._set_fault(f"feedback stale for {now - self._hold_since:.2f} s (> max_hold_s "
                            f"{self.config.max_hold_s:g} s)")
        for name, cam in self.cameras.items():
            age = cam.frame_age()
            if age > self.config.camera_timeout_s:
                self._set_fault(f"camera {name!r}: no new frame for {age:.2f} s (unplugged or frozen?)")
                return

    def observe(self) -> dict[str, Any]:
        if not self.connected:
            self.connect()
        fresh = self._feedback_fresh()
        if fresh or self._last_state is None:
            self._last_state = np.concatenate([arm.state() for arm in self.arms])
        obs: dict[str, Any] = {STATE_KEY: self._last_state.copy(), "task": self.task,
                               "feedback_stale": not fresh}
        for name, cam in self.cameras.items():
            obs[f"observation.images.{name}"] = cam.read()
        return obs

    def act(self, action: np.ndarray) -> None:
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (self.action_dim,):
            raise ValueError(f"piper: action must have shape ({self.action_dim},), got {action.shape}")
        now = time.monotonic()
        self._check(now)
        fresh = self._feedback_fresh()
        if self.fault is not None:  # hold where the arm was told to be; no new target, no taking control
            for arm in self.arms:
                arm.hold(take_control=False)
        else:
            for i, arm in enumerate(self.arms):
                if fresh:
                    arm.send(action[7 * i: 7 * i + 7])
                else:
                    arm.hold()  # repeat what the arm was last told, never a new target
        if not fresh:
            self.stale_ticks += 1
            self._hold_since = self._hold_since or now
            if not self._stale_reported:
                ages = ", ".join(f"{a.name} {a.feedback_age():.3f} s" for a in self.arms)
                log.warning("piper: feedback stale (%s > %.3f s); holding the last command", ages,
                            self.config.stale_after_s)
                self._stale_reported = True
        else:
            self._hold_since = None
            if self._stale_reported:
                log.warning("piper: feedback back after %d stale ticks; commands resume (ramped)", self.stale_ticks)
                self._stale_reported = False
        self.info = {"feedback_stale": not fresh, "stale_ticks": self.stale_ticks,
                     "clamped": sum(a.clamped for a in self.arms),
                     "rate_limited": sum(a.rate_limited for a in self.arms),
                     "send_errors": sum(a.sends.total for a in self.arms if a.sends is not None),
                     "stopped": self.fault}
        self.steps += 1

    def status(self) -> dict[str, Any]:
        """Each arm's status frame, faults, feedback age and limits (the dry run prints this)."""
        out: dict[str, Any] = {"piper_sdk": sdk_version()}
        for arm in self.arms:
            if arm.sdk is None:
                continue
            lo, hi = arm.limits
            out[arm.name] = {
                "channel": arm.channel, "leader": arm.config.leader, "status": status_summary(arm.sdk),
                "faults": arm.faults() if arm.enabled else arm_faults(arm.sdk, expect_enabled=False,
                                                                      expect_can_ctrl=False),
                "feedback_age_s": round(arm.feedback_age(), 4), "state": [round(float(v), 4) for v in arm.state()],
                "firmware_limits_rad": [None if lim is None else [round(lim[0], 4), round(lim[1], 4)]
                                        for lim in arm.firmware_limits],
                "limits_rad": [[round(float(a), 4), round(float(b), 4)] for a, b in zip(lo, hi)],
                "firmware": arm.sdk.GetPiperFirmwareVersion(),
            }
        return out

    def close(self) -> None:
        """The stop sequence for every arm (idempotent; also runs at interpreter exit), then cameras."""
        try:
            self.stop_report = stop_arms(self.arms, self.config) or self.stop_report
        except Exception as exc:
            log.error("piper: the stop sequence failed: %s", exc)
        for arm in self.arms:
            try:
                arm._disconnect()
            except Exception as exc:  # keep closing the other arm
                log.error("piper: closing arm %s failed: %s", arm.name, exc)
        for cam in self.cameras.values():
            cam.close()
        self.cameras = {}
        self.connected = False
        self._guard.remove()
        atexit.unregister(self.close)

    def __enter__(self) -> PiperRobot:
        self.connect()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def piper_dry_run(config: PiperConfig) -> dict[str, Any]:
    """Connect without enabling: read each arm's status, faults, firmware limits and version (and
    check the cameras give frames). Nothing moves; the arms stay as they are."""
    robot = PiperRobot(config)
    cams: dict[str, Any] = {}
    try:
        if config.cameras:
            cams = open_cameras(config.cameras)
            check_camera_frames(cams)
        for arm in robot.arms:
            arm.open()
            if config.query_firmware_limits and not config.leader:
                arm._read_firmware_limits()
            arm.sdk.SearchPiperFirmwareVersion()
        time.sleep(0.1)
        out = robot.status()
        out["cameras"] = {name: list(cam.read().shape) for name, cam in cams.items()}
        if out["piper_sdk"] not in SDK_VERSIONS_TESTED:
            out["warning"] = f"piper_sdk {out['piper_sdk']} is not one of the tested {', '.join(SDK_VERSIONS_TESTED)}"
        return out
    finally:
        for cam in cams.values():
            cam.close()
        for arm in robot.arms:
            arm._disconnect()


_SPEC_KEYS = {
    "interface": ("interface", str), "rate": ("control_rate_hz", float), "stale": ("stale_after_s", float),
    "timeout": ("enable_timeout_s", float), "speed": ("speed_percent", int),
    "max_speed": ("max_joint_speed_rad_s", float), "hold": ("max_hold_s", float), "bus": ("bus_timeout_s", float),
    "park_speed": ("park_speed_rad_s", float), "park_percent": ("park_speed_percent", int),
    "camera_timeout": ("camera_timeout_s", float),
}


def parse_piper_spec(body: str, **overrides: Any) -> PiperConfig:
    """`left=can_l,right=can_r[,interface=virtual][,rate=50][,speed=30][,rest=0:0:0:0:0:0]…` → `PiperConfig`."""
    arms: dict[str, str] = {}
    opts: dict[str, Any] = {}
    for item in (p for p in body.split(",") if p):
        key, sep, value = item.partition("=")
        if not sep or not value:
            raise ValueError(f"--robot piper: expected KEY=VALUE items, got {item!r}")
        try:
            if key in ("left", "right"):
                arms[key] = value
            elif key in _SPEC_KEYS:
                name, kind = _SPEC_KEYS[key]
                opts[name] = kind(value)
            elif key == "leader":
                opts["leader"] = value.lower() in ("1", "true", "yes")
            elif key == "rest":
                rest = tuple(float(v) for v in value.split(":"))
                if len(rest) != 6:
                    raise ValueError(f"6 joint angles in rad separated by ':' expected, got {len(rest)}")
                opts["rest_pose"] = rest
            else:
                raise ValueError(f"unknown key {key!r} (left, right, leader, rest, {', '.join(_SPEC_KEYS)})")
        except ValueError as exc:
            raise ValueError(f"--robot piper: {item!r}: {exc}") from None
    if not arms:
        raise ValueError("--robot piper: name at least one arm, e.g. piper:left=can_left,right=can_right")
    ordered = {k: arms[k] for k in ("left", "right") if k in arms}
    opts.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return PiperConfig(arms=ordered, **opts)
    except ValueError as exc:  # the config's own check, named as the flag the value came from
        raise ValueError(f"--robot {exc}") from None
