"""A small fake Piper firmware on a python-can `virtual` channel: the driver's tests and dry runs.

It answers like the arm's controller does on its CAN bus, with frames laid out by `piper_sdk`'s own
protocol code (`C_PiperParserV2` decodes the commands; its `ConvertToList_*` helpers and `CanIDPiper`
ids build the feedback), so the driver under test reads the SDK's frames, not ours:

* `0x471` enable/disable → every joint driver's enable bit (bit 6 of the low-speed feedback status);
* `0x151` motion control 2 → CAN control mode; `0x155-0x157` joint targets, `0x159` gripper target;
* feedback at `rate_hz`: joints `0x2A5-0x2A7` (0.001°), gripper `0x2A8` (µm), drivers `0x261-0x266`,
  arm status `0x2A1`. Enabled joints follow their targets with a first-order lag (`tau_s`).

Faults for tests: `mute()` stops all feedback (a cable pulled), `answer_enable=False` never enables.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["FakePiperFirmware", "FirmwareEvent"]


@dataclass
class FirmwareEvent:
    t: float
    kind: str  # "enable" | "disable" | "mode"
    detail: dict[str, Any] = field(default_factory=dict)


class FakePiperFirmware:
    """Runs on `channel` (python-can `virtual`) in a background thread until `stop()`."""

    def __init__(self, channel: str, *, rate_hz: float = 200.0, tau_s: float = 0.05,
                 initial_joints_mdeg: list[int] | None = None, answer_enable: bool = True,
                 leader: bool = False) -> None:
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
        self.joints = np.asarray(initial_joints_mdeg or [0, 30_000, -30_000, 0, 0, 0], dtype=np.float64)
        self.targets = self.joints.copy()
        self.gripper = 0.0  # µm
        self.gripper_target = 0.0
        self.enabled = False
        self.ctrl_mode = 0
        self.events: list[FirmwareEvent] = []
        self.commands = 0
        self.max_target_mdeg = np.zeros(6)
        self.min_target_mdeg = np.zeros(6)
        self._muted = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._thread = threading.Thread(target=self._run, name=f"fake-piper-{channel}", daemon=True)

    def start(self) -> FakePiperFirmware:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.bus.shutdown()

    def mute(self, muted: bool = True) -> None:
        """Stop (or resume) sending feedback: what the driver sees when the cable is pulled."""
        (self._muted.set if muted else self._muted.clear)()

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

    def _handle(self, frame: Any) -> None:
        ids = self._ids
        cid = frame.arbitration_id
        if cid == ids.ARM_MOTOR_ENABLE_DISABLE_CONFIG.value:
            motor = self.parser.ConvertBytesToInt(frame.data, 0, 1)
            flag = self.parser.ConvertBytesToInt(frame.data, 1, 2)
            if motor in (7, 0xFF) and self.answer_enable:
                want = flag == 0x02
                if want != self.enabled:
                    with self._lock:
                        self.enabled = want
                        self.targets = self.joints.copy()
                    self.events.append(FirmwareEvent(time.time(), "enable" if want else "disable"))
            return
        msg = self._msg_cls()
        if not self.parser.DecodeMessage(frame, msg):
            return
        with self._lock:
            if cid == ids.ARM_MOTION_CTRL_2.value:
                self.ctrl_mode = msg.arm_motion_ctrl_2.ctrl_mode
                self.events.append(FirmwareEvent(time.time(), "mode", {"ctrl_mode": self.ctrl_mode}))
            elif cid in (ids.ARM_JOINT_CTRL_12.value, ids.ARM_JOINT_CTRL_34.value, ids.ARM_JOINT_CTRL_56.value):
                j = msg.arm_joint_ctrl
                pair = {ids.ARM_JOINT_CTRL_12.value: (0, j.joint_1, j.joint_2),
                        ids.ARM_JOINT_CTRL_34.value: (2, j.joint_3, j.joint_4),
                        ids.ARM_JOINT_CTRL_56.value: (4, j.joint_5, j.joint_6)}[cid]
                if self.enabled and self.ctrl_mode == 0x01:
                    self.targets[pair[0]], self.targets[pair[0] + 1] = pair[1], pair[2]
                    self.max_target_mdeg = np.maximum(self.max_target_mdeg, self.targets)
                    self.min_target_mdeg = np.minimum(self.min_target_mdeg, self.targets)
                    self.commands += 1
            elif cid == ids.ARM_GRIPPER_CTRL.value and self.enabled:
                self.gripper_target = float(msg.arm_gripper_ctrl.grippers_angle)

    def _integrate(self, dt: float) -> None:
        if not self.enabled:
            return
        a = 1.0 - math.exp(-max(dt, 0.0) / self.tau_s)
        with self._lock:
            self.joints += a * (self.targets - self.joints)
            self.gripper += a * (self.gripper_target - self.gripper)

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
        q = [round(v) for v in self.joints]
        frames = [
            (ids.ARM_STATUS_FEEDBACK.value, p.ConvertToList_8bit(self.ctrl_mode, False) + [0] * 7),
            (ids.ARM_JOINT_FEEDBACK_12.value, p.ConvertToList_32bit(q[0]) + p.ConvertToList_32bit(q[1])),
            (ids.ARM_JOINT_FEEDBACK_34.value, p.ConvertToList_32bit(q[2]) + p.ConvertToList_32bit(q[3])),
            (ids.ARM_JOINT_FEEDBACK_56.value, p.ConvertToList_32bit(q[4]) + p.ConvertToList_32bit(q[5])),
            (ids.ARM_GRIPPER_FEEDBACK.value, p.ConvertToList_32bit(round(self.gripper))
             + p.ConvertToList_16bit(0) + p.ConvertToList_8bit(0x40 if self.enabled else 0, False) + [0]),
        ]
        status = 0x40 if self.enabled else 0x00  # bit 6: driver enabled
        for m in range(6):
            cid = getattr(ids, f"ARM_INFO_LOW_SPD_FEEDBACK_{m + 1}").value
            frames.append((cid, p.ConvertToList_16bit(240, False) + p.ConvertToList_16bit(30)
                           + p.ConvertToList_8bit(30) + p.ConvertToList_8bit(status, False) + [0, 0]))
        self._send(frames)
