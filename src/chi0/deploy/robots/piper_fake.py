"""A fake Piper firmware on a python-can `virtual` channel: the driver's tests and dry runs.

It answers like the arm's controller does on its CAN bus, with frames laid out by `piper_sdk`'s own
protocol code (`C_PiperParserV2` decodes the commands; its `ConvertToList_*` helpers and `CanIDPiper`
ids build the feedback), so the driver under test reads the SDK's frames, not ours. It is strict
where a real arm punishes a driver:

* `0x471` enable/disable → every joint driver's enable bit (bit 6 of the low-speed feedback status).
  An enabled arm that is **disabled falls**: the gravity-loaded joints (j2, j3, j5) move toward the
  table (0, the Piper's zero/rest pose) at `fall_rad_s` (a dropped arm, about 4 rad/s), and every
  disable records how high the arm was (`disable_heights`) and how far it then fell (`fell_rad`).
  The arm rests where it was put until it is first enabled (a powered-off arm sits on its stand).
* `0x150` motion control 1: `0x01` is the quick stop — the joints go into damping and the raised
  joints sink toward the table at `damped_rad_s`; `0x02` resets (clears faults and disables:
  the arm drops, as the SDK warns). No enable is accepted during a quick stop.
* `0x151` motion control 2 → CAN control mode and the speed rate (`speed_percent`): the joints move
  toward their `0x155-0x157` targets with a first-order lag (`tau_s`) capped at
  `speed_percent / 100 × max_speed_rad_s`. Joint targets count only in CAN control mode.
* `0x472` limit queries → `0x473` answers from `limits_ddeg` (0.1°) and `max_speed_rad_s`;
  `0x4AF` firmware query → the `firmware` string.
* feedback at `rate_hz`: status `0x2A1` (ctrl_mode, arm_status, teach_status, motion_status,
  err_code), joints `0x2A5-0x2A7` (0.001°), gripper `0x2A8` (µm); drivers `0x261-0x266`
  (enable, collision, driver error … bits) every `low_speed_every`-th cycle.

Faults for tests: `mute()` stops all feedback (a cable pulled), `press_teach()` /
`press_estop()` are the buttons on the arm, `inject(arm_status=, err_code=, foc_bits=)` sets
status bits, `answer_enable=False` never enables.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["GRAVITY_JOINTS", "FakePiperFirmware", "FirmwareEvent"]

GRAVITY_JOINTS = (1, 2, 4)
"""Indices of the joints gravity pulls down (j2 shoulder, j3 elbow, j5 wrist pitch)."""

_MDEG_PER_RAD = 180_000.0 / math.pi
_SDK_LIMITS_DDEG = ((-1500, 1500), (0, 1800), (-1700, 0), (-1000, 1000), (-700, 700), (-1200, 1200))

STANDBY, CAN_CTRL, TEACHING = 0x00, 0x01, 0x02
ARM_NORMAL, ARM_ESTOP, ARM_COLLISION = 0x00, 0x01, 0x07


@dataclass
class FirmwareEvent:
    t: float
    kind: str  # "enable" | "disable" | "mode" | "estop" | "reset"
    detail: dict[str, Any] = field(default_factory=dict)


class FakePiperFirmware:
    """Runs on `channel` (python-can `virtual`) in a background thread until `stop()`."""

    def __init__(self, channel: str, *, rate_hz: float = 200.0, tau_s: float = 0.05,
                 initial_joints_mdeg: list[int] | None = None, answer_enable: bool = True,
                 leader: bool = False, max_speed_rad_s: float = 3.0, fall_rad_s: float = 4.0,
                 damped_rad_s: float = 0.6, limits_ddeg: list[tuple[int, int]] | None = None,
                 firmware: str = "S-V1.7-3", low_speed_every: int = 4) -> None:
        import can
        from piper_sdk import C_PiperParserV2, CanIDPiper, PiperMessage

        self._can, self._ids, self._msg_cls = can, CanIDPiper, PiperMessage
        self.parser = C_PiperParserV2()
        self.channel = channel
        self.period = 1.0 / rate_hz
        self.tau_s = tau_s
        self.answer_enable = answer_enable
        self.leader = leader
        """A leader arm: broadcasts its joints as control frames (0x155-0x159); set `joints` to move it."""
        self.max_speed_rad_s = max_speed_rad_s
        self.fall_rad_s = fall_rad_s
        self.damped_rad_s = damped_rad_s
        self.limits_ddeg = list(limits_ddeg or _SDK_LIMITS_DDEG)
        self.firmware = firmware
        self.low_speed_every = max(1, int(low_speed_every))
        """Driver (0x261-0x266) frames go out every this many feedback cycles: they are the slow ones."""
        self._cycle = 0
        self.joints = np.asarray(initial_joints_mdeg or [0, 30_000, -30_000, 0, 0, 0], dtype=np.float64)
        self.targets = self.joints.copy()
        self.gripper = 0.0  # µm
        self.gripper_target = 0.0
        self.enabled = False
        self.ever_enabled = False
        self.estop = False
        self.ctrl_mode = STANDBY
        self.speed_percent = 0
        self.arm_status = ARM_NORMAL
        self.teach_status = 0
        self.err_code = 0
        self.foc_bits = [0] * 6
        self.events: list[FirmwareEvent] = []
        self.commands = 0
        self.mode_frames = 0
        self.max_target_mdeg = np.zeros(6)
        self.min_target_mdeg = np.zeros(6)
        self.disable_heights: list[float] = []
        """Per disable of an enabled arm: how far (rad) the highest gravity joint was from the table."""
        self.fell_rad = 0.0
        """Total motion (rad) of gravity joints falling while disabled: a dropped arm."""
        self.max_joint_speed_rad_s = 0.0
        """Fastest observed joint speed while enabled (a jump the driver commanded shows here)."""
        self._muted = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._pending_limits: list[int] = []
        self._pending_firmware = False
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._thread = threading.Thread(target=self._run, name=f"fake-piper-{channel}", daemon=True)

    def start(self) -> FakePiperFirmware:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.bus.shutdown()

    # -- faults a test injects -----------------------------------------------------------------------
    def mute(self, muted: bool = True) -> None:
        """Stop (or resume) sending feedback: what the driver sees when the cable is pulled."""
        (self._muted.set if muted else self._muted.clear)()

    def press_teach(self, on: bool = True) -> None:
        """The teach button: the arm leaves CAN control and is moved by hand (joint targets ignored)."""
        with self._lock:
            self.ctrl_mode = TEACHING if on else STANDBY
            self.teach_status = 0x01 if on else 0x02

    def press_estop(self) -> None:
        """The arm's emergency-stop: joints damped, commands ignored (as `0x150 0x01`)."""
        with self._lock:
            self._enter_estop()

    def inject(self, *, arm_status: int | None = None, err_code: int | None = None,
               foc_bits: dict[int, int] | None = None) -> None:
        """Set status bits: `arm_status` (0x2A1 byte 1), `err_code` (bytes 6-7), per-motor (1-6) driver
        status bits (0x261-0x266 byte 5; the enable bit 6 is kept by the firmware)."""
        with self._lock:
            if arm_status is not None:
                self.arm_status = arm_status
            if err_code is not None:
                self.err_code = err_code
            for motor, bits in (foc_bits or {}).items():
                self.foc_bits[motor - 1] = bits & ~0x40

    def height_rad(self) -> float:
        """How far the highest gravity-loaded joint is from the table (rad)."""
        return float(max(abs(self.joints[i]) for i in GRAVITY_JOINTS) / _MDEG_PER_RAD)

    def __enter__(self) -> FakePiperFirmware:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # -- the firmware loop ---------------------------------------------------------------------------
    def _run(self) -> None:
        next_t = time.perf_counter()
        last = next_t
        while not self._stop.is_set():
            while (frame := self.bus.recv(timeout=0)) is not None:
                self._handle(frame)
            now = time.perf_counter()
            self._integrate(now - last)
            last = now
            if not self._muted.is_set():
                self._send_leader() if self.leader else self._send_feedback()
            next_t += self.period
            self._stop.wait(max(0.0, next_t - time.perf_counter()))

    def _enter_estop(self) -> None:
        if not self.estop:
            self.estop = True
            self.arm_status = ARM_ESTOP
            self.events.append(FirmwareEvent(time.time(), "estop", {"height_rad": self.height_rad()}))

    def _set_enabled(self, want: bool) -> None:
        if want == self.enabled:
            return
        if not want and self.ever_enabled:
            self.disable_heights.append(self.height_rad())
        self.enabled = want
        self.ever_enabled |= want
        self.targets = self.joints.copy()
        if want:
            self.ctrl_mode = STANDBY if self.ctrl_mode != TEACHING else TEACHING
        self.events.append(FirmwareEvent(time.time(), "enable" if want else "disable",
                                         {"height_rad": self.height_rad()}))

    def _handle(self, frame: Any) -> None:
        ids = self._ids
        cid = frame.arbitration_id
        data = bytes(frame.data)
        with self._lock:
            if cid == ids.ARM_MOTOR_ENABLE_DISABLE_CONFIG.value:
                motor, flag = data[0], data[1]
                if motor in (7, 0xFF) and self.answer_enable:
                    want = flag == 0x02
                    if not (want and self.estop):  # no enable during a quick stop
                        self._set_enabled(want)
                return
            if cid == ids.ARM_MOTION_CTRL_1.value:  # 0x150: the SDK's parser does not decode it
                if data[0] == 0x01:
                    self._enter_estop()
                elif data[0] == 0x02:  # reset: clears every fault and flag, the motors lose power
                    self.estop = False
                    self.arm_status, self.err_code, self.foc_bits = ARM_NORMAL, 0, [0] * 6
                    self._set_enabled(False)
                    self.ctrl_mode = STANDBY
                    self.events.append(FirmwareEvent(time.time(), "reset"))
                return
            if cid == ids.ARM_SEARCH_MOTOR_MAX_SPD_ACC_LIMIT.value:
                if data[1] == 0x01 and 1 <= data[0] <= 6:
                    self._pending_limits.append(data[0])
                return
            if cid == ids.ARM_FIRMWARE_READ.value:
                self._pending_firmware = True
                return
        msg = self._msg_cls()
        if not self.parser.DecodeMessage(frame, msg):
            return
        with self._lock:
            if cid == ids.ARM_MOTION_CTRL_2.value:
                self.mode_frames += 1
                m = msg.arm_motion_ctrl_2
                # the teach button and a quick stop win over the bus; only an enabled arm takes CAN control
                if self.enabled and not self.estop and self.ctrl_mode != TEACHING:
                    if self.ctrl_mode != m.ctrl_mode:
                        self.events.append(FirmwareEvent(time.time(), "mode", {"ctrl_mode": m.ctrl_mode}))
                    self.ctrl_mode = m.ctrl_mode
                    self.speed_percent = int(m.move_spd_rate_ctrl)
            elif cid in (ids.ARM_JOINT_CTRL_12.value, ids.ARM_JOINT_CTRL_34.value, ids.ARM_JOINT_CTRL_56.value):
                j = msg.arm_joint_ctrl
                pair = {ids.ARM_JOINT_CTRL_12.value: (0, j.joint_1, j.joint_2),
                        ids.ARM_JOINT_CTRL_34.value: (2, j.joint_3, j.joint_4),
                        ids.ARM_JOINT_CTRL_56.value: (4, j.joint_5, j.joint_6)}[cid]
                if self._accepts_motion():
                    self.targets[pair[0]], self.targets[pair[0] + 1] = pair[1], pair[2]
                    self.max_target_mdeg = np.maximum(self.max_target_mdeg, self.targets)
                    self.min_target_mdeg = np.minimum(self.min_target_mdeg, self.targets)
                    self.commands += 1
            elif cid == ids.ARM_GRIPPER_CTRL.value and self.enabled:
                self.gripper_target = float(msg.arm_gripper_ctrl.grippers_angle)

    def _accepts_motion(self) -> bool:
        return (self.enabled and not self.estop and self.ctrl_mode == CAN_CTRL
                and self.arm_status not in (ARM_ESTOP, ARM_COLLISION))

    def _integrate(self, dt: float) -> None:
        dt = max(dt, 0.0)
        with self._lock:
            before = self.joints.copy()
            if self.enabled and not self.estop:
                if self._accepts_motion():
                    vmax = max(self.speed_percent, 1) / 100.0 * self.max_speed_rad_s * _MDEG_PER_RAD
                    err = self.targets - self.joints
                    step = err * (1.0 - math.exp(-dt / self.tau_s))
                    self.joints += np.clip(step, -vmax * dt, vmax * dt)
                a = 1.0 - math.exp(-dt / self.tau_s)
                self.gripper += a * (self.gripper_target - self.gripper)
                self.max_joint_speed_rad_s = max(self.max_joint_speed_rad_s, float(
                    np.abs(self.joints - before).max() / _MDEG_PER_RAD / dt) if dt > 0 else 0.0)
            elif self.enabled or self.ever_enabled:  # quick stop (damped) or disabled (falls)
                falling = not self.enabled
                fall = (self.fall_rad_s if falling else self.damped_rad_s) * _MDEG_PER_RAD * dt
                for i in GRAVITY_JOINTS:
                    q = self.joints[i]
                    self.joints[i] = q - math.copysign(min(abs(q), fall), q)
                if falling:
                    self.fell_rad += float(np.abs(self.joints - before).sum() / _MDEG_PER_RAD)

    def _answers(self) -> list[tuple[int, list[int]]]:
        p, ids = self.parser, self._ids
        out: list[tuple[int, list[int]]] = []
        for motor in self._pending_limits:
            lo, hi = self.limits_ddeg[motor - 1]
            spd = round(self.max_speed_rad_s * 1000)
            out.append((ids.ARM_FEEDBACK_CURRENT_MOTOR_ANGLE_LIMIT_MAX_SPD.value,
                        p.ConvertToList_8bit(motor, False) + p.ConvertToList_16bit(hi) + p.ConvertToList_16bit(lo)
                        + p.ConvertToList_16bit(spd, False) + [0]))
        self._pending_limits = []
        if self._pending_firmware:
            text = self.firmware.encode()[:8].ljust(8, b"\x00")
            out.append((ids.ARM_FIRMWARE_READ.value, list(text)))
            self._pending_firmware = False
        return out

    def _send_leader(self) -> None:
        p, ids = self.parser, self._ids
        q = [round(v) for v in self.joints]
        self._send([(ids.ARM_JOINT_CTRL_12.value, p.ConvertToList_32bit(q[0]) + p.ConvertToList_32bit(q[1])),
                    (ids.ARM_JOINT_CTRL_34.value, p.ConvertToList_32bit(q[2]) + p.ConvertToList_32bit(q[3])),
                    (ids.ARM_JOINT_CTRL_56.value, p.ConvertToList_32bit(q[4]) + p.ConvertToList_32bit(q[5])),
                    (ids.ARM_GRIPPER_CTRL.value, p.ConvertToList_32bit(round(self.gripper))
                     + p.ConvertToList_16bit(1000, False) + p.ConvertToList_8bit(0x01, False) + [0])])

    def _send(self, frames: list[tuple[int, list[int]]]) -> None:
        for cid, data in frames:
            try:
                self.bus.send(self._can.Message(arbitration_id=cid, data=data, is_extended_id=False))
            except self._can.CanError:
                return

    def _send_feedback(self) -> None:
        p, ids = self.parser, self._ids
        with self._lock:
            q = [round(v) for v in self.joints]
            moving = bool(np.abs(self.targets - self.joints).max() > 50) if self._accepts_motion() else False
            status = [self.ctrl_mode, self.arm_status, 0x01, self.teach_status, int(moving), 0]
            err, foc = self.err_code, [b | (0x40 if self.enabled else 0) for b in self.foc_bits]
            answers = self._answers()
        frames = [
            (ids.ARM_STATUS_FEEDBACK.value, [p.ConvertToList_8bit(v, False)[0] for v in status]
             + p.ConvertToList_16bit(err, False)),
            (ids.ARM_JOINT_FEEDBACK_12.value, p.ConvertToList_32bit(q[0]) + p.ConvertToList_32bit(q[1])),
            (ids.ARM_JOINT_FEEDBACK_34.value, p.ConvertToList_32bit(q[2]) + p.ConvertToList_32bit(q[3])),
            (ids.ARM_JOINT_FEEDBACK_56.value, p.ConvertToList_32bit(q[4]) + p.ConvertToList_32bit(q[5])),
            (ids.ARM_GRIPPER_FEEDBACK.value, p.ConvertToList_32bit(round(self.gripper))
             + p.ConvertToList_16bit(0) + p.ConvertToList_8bit(0x40 if self.enabled else 0, False) + [0]),
        ]
        self._cycle += 1
        for m in range(6 if self._cycle % self.low_speed_every == 1 or self.low_speed_every == 1 else 0):
            cid = getattr(ids, f"ARM_INFO_LOW_SPD_FEEDBACK_{m + 1}").value
            frames.append((cid, p.ConvertToList_16bit(240, False) + p.ConvertToList_16bit(30)
                           + p.ConvertToList_8bit(30) + p.ConvertToList_8bit(foc[m], False) + [0, 0]))
        self._send(frames + answers)
