"""A socket-level emulator of the xArm-6 controller, so the real `xarm.wrapper.XArmAPI` runs
unmodified against it (xarm-python-sdk 1.18.4, the SDK the backend targets).

The wire protocol was read from the installed SDK (read, not copied):

- Framing, `xarm/core/wrapper/uxbus_cmd_tcp.py` (`send_modbus_request`, `recv_modbus_response`,
  `check_private_protocol`) and `xarm/core/comm/base.py` (`recv_proc`): a request is
  transaction id (u16), protocol id (u16: 2, or 3 once the SDK's report thread switches to it
  on firmware >= 1.8.6), length (u16, = 1 + payload), register (u8), payload; a reply is the
  same header, length = 2 + data, the register, a status byte, data. Status bits: 0x40 a
  controller error stands, 0x20 a warning stands, 0x10 not ready to move, 0x08 invalid.
- Registers and payloads, `xarm/core/config/x_config.py` (`XCONF.UxbusReg`) and
  `xarm/core/wrapper/uxbus_cmd.py`: u16 and s32 big-endian, fp32 little-endian
  (`xarm/core/utils/bytes_data.py`); MOVE_LINE is 10 fp32 (mm, rad, speed, acc, time, radius)
  and 3 bytes on firmware >= 1.11.100 (`move_line_common`); SET_LIMIT_XYZ 6 little-endian s32
  in the order x_max, x_min, y_max, y_min, z_max, z_min; GET_REDUCED_STATE 79 bytes.
- The gripper, `xarm/x3/gripper.py` (`_get_modbus_gripper_position`, `_set_modbus_gripper_*`)
  and `uxbus_cmd.py` (`gripper_modbus_*`, `tgpio_set_modbus`): Modbus RTU frames to slave 8
  through the RS485_RTU register, answered without CRC behind the host id 9; the tool port's
  baud rate is read first at 0x0A0B (`x3/base.py: checkset_modbus_baud`). A gripper error code
  makes `get_gripper_position` return the bare int 102.
- Connect, `xarm/x3/base.py` (`connect`, `_check_version`, `_connect_report`): the SDK opens
  port 502, reads GET_VERSION ("axis,type,sn,box sn,vX.Y.Z"), then the report port (30002
  rich by default, 30001 normal). The report (`_handle_report_data`: `__handle_report_normal`,
  `__handle_report_rich`) is a u32 length and a fixed layout: state | mode << 4, joint angles,
  TCP pose, error and warning codes, ... 245 bytes for rich, 145 for normal, sent every
  `report_period` (0.2 s, the rich report's 5 Hz): `mode` is only ever updated by it.
- Return codes, `xarm/x3/base.py: _check_code`: the SDK maps a motion reply's warning to 0
  (so W12 / W14 look like success), the error bit to 1, not ready to 9; `clean_warn` and the
  `set_reduced_*` calls return the raw status, so `clean_warn` answers 1 while an error stands.
- Blocking while paused, `xarm/x3/decorator.py: xarm_wait_until_not_pause` and
  `base.py: wait_until_not_pause`: with the reported state 3, `set_position`,
  `set_servo_angle` and `set_gripper_position` wait, without timeout, until a `set_state`
  or a report moves it off 3; `emergency_stop` (`x3/xarm.py`) is `set_state(4)`.

The controller's side follows `tests/robot_bridge/fake_xarm.py` (its sources are cited there):
an error stops the arm (state 4), disables motion and drops it to mode 0; `set_mode` takes
effect at `set_state(0)` and is ignored while an error stands; mode 0 queues targets, modes 7
and 6 replace the one in progress; a target outside the safety boundary is accepted and trips
C35 at once (the arm does not move); an unreachable target is dropped with W14.

Simplifications: the arm moves in joint space (IK of the target position, orientation held)
over distance / speed; the joint ranges of reduced mode are stored and reported, not enforced;
the real-time report (30003) is not served.

The SDK connects to the fixed ports 502 and 30001..30002 (`XCONF.SocketConf`), with no
argument to change them. So each emulator binds those ports on an address of its own in
127.0.0.0/8 that nothing uses (`host=None`): the address is the free resource, not the port,
and the SDK is pointed at it by its one documented argument, the IP. Port 502 needs root or
`net.ipv4.ip_unprivileged_port_start <= 502`. For the raw protocol any ports can be given.

Test levers: `raise_controller_error`, `warn_next_move`, `gripper_fault`, `withhold` (no reply:
the SDK times out with code 3), `drop_links`, `stop`; another client (UFACTORY Studio, a pendant)
is another `XArmAPI` on the same emulator. `requests`, `moves` and `unhandled` say what came in.
"""

from __future__ import annotations

import argparse
import math
import random
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from services.robot_bridge.kinematics import XArm6Kinematics

CONTROL_PORT = 502  # XCONF.SocketConf.TCP_CONTROL_PORT
REPORT_NORMAL_PORT = 30001  # TCP_REPORT_NORM_PORT
REPORT_RICH_PORT = 30002  # TCP_REPORT_RICH_PORT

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


@dataclass
class Request:
    """One request as it arrived: which client, register, payload."""

    client: int
    register: int
    payload: bytes
    time: float = field(default_factory=time.monotonic)


def _rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """xArm roll/pitch/yaw (rad) -> R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _matrix_rpy(r: np.ndarray) -> list[float]:
    pitch = math.asin(-max(-1.0, min(1.0, float(r[2, 0]))))
    return [math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])]


def _f32(values) -> bytes:
    return struct.pack(f"<{len(values)}f", *values)


class XArmEmulator:
    """The xArm-6 controller on its TCP ports: command port and state reports.

    Args:
        host: address to bind; None picks a free one in 127.0.0.0/8 (the SDK's ports are fixed).
        control_port, normal_port, rich_port: ports to serve (the SDK's by default).
        kinematics: the arm's model (the bridge's `XArm6Kinematics`, so FK agrees).
        joints: (6,) start joints, rad.
        firmware: (major, minor, revision) in GET_VERSION.
        sn: the arm's serial number (digits [2:6] in 1305..8499 pick the tighter joint limits).
        report_period: seconds between state reports (0.2: the rich report's 5 Hz).
    """

    def __init__(self, host: str | None = None, *, control_port: int = CONTROL_PORT,
                 normal_port: int = REPORT_NORMAL_PORT, rich_port: int = REPORT_RICH_PORT,
                 kinematics: XArm6Kinematics | None = None, joints=None, firmware=(2, 3, 0),
                 sn: str = "XI130412B21C01", report_period: float = 0.2) -> None:
        self.kin = kinematics or XArm6Kinematics()
        self.firmware = tuple(firmware)
        self.sn = sn
        self.report_period = report_period
        self.lock = threading.RLock()
        # the controller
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
        # test levers
        self.warn_next_move = 0  # the next motion reply carries this warning (W12, W14)
        self.gripper_fault = 0  # the xArm Gripper's error code; nonzero -> the SDK answers 102
        self.withhold: dict[int, int] = {}  # register -> replies still to leave out (the SDK times out)
        # what came in
        self.requests: list[Request] = []
        self.unhandled: dict[int, int] = {}  # register -> count of requests answered with no data
        self._clients = 0
        self._after_reply: list = []  # what happens on the controller once the reply is out
        self._closing = threading.Event()
        self._threads: list[threading.Thread] = []
        self._conns: list[socket.socket] = []
        self._listeners = self._bind(host, [(control_port, self._serve_commands),
                                            (normal_port, lambda c, n: self._serve_reports(c, 145)),
                                            (rich_port, lambda c, n: self._serve_reports(c, 245))])
        self.host = self._listeners[0][0].getsockname()[0]
        self.ports = {"control": self._listeners[0][0].getsockname()[1],
                      "normal": self._listeners[1][0].getsockname()[1],
                      "rich": self._listeners[2][0].getsockname()[1]}

    # --- sockets ----------------------------------------------------------------------------
    def _bind(self, host, handlers):
        """Listen on each (port, handler) on `host`, or on the first free 127.x.y.z."""
        ports = [port for port, _ in handlers]
        hosts = [host] if host is not None else [
            f"127.{random.randint(1, 254)}.{random.randint(0, 255)}.{random.randint(1, 254)}"
            for _ in range(40)]
        last: OSError | None = None
        for candidate in hosts:
            socks = []
            try:
                for port, handler in handlers:
                    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                    socks.append(s)
                    s.bind((candidate, port))
                    s.listen(4)
                    s.settimeout(0.1)  # the SDK sets a 1 s default timeout process-wide
                    socks[-1] = (s, handler)
                return socks
            except PermissionError as exc:
                self._close_all(socks)
                raise PermissionError(f"binding {candidate}:{ports} needs root or "
                                      f"net.ipv4.ip_unprivileged_port_start <= 502: {exc}") from exc
            except OSError as exc:  # taken: try another address
                self._close_all(socks)
                last = exc
        raise OSError(f"no free address for the xArm ports {ports}: {last}")

    @staticmethod
    def _close_all(socks):
        for s in socks:
            (s[0] if isinstance(s, tuple) else s).close()

    def start(self) -> "XArmEmulator":
        for sock, handler in self._listeners:
            self._spawn(self._accept, sock, handler)
        self._spawn(self._motion_loop)
        return self

    def close(self) -> None:
        self._closing.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._close_all(self._listeners)
        for c in list(self._conns):
            c.close()

    def __enter__(self) -> "XArmEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _spawn(self, fn, *args) -> None:
        t = threading.Thread(target=fn, args=args, daemon=True)
        t.start()
        self._threads.append(t)

    def _accept(self, sock, handler) -> None:
        while not self._closing.is_set():
            try:
                conn, _ = sock.accept()
            except (socket.timeout, OSError):
                continue
            conn.settimeout(0.1)
            self._conns.append(conn)
            with self.lock:
                self._clients += 1
                number = self._clients
            self._spawn(self._run_conn, handler, conn, number)

    def _run_conn(self, handler, conn, number) -> None:
        try:
            handler(conn, number)
        except OSError:
            pass  # the client went away
        finally:
            conn.close()

    def _recv_exact(self, conn, n) -> bytes | None:
        buf = b""
        while len(buf) < n:
            if self._closing.is_set():
                return None
            try:
                chunk = conn.recv(n - len(buf))
            except socket.timeout:
                continue
            if not chunk:
                return None
            buf += chunk
        return buf

    def _serve_commands(self, conn, client) -> None:
        while True:
            head = self._recv_exact(conn, 6)
            if head is None:
                return
            trans, prot, length = struct.unpack(">HHH", head)
            body = self._recv_exact(conn, length)
            if body is None:
                return
            register, payload = body[0], body[1:]
            with self.lock:
                self.requests.append(Request(client, register, payload))
                if self.withhold.get(register, 0) > 0:
                    self.withhold[register] -= 1
                    continue
                data, status = self._handle(register, payload)
            conn.sendall(struct.pack(">HHHBB", trans, prot, len(data) + 2, register, status) + data)
            with self.lock:
                for then in self._after_reply:
                    then()
                self._after_reply.clear()

    def _serve_reports(self, conn, size) -> None:
        while not self._closing.is_set():
            with self.lock:
                report = self._report(size)
            conn.sendall(report)
            self._closing.wait(self.report_period)

    # --- the controller ---------------------------------------------------------------------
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

    def drop_links(self) -> None:
        """The network goes away (cable pulled): every client connection is closed; the
        controller keeps listening, so a client can connect again."""
        for conn in list(self._conns):
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass  # already closed by its client
            conn.close()
        self._conns.clear()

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

    def requests_of(self, register: int, client: int | None = None) -> list[Request]:
        with self.lock:
            return [r for r in self.requests if r.register == register and client in (None, r.client)]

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

    def _motion_loop(self) -> None:
        last = time.monotonic()
        while not self._closing.wait(TICK):
            now = time.monotonic()
            with self.lock:
                self._advance(now - last)
            last = now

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


def main(argv: list[str] | None = None) -> None:
    """Serve an emulated xArm-6 until Ctrl-C (e.g. `--host 127.0.0.2`; point the bridge's
    `xarm_address` at it)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default=None, help="address to bind (default: a free 127.x.y.z)")
    args = parser.parse_args(argv)
    with XArmEmulator(args.host) as emu:
        print(f"xArm emulator on {emu.host} (ports {emu.ports}); Ctrl-C to stop", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
