"""The xArm-6 controller's behaviour behind its registers, for `xarm_emulator.py`.

Each handler takes a request's payload and returns the reply's data; the reply's status byte
(error 0x40, warning 0x20, not ready 0x10: `xarm/core/wrapper/uxbus_cmd_tcp.py:
check_private_protocol`) is computed from the state after it. Registers, payloads and units as
the installed SDK (xarm-python-sdk 1.18.4) sends and reads them: `xarm/core/config/x_config.py`
(`XCONF.UxbusReg`, `XCONF.ServoConf`, `XCONF.Robot.JOINT_LIMITS`), `xarm/core/wrapper/uxbus_cmd.py`
(`move_line_common`, `move_joint`, `get_reduced_states`, `set_xyz_limits`, `gripper_modbus_*`,
`tgpio_addr_r16`), `xarm/core/utils/bytes_data.py` (u16 / s32 big-endian, fp32 little-endian,
SET_LIMIT_XYZ's s32 little-endian), and the report layout of `xarm/x3/base.py`
(`__handle_report_normal`, `__handle_report_rich`).

The behaviour follows `tests/robot_bridge/fake_xarm.py` (its sources are cited there): an error
stops the arm (state 4), disables motion and drops it to mode 0; `set_mode` takes effect at
`set_state(0)` and is ignored while an error stands; mode 0 queues targets, modes 7 and 6
replace the one in progress; a warning lever (W12, W14) rides on the next motion reply, which
the SDK then reports as 0; a target outside the safety boundary is accepted and trips C35 right
after the reply (the arm does not move); an unreachable target is dropped with W14; the xArm
Gripper answers Modbus RTU behind the host id 9, and its error code makes the SDK return 102.

Simplifications: the arm moves in joint space (IK of the target position, orientation held)
over distance / speed, with no braking; the joint ranges of reduced mode are stored and
reported, not enforced.
"""

from __future__ import annotations

import math
import struct
import threading
from dataclasses import dataclass

import numpy as np

from services.robot_bridge.kinematics import XArm6Kinematics

# XCONF.UxbusReg
GET_VERSION, GET_ROBOT_SN = 1, 2
MOTION_EN, SET_STATE, GET_STATE, GET_CMDNUM, GET_ERROR, CLEAN_ERR, CLEAN_WAR = 11, 12, 13, 14, 15, 16, 17
SET_MODE = 19
MOVE_LINE, MOVE_JOINT = 21, 23
GET_TCP_POSE, GET_JOINT_POS = 41, 42
SET_REDUCED_TRSV, SET_REDUCED_P2PV, SET_REDUCED_MODE, SET_LIMIT_XYZ, GET_REDUCED_STATE = 47, 48, 50, 52, 53
SET_REDUCED_JRANGE, SET_FENSE_ON = 58, 59
RS485_RTU, TGPIO_W16B, TGPIO_R16B = 124, 127, 128

# status bits of a reply (uxbus_cmd_tcp.py: check_private_protocol)
ST_ERROR, ST_WARN, ST_NOT_READY = 0x40, 0x20, 0x10

# the xArm Gripper's registers (XCONF.ServoConf) and the Modbus ids
GRIPPER_ID, HOST_ID = 8, 9
G_ERR_CODE, G_CON_EN, G_CON_MODE, G_POS_SPD, G_TARGET_POS, G_CURR_POS = 0x000F, 0x0100, 0x0101, 0x0303, 0x0700, 0x0702
TOOL_BAUD_REG = 0x0A0B
BAUD_2M_INDEX = 11  # UxbusCmd.BAUDRATES.index(2000000), the SDK's default gripper baud rate

# XCONF.Robot.JOINT_LIMITS[6][6] and [6][61305], rad: what the controller clips joint ranges to
JOINT_LIMITS = [(-2 * math.pi, 2 * math.pi), (-2.059488, 2.094395), (-3.92699, 0.191986),
                (-2 * math.pi, 2 * math.pi), (-1.692969, math.pi), (-2 * math.pi, 2 * math.pi)]
JOINT_LIMITS_1305 = [(-2 * math.pi, 2 * math.pi), (-2.042035, 2.024581), (-3.822271, 0.174532),
                     (-2 * math.pi, 2 * math.pi), (-1.692969, math.pi), (-2 * math.pi, 2 * math.pi)]
TICK = 0.01  # s, the motion thread's step


@dataclass
class _Segment:
    """One motion: joints from `start` to `end` over `duration` seconds of moving."""

    start: np.ndarray  # (6,) rad
    end: np.ndarray  # (6,) rad
    duration: float
    done: float = 0.0


def _matrix_rpy(r: np.ndarray) -> list[float]:
    pitch = math.asin(-max(-1.0, min(1.0, float(r[2, 0]))))
    return [math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])]


def _f32(values) -> bytes:
    return struct.pack(f"<{len(values)}f", *values)


class XArmControllerModel:
    """The controller's state and its answers to each register.

    Args:
        kinematics: the arm's model (the bridge's `XArm6Kinematics`, so FK agrees).
        joints: (6,) start joints, rad.
        firmware: (major, minor, revision) in GET_VERSION.
        sn: the arm's serial number (digits [2:6] in 1305..8499 pick the tighter joint limits).
    """

    def __init__(self, *, kinematics: XArm6Kinematics | None = None, joints=None, firmware=(2, 3, 0),
                 sn: str = "XI130412B21C01") -> None:
        self.lock = threading.RLock()  # the state: request handlers, the motion thread, reports
        self.kin = kinematics or XArm6Kinematics()
        self.firmware = tuple(firmware)
        self.sn = sn
        self.joints = np.array(joints if joints is not None else [0.0, -0.4, -0.6, 0.0, 1.0, 0.0], float)
        self.state, self.mode, self.pending_mode = 4, 0, 0
        self.enabled = False
        self.error, self.warn = 0, 0
        self.segment: _Segment | None = None
        self.queue: list[_Segment] = []
        self.moves: list[tuple[int, list[float]]] = []  # (mode, [x, y, z mm, roll, pitch, yaw deg])
        self.reduced_on, self.fence_on = False, False
        self.boundary = [0] * 6  # x_max, x_min, y_max, y_min, z_max, z_min, mm
        self.reduced_tcp_speed, self.reduced_joint_speed = 1000.0, math.pi
        self.reduced_jrange = [v for lim in self.joint_limits for v in lim] + [0.0, 0.0]
        self.gripper = {G_ERR_CODE: 0, G_CON_EN: 0, G_CON_MODE: 0, G_POS_SPD: 0, G_TARGET_POS: 850,
                        G_CURR_POS: 850}
        self.warn_next_move = 0  # lever: the next motion reply carries this warning (W12, W14)
        self.gripper_fault = 0  # lever: the xArm Gripper's error code; nonzero -> the SDK answers 102
        self.unhandled: dict[int, int] = {}  # register -> count of requests answered with no data
        self._after_reply: list = []  # what happens on the controller once the reply is out

    @property
    def joint_limits(self):
        digits = self.sn[2:6]
        return JOINT_LIMITS_1305 if digits.isdigit() and 1305 <= int(digits) < 8500 else JOINT_LIMITS

    def raise_controller_error(self, code: int) -> None:
        """A controller error (C31 collision, C35 boundary): stop, disable, drop to mode 0."""
        with self.lock:
            self.error = code
            self.state, self.mode, self.pending_mode = 4, 0, 0
            self.enabled = False
            self.segment, self.queue = None, []

    def stop(self) -> None:
        """The control box's stop: state 4, the motion dropped (the next report wakes any
        SDK call waiting for the pause to end)."""
        with self.lock:
            self.state, self.segment, self.queue = 4, None, []

    def pose(self) -> list[float]:
        """TCP pose now: x, y, z mm, roll, pitch, yaw rad."""
        m = self.kin.fk_matrix(self.joints)
        return (m[:3, 3] * 1000.0).tolist() + _matrix_rpy(m[:3, :3])

    def moves_in_mode(self, mode: int) -> list[list[float]]:
        with self.lock:
            return [target for m, target in self.moves if m == mode]

    def _status(self) -> int:
        status = ST_ERROR if self.error else 0
        status |= ST_WARN if self.warn else 0
        status |= ST_NOT_READY if (self.state in (4, 5) or not self.enabled) else 0
        return status

    def _handle(self, register: int, p: bytes) -> tuple[bytes, int]:
        handler = self._HANDLERS.get(register)
        if handler is None:
            self.unhandled[register] = self.unhandled.get(register, 0) + 1
            return b"", self._status()
        data = handler(self, p)
        return data, self._status()

    def _version(self, p):
        text = "6,6,{},AC1300,v{}.{}.{}".format(self.sn, *self.firmware)
        return text.encode().ljust(40, b"\0")[:40]

    def _robot_sn(self, p):
        return (self.sn.encode() + b"\0" + b"AC1300\0").ljust(40, b"\0")

    def _motion_enable(self, p):
        self.enabled = bool(p[1])
        if not self.enabled:
            self.state, self.segment, self.queue = 4, None, []
        return b""

    def _set_state(self, p):
        state = p[0]
        if state == 0:
            if self.enabled and not self.error:
                self.mode = self.pending_mode
                self.state = 1 if self.segment else 2
            else:
                self.state = 4
        elif state == 3 and self.state in (1, 2):
            self.state = 3
        elif state in (4, 6):
            self.state, self.segment, self.queue = 4, None, []
        return b""

    def _set_mode(self, p):
        if not self.error:
            self.pending_mode = p[0]
        return b""

    def _clean_error(self, p):
        self.error = 0
        return b""

    def _clean_warn(self, p):
        self.warn = 0
        return b""

    def _motion_refused(self) -> bool:
        """An error or a stopped / disabled arm: the reply's status says so, nothing runs."""
        return bool(self.error) or not self.enabled or self.state not in (1, 2)

    def _move_line(self, p):
        values = struct.unpack(f"<{(len(p) // 4)}f", p[:len(p) // 4 * 4])
        reply = b"\0\0\0" if len(p) > 36 else b""  # move_line_common asks for 3 bytes back
        if self._motion_refused():
            return reply
        if self.warn_next_move:
            self.warn, self.warn_next_move = self.warn_next_move, 0
            return reply
        now = self.pose()
        target = [now[i] if not math.isfinite(values[i]) else float(values[i]) for i in range(6)]
        speed = max(float(values[6]), 0.1)  # mm/s
        if self.fence_on and not self._inside(target[:3]):
            # accepted; the arm trips C35 at the boundary, after this reply went out
            self._after_reply.append(lambda: self.raise_controller_error(35))
            return reply
        seed = self.queue[-1].end if (self.mode == 0 and self.queue) else self.joints
        res = self.kin.ik(seed, np.array(target[:3]) / 1000.0)
        if not res.ok:
            self.warn = 14  # W14: the instruction has no solution
            return reply
        self.moves.append((self.mode, target[:3] + [math.degrees(a) for a in target[3:]]))
        start_xyz = self.kin.fk(seed).position * 1000.0
        duration = float(np.linalg.norm(np.array(target[:3]) - start_xyz)) / speed
        self._queue_segment(_Segment(seed.copy(), res.joints.copy(), max(duration, TICK)))
        return reply

    def _move_joint(self, p):
        values = struct.unpack("<10f", p[:40])
        if self._motion_refused():
            return b""
        if self.warn_next_move:
            self.warn, self.warn_next_move = self.warn_next_move, 0
            return b""
        seed = self.queue[-1].end if (self.mode == 0 and self.queue) else self.joints
        end = np.array(values[:6], float)
        duration = float(np.max(np.abs(end - seed))) / max(float(values[7]), 1e-4)
        self._queue_segment(_Segment(seed.copy(), end, max(duration, TICK)))
        return b""

    def _queue_segment(self, seg: _Segment) -> None:
        if self.mode == 0 and self.segment is not None:
            self.queue.append(seg)  # position mode: targets queue, each runs to its end
        else:
            self.segment, self.queue = seg, []  # online modes: the new target replaces
        if self.state == 2:
            self.state = 1

    def _inside(self, xyz) -> bool:
        b = self.boundary
        return b[1] <= xyz[0] <= b[0] and b[3] <= xyz[1] <= b[2] and b[5] <= xyz[2] <= b[4]

    def _advance(self, dt: float) -> None:
        seg = self.segment
        if seg is None or self.state != 1:
            return
        seg.done = min(seg.done + dt, seg.duration)
        self.joints = seg.start + (seg.end - seg.start) * (seg.done / seg.duration)
        if seg.done >= seg.duration:
            self.segment = self.queue.pop(0) if self.queue else None
            if self.segment is not None:
                self.segment.start = self.joints.copy()
            else:
                self.state = 2

    def _get_state(self, p):
        return bytes([self.state])

    def _get_cmdnum(self, p):
        return struct.pack(">H", len(self.queue) + (self.segment is not None))

    def _get_error(self, p):
        return bytes([self.error, self.warn])

    def _get_tcp_pose(self, p):
        return _f32(self.pose())

    def _get_joint_pos(self, p):
        return _f32(list(self.joints) + [0.0])

    def _set_reduced_mode(self, p):
        self.reduced_on = bool(p[0])
        return b""

    def _set_reduced_trsv(self, p):
        self.reduced_tcp_speed = struct.unpack("<f", p[:4])[0]
        return b""

    def _set_reduced_p2pv(self, p):
        self.reduced_joint_speed = struct.unpack("<f", p[:4])[0]
        return b""

    def _set_limit_xyz(self, p):
        self.boundary = list(struct.unpack("<6i", p[:24]))
        return b""

    def _set_reduced_jrange(self, p):
        self.reduced_jrange = list(struct.unpack("<14f", p[:56]))
        return b""

    def _set_fence_on(self, p):
        self.fence_on = bool(p[0])
        return b""

    def _get_reduced_state(self, p):
        return (bytes([int(self.reduced_on)]) + struct.pack(">6h", *self.boundary)
                + _f32([self.reduced_tcp_speed, self.reduced_joint_speed]) + _f32(self.reduced_jrange)
                + bytes([int(self.fence_on), 0]))

    def _tgpio_r16(self, p):
        addr = struct.unpack(">H", p[1:3])[0]
        return struct.pack(">i", BAUD_2M_INDEX if addr == TOOL_BAUD_REG else 0)

    def _tgpio_w16(self, p):
        return b""

    def _rs485_rtu(self, p):
        """A Modbus RTU frame for the gripper: [host id, slave, function, ...]."""
        slave, function = p[1], p[2]
        addr, count = struct.unpack(">HH", p[3:7])
        if slave != GRIPPER_ID:
            self.unhandled[RS485_RTU] = self.unhandled.get(RS485_RTU, 0) + 1
            return b""
        self.gripper[G_ERR_CODE] = self.gripper_fault
        if function == 0x03:
            if count == 2:
                value = struct.pack(">i", int(self.gripper.get(addr, 0)))
            else:
                value = struct.pack(">H", int(self.gripper.get(addr, 0)) & 0xFFFF)
            return bytes([HOST_ID, slave, function, len(value)]) + value
        if function == 0x10:
            raw = p[8:8 + 2 * count]
            value = struct.unpack(">i", raw)[0] if count == 2 else struct.unpack(">H", raw)[0]
            if not self.gripper_fault:
                self.gripper[addr] = value
                if addr == G_TARGET_POS:
                    self.gripper[G_CURR_POS] = value  # the fingers get there at once
            return bytes([HOST_ID, slave, function]) + p[3:7]
        self.unhandled[RS485_RTU] = self.unhandled.get(RS485_RTU, 0) + 1
        return b""

    _HANDLERS = {
        GET_VERSION: _version, GET_ROBOT_SN: _robot_sn, MOTION_EN: _motion_enable,
        SET_STATE: _set_state, GET_STATE: _get_state, GET_CMDNUM: _get_cmdnum, GET_ERROR: _get_error,
        CLEAN_ERR: _clean_error, CLEAN_WAR: _clean_warn, SET_MODE: _set_mode, MOVE_LINE: _move_line,
        MOVE_JOINT: _move_joint, GET_TCP_POSE: _get_tcp_pose, GET_JOINT_POS: _get_joint_pos,
        SET_REDUCED_TRSV: _set_reduced_trsv, SET_REDUCED_P2PV: _set_reduced_p2pv,
        SET_REDUCED_MODE: _set_reduced_mode, SET_LIMIT_XYZ: _set_limit_xyz,
        GET_REDUCED_STATE: _get_reduced_state, SET_REDUCED_JRANGE: _set_reduced_jrange,
        SET_FENSE_ON: _set_fence_on, RS485_RTU: _rs485_rtu, TGPIO_W16B: _tgpio_w16,
        TGPIO_R16B: _tgpio_r16,
    }

    # --- the state report -------------------------------------------------------------------
    def _report(self, size: int) -> bytes:
        """The normal (145 bytes) or rich (245) report, laid out as `__handle_report_normal` /
        `__handle_report_rich` read it."""
        motors = 0xFF if self.enabled else 0x00
        out = struct.pack(">I", size) + bytes([self.state | self.mode << 4])
        out += struct.pack(">H", len(self.queue) + (self.segment is not None))
        out += _f32(list(self.joints) + [0.0]) + _f32(self.pose()) + _f32([0.0] * 7)
        out += bytes([motors, motors, self.error, self.warn])
        out += _f32([0.0] * 6) + _f32([0.0] * 4) + bytes([3, 3]) + _f32([0.0, 0.0, -1.0])
        if size > 145:
            out += bytes([6, 6, 0, 0, 0, 0]) + b"\0" * 30  # arm type, axis, ids; [151:181]
            out += _f32([1000.0, 1.0, 50000.0, 0.1, 1000.0])  # TCP jerk, acc and speed limits
            out += _f32([20.0, 0.01, 20.0, 0.0001, 4.0]) + _f32([2.3, 2.7]) + b"\0" * 16
        assert len(out) == size, len(out)
        return out
