"""AgileX Piper arms as a chi0 `Robot`, through AgileX's `piper_sdk` (`pip install 'chi0[piper]'`).

One `PiperArm` per CAN channel; `PiperRobot` puts one or two of them (and optional cameras) behind the
`Robot` protocol in chi0's dual-arm layout `[left j1..j6, left gripper, right j1..j6, right gripper]`
(the joint order `chi0 data mirror --robot piper` maps). Units at this boundary are chi0's: radians and
a gripper opening in [0, 1]; the SDK's are 0.001° and µm (0.001 mm) of gripper stroke.

What the driver guarantees, because a real arm is on the other end:

* `connect()` enables the motors and waits — with a timeout — until every joint driver reports
  enabled and joint feedback flows; a channel that does not exist fails with one line naming it.
* every command is clamped to the arm's documented joint limits (the SDK's `JointCtrl` table) and
  the gripper to its stroke; a non-finite command is never sent (the last command is repeated).
* feedback older than `stale_after_s` means the arm's state is unknown: the driver holds — repeats
  the last command it sent, never extrapolates — counts the tick and reports it once per episode;
  `info["feedback_stale"]` tells the caller.
* `close()` disables the motors and closes the bus; it runs on exit, Ctrl-C or an exception
  (context manager + `atexit`), and is idempotent. Disabling a Piper releases its joints: park it first.
"""

from __future__ import annotations

import atexit
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chi0.deploy.cameras import open_cameras
from chi0.utils import get_logger

__all__ = [
    "PIPER_GRIPPER_STROKE_UM",
    "PIPER_JOINT_LIMITS_RAD",
    "PiperArm",
    "PiperConfig",
    "PiperRobot",
    "parse_piper_spec",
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

PIPER_GRIPPER_STROKE_UM = 70_000
"""Full gripper stroke in the SDK's unit (0.001 mm): `piper_sdk`'s gripper range [0, 0.07] m."""

_MDEG_PER_RAD = 180_000.0 / math.pi
ENABLE_ALL_MOTORS = 7  # the SDK's motor number for "every joint"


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


@dataclass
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
    """Feedback older than this (five 200 Hz feedback periods at the default) counts as lost."""
    speed_percent: int = 100
    """The firmware's motion speed rate (0-100) for joint commands (MOVE J via CAN)."""
    gripper_effort: int = 1000
    """Gripper torque in the SDK's unit (0.001 N·m), 0-5000."""
    cameras: dict[str, str] = field(default_factory=dict)
    """Camera name → device (`/dev/video0`) or `fake`; see `chi0.deploy.cameras`."""
    task: str = ""
    leader: bool = False
    """Leader (master) arms for teleoperation: never enabled or commanded; their state is the joint and
    gripper commands they broadcast (0x155-0x159), which is what a leader arm puts on its CAN bus."""


class PiperArm:
    """One arm on one CAN channel: enable, read feedback in chi0 units, send clamped commands, disable."""

    def __init__(self, name: str, channel: str, config: PiperConfig) -> None:
        self.name, self.channel, self.config = name, channel, config
        self.sdk: Any = None
        self.enabled = False
        self.last_command: np.ndarray | None = None
        self.clamped = 0

    # -- connection --------------------------------------------------------------------------------
    def connect(self) -> None:
        cfg = self.config
        if cfg.interface == "socketcan" and not os.path.exists(f"/sys/class/net/{self.channel}"):
            raise ValueError(f"piper: CAN channel {self.channel!r} (arm {self.name!r}) does not exist; bring it up "
                             f"with `ip link set {self.channel} up type can bitrate {cfg.bitrate}`")
        sdk_cls = _import_sdk()
        # can_auto_init=False + CreateCanBus: the SDK's own hook for choosing the python-can interface.
        sdk = sdk_cls(self.channel, judge_flag=False, can_auto_init=False)
        sdk.CreateCanBus(self.channel, bustype=cfg.interface, expected_bitrate=cfg.bitrate, judge_flag=False)
        if sdk.GetCanBus().recv_bus is None:
            _forget_sdk(self.channel)
            raise ValueError(f"piper: could not open CAN channel {self.channel!r} on interface {cfg.interface!r}")
        sdk.ConnectPort(piper_init=False)
        self.sdk = sdk
        deadline = time.monotonic() + cfg.enable_timeout_s
        while self.feedback_age() >= cfg.stale_after_s:  # first hear the arm: where is it now?
            if time.monotonic() > deadline:
                self._shutdown(disable=False)
                raise TimeoutError(f"piper: no feedback from arm {self.name!r} on CAN channel {self.channel!r} "
                                   f"within {cfg.enable_timeout_s:g} s (powered? CAN cable on that channel?)")
            time.sleep(0.01)
        if cfg.leader:
            log.info("piper: leader arm %s on %s connected (read only)", self.name, self.channel)
            return
        while True:
            sdk.EnableArm(ENABLE_ALL_MOTORS)
            # enable the gripper where it is: an enable at 0 would close it
            sdk.GripperCtrl(sdk.GetArmGripperMsgs().gripper_state.grippers_angle, cfg.gripper_effort, 0x01, 0)
            if all(sdk.GetArmEnableStatus()) and self.feedback_age() < cfg.stale_after_s:
                break
            if time.monotonic() > deadline:
                self._shutdown(disable=True)
                raise TimeoutError(f"piper: arm {self.name!r} on CAN channel {self.channel!r} did not report "
                                   f"enabled within {cfg.enable_timeout_s:g} s (emergency stop engaged? "
                                   f"another controller on the bus?)")
            time.sleep(0.02)
        sdk.MotionCtrl_2(0x01, 0x01, int(cfg.speed_percent), 0x00)  # CAN control, MOVE J, position mode
        self.enabled = True
        self.send(self.state())  # the first target is where the arm is: entering CAN mode never moves it
        log.info("piper: arm %s on %s enabled", self.name, self.channel)

    def close(self) -> None:
        """Disable the motors and gripper, close the bus. Safe to call twice, and before connect."""
        if self.sdk is not None:
            self._shutdown(disable=not self.config.leader)

    def _shutdown(self, *, disable: bool) -> None:
        sdk, self.sdk = self.sdk, None
        try:
            if disable:
                sdk.DisableArm(ENABLE_ALL_MOTORS)
                sdk.GripperCtrl(0, 0, 0x00, 0)
                log.info("piper: arm %s on %s disabled", self.name, self.channel)
        finally:
            self.enabled = False
            sdk.DisconnectPort()
            _forget_sdk(self.channel)

    # -- feedback ----------------------------------------------------------------------------------
    def feedback_age(self) -> float:
        """Seconds since the oldest of the joint and gripper feedback frames (inf before the first)."""
        if self.sdk is None:
            return math.inf
        if self.config.leader:
            stamps = (self.sdk.GetArmJointCtrl().time_stamp, self.sdk.GetArmGripperCtrl().time_stamp)
        else:
            stamps = (self.sdk.GetArmJointMsgs().time_stamp, self.sdk.GetArmGripperMsgs().time_stamp)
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

    # -- commands ----------------------------------------------------------------------------------
    def clamp(self, command: np.ndarray) -> np.ndarray:
        lo, hi = arm_limits()
        out = np.clip(command, lo, hi)
        if not np.array_equal(out, command):
            self.clamped += 1
        return out

    def send(self, command: np.ndarray) -> None:
        """Send `[j1..j6, gripper]` (clamped). Non-finite input repeats the last command instead."""
        if self.config.leader:
            raise RuntimeError(f"piper: arm {self.name!r} on {self.channel!r} is a leader arm: it is read, never commanded")
        command = np.asarray(command, dtype=np.float32)
        if command.shape != (7,):
            raise ValueError(f"piper: arm {self.name!r} command must have shape (7,), got {command.shape}")
        if not np.isfinite(command).all():
            if self.last_command is None:
                return
            command = self.last_command
        command = self.clamp(command)
        self.sdk.JointCtrl(*joints_to_sdk(command[:6]))
        self.sdk.GripperCtrl(round(float(command[6]) * PIPER_GRIPPER_STROKE_UM), self.config.gripper_effort, 0x01, 0)
        self.last_command = command


def arm_limits() -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([lim[0] for lim in PIPER_JOINT_LIMITS_RAD] + [0.0], np.float32)
    hi = np.array([lim[1] for lim in PIPER_JOINT_LIMITS_RAD] + [1.0], np.float32)
    return lo, hi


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
        self.config = config or PiperConfig()
        if not self.config.arms:
            raise ValueError("piper: no arms given (expected e.g. piper:left=can_left,right=can_right)")
        self.arms = [PiperArm(name, ch, self.config) for name, ch in self.config.arms.items()]
        self.cameras: dict[str, Any] = {}
        self.task = self.config.task
        self.steps = 0
        self.stale_ticks = 0
        self.info: dict[str, Any] = {}
        self.done = False
        self.connected = False
        self._stale_reported = False
        self._period = 1.0 / float(self.config.control_rate_hz)
        self._last_state: np.ndarray | None = None

    @property
    def control_period(self) -> float:
        return self._period

    @property
    def action_dim(self) -> int:
        return 7 * len(self.arms)

    @property
    def action_limits(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = arm_limits()
        return np.tile(lo, len(self.arms)), np.tile(hi, len(self.arms))

    def connect(self) -> None:
        if self.connected:
            return
        atexit.register(self.close)
        try:
            for arm in self.arms:
                arm.connect()
            if self.config.cameras:
                self.cameras = open_cameras(self.config.cameras)
        except BaseException:
            self.close()
            raise
        self.connected = True

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> dict[str, Any]:
        """Connect (first call), start a new episode: counters cleared, the arm stays where it is."""
        self.connect()
        self.steps = self.stale_ticks = 0
        self._stale_reported = False
        self.info = {"feedback_stale": False, "stale_ticks": 0}
        return self.observe()

    def _feedback_fresh(self) -> bool:
        return all(arm.feedback_age() < self.config.stale_after_s for arm in self.arms)

    def observe(self) -> dict[str, Any]:
        if not self.connected:
            self.connect()
        fresh = self._feedback_fresh()
        if fresh or self._last_state is None:
            self._last_state = np.concatenate([arm.state() for arm in self.arms])
        obs: dict[str, Any] = {"observation.state": self._last_state.copy(), "task": self.task,
                               "feedback_stale": not fresh}
        for name, cam in self.cameras.items():
            obs[f"observation.images.{name}"] = cam.read()
        return obs

    def act(self, action: np.ndarray) -> None:
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (self.action_dim,):
            raise ValueError(f"piper: action must have shape ({self.action_dim},), got {action.shape}")
        fresh = self._feedback_fresh()
        for i, arm in enumerate(self.arms):
            if fresh:
                arm.send(action[7 * i: 7 * i + 7])
            elif arm.last_command is not None:
                arm.send(arm.last_command)  # hold: repeat what the arm was last told, never a new target
        if not fresh:
            self.stale_ticks += 1
            if not self._stale_reported:
                ages = ", ".join(f"{a.name} {a.feedback_age():.3f} s" for a in self.arms)
                log.warning("piper: feedback stale (%s > %.3f s); holding the last command", ages,
                            self.config.stale_after_s)
                self._stale_reported = True
        elif self._stale_reported:
            log.warning("piper: feedback back after %d stale ticks; commands resume", self.stale_ticks)
            self._stale_reported = False
        self.info = {"feedback_stale": not fresh, "stale_ticks": self.stale_ticks,
                     "clamped": sum(a.clamped for a in self.arms)}
        self.steps += 1

    def close(self) -> None:
        """Disable every arm and close cameras (idempotent; also runs at interpreter exit)."""
        for arm in self.arms:
            try:
                arm.close()
            except Exception as exc:  # keep disabling the other arm
                log.error("piper: closing arm %s failed: %s", arm.name, exc)
        for cam in self.cameras.values():
            cam.close()
        self.cameras = {}
        self.connected = False
        atexit.unregister(self.close)

    def __enter__(self) -> PiperRobot:
        self.connect()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def parse_piper_spec(body: str, **overrides: Any) -> PiperConfig:
    """`left=can_l,right=can_r[,interface=virtual][,rate=50]` → `PiperConfig` (arms in the order given)."""
    arms: dict[str, str] = {}
    opts: dict[str, Any] = {}
    for item in (p for p in body.split(",") if p):
        key, sep, value = item.partition("=")
        if not sep or not value:
            raise ValueError(f"--robot piper: expected NAME=CAN_CHANNEL items, got {item!r}")
        if key in ("left", "right"):
            arms[key] = value
        elif key == "interface":
            opts["interface"] = value
        elif key == "rate":
            opts["control_rate_hz"] = float(value)
        elif key == "stale":
            opts["stale_after_s"] = float(value)
        elif key == "timeout":
            opts["enable_timeout_s"] = float(value)
        elif key == "leader":
            opts["leader"] = value.lower() in ("1", "true", "yes")
        else:
            raise ValueError(f"--robot piper: unknown key {key!r} (left, right, interface, rate, stale, timeout, leader)")
    if not arms:
        raise ValueError("--robot piper: name at least one arm, e.g. piper:left=can_left,right=can_right")
    ordered = {k: arms[k] for k in ("left", "right") if k in arms}
    opts.update({k: v for k, v in overrides.items() if v is not None})
    return PiperConfig(arms=ordered, **opts)
