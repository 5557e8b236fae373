"""An in-memory xArm controller behind the `xarm.wrapper.XArmAPI` surface (SDK 1.18), for tests.

Each behaviour below was read from the SDK's source (xarm-python-sdk 1.18.4, installed in the
venv; the same in 1.18.5; github.com/xArm-Developer/xArm-Python-SDK) and UFACTORY's documentation:
the SDK repository's `doc/api/xarm_api.md` (each call's parameters and notes) and
`doc/api/xarm_api_code.md` (API codes, C- and W-codes), and "Robot State and Mode Explanation"
(docs.ufactory.cc/support_articles/faq/robot-state-and-mode-explanation: states 1..5, modes 0..7):

- Return codes (`xarm/x3/base.py: _check_code`, `core/wrapper/uxbus_cmd_tcp.py:
  check_private_protocol`): a reply's status byte carries an error bit (code 1), a warning bit
  (2) and a not-ready bit. Non-motion commands (`motion_enable`, `set_mode`, `set_state`, reads)
  map 1, 2 and 9 to 0. Motion commands map a warning to 0 (W12 parameter error, W14 no solution
  are reported as success), return 1 while an error stands, 9 when not ready. `clean_warn`,
  `clean_error` and the `set_reduced_*` setters return the reply's raw status: `clean_warn`
  answers 1 while a controller error stands. `set_fence_mode` returns the raw reply list.
- Not connected: writes return -1, reads `(-1, 'xArm is not connect')` (`x3/decorator.py`);
  `connect()` on an unreachable address raises a bare `Exception('connect socket failed')`.
- State report lag (`x3/base.py: _report_thread_handle`; report_type 'rich' at 5 Hz): the
  properties `mode`, `state`, `error_code`, `warn_code` show the last report. `get_state()`,
  `set_state()` and `clean_error()` refresh `state`, `get_err_warn_code()` refreshes the codes;
  `mode` is only ever refreshed by the report. `has_err_warn` also reflects the last reply's
  status bits.
- Mode (`set_mode` docstring; UFACTORY's examples): `set_mode(m)` takes effect at the next
  `set_state(0)`. A controller error (C31 collision, C35 safety boundary, ...) stops the arm
  (state 4), disables motion and drops it to mode 0; recovery is `clean_error`,
  `motion_enable(True)`, `set_mode`, `set_state(0)`. A controller with an error ignores
  `set_mode` and stays in state 4 on `set_state(0)`. In mode 0 `set_position` targets queue.
- Blocking while paused (`x3/decorator.py: xarm_wait_until_not_pause`, `base.py:
  wait_until_not_pause`): `set_position`, `set_servo_angle` and `set_gripper_position` wait,
  with no timeout, while the reported state is 3, until a `set_state` moves it off 3.
  `emergency_stop` (`x3/xarm.py`) is `set_state(4)`, which wakes them (they then get 9).
- Gripper (`x3/gripper.py: _get_modbus_gripper_position`): with a gripper fault
  `get_gripper_position` returns the bare int 102 (END_EFFECTOR_HAS_FAULT), not a pair.
- A reply timeout (code 3, `XCONF.UxbusState.ERR_TOUT`) on a read returns `(3, last value)`.
- Version and serial (`base.py: _check_version`): `version_number` (major, minor, revision),
  `sn`; arms with serial digits [2:6] in 1305..8499 get the tighter joint limits of
  `XCONF.Robot.JOINT_LIMITS[6][61305]` (J2 up to 2.0246 rad, J3 from -3.8223).
- Reduced mode (`x3/xarm.py: set_reduced_tcp_boundary, set_reduced_joint_range,
  get_reduced_states`): the boundary is stored as ints in the order x_max, x_min, y_max, y_min,
  z_max, z_min (mm; each pair sorted high to low); joint ranges are clipped to the arm's limits
  and stored in radians; `get_reduced_states(is_radian=False)` reports them in degrees rounded
  to 0.01. With the safety boundary on, a target outside it is accepted, and the controller trips
  C35 before the TCP leaves the box.

Poses are mm / degrees. The arm reaches each accepted target at once (joints by our IK) unless
`freeze_motion` is set.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from services.robot_bridge.kinematics import XArm6Kinematics

NOT_CONNECTED = -1
HAS_ERROR = 1
HAS_WARN = 2
REPLY_TIMEOUT = 3
NOT_READY = 9
OUT_OF_RANGE = -8
END_EFFECTOR_HAS_FAULT = 102
NOT_CONNECTED_READ = 'xArm is not connect'

# XCONF.Robot.JOINT_LIMITS[6][6] and [6][61305], rad
JOINT_LIMITS = [(-2 * math.pi, 2 * math.pi), (-2.059488, 2.094395), (-3.92699, 0.191986),
                (-2 * math.pi, 2 * math.pi), (-1.692969, math.pi), (-2 * math.pi, 2 * math.pi)]
JOINT_LIMITS_1305 = [(-2 * math.pi, 2 * math.pi), (-2.042035, 2.024581), (-3.822271, 0.174532),
                     (-2 * math.pi, 2 * math.pi), (-1.692969, math.pi), (-2 * math.pi, 2 * math.pi)]


class FakeXArmAPI:
    """Fake `XArmAPI(port, is_radian=False, do_not_open=True)`.

    Args:
        kinematics: our xArm-6 model, for the pose of the joints.
        joints: (6,) start joints, rad.
        boundary_mm: a safety boundary already on at start, (x_min, x_max, y_min, y_max,
            z_min, z_max) mm.
        reachable: False makes `connect()` raise.
        sticky_error: an error `clean_error` cannot clear (C1: the button is pushed in).
        firmware: (major, minor, revision).
        sn: the arm's serial number.
        report_period: seconds between state reports (0.2 on the rich report).
    """

    def __init__(self, port=None, is_radian=False, do_not_open=False, *, kinematics=None,
                 joints=None, boundary_mm=None, reachable=True, sticky_error=0,
                 firmware=(2, 3, 0), sn="XI130412B21C01", report_period=0.2, **kwargs):
        self.port = port
        self.is_radian = is_radian
        self.kin = kinematics or XArm6Kinematics()
        self.reachable = reachable
        self.calls: list[tuple[str, tuple, dict]] = []
        self.moves: list[tuple[int, list[float]]] = []  # (mode at the time, target) per accepted set_position
        self._connected = False
        self._enabled = False
        self._state = 4
        self._mode = 0
        self._pending_mode = 0
        self._warn = 0
        self._joints = np.array(joints if joints is not None else
                                [0.0, -0.4, -0.6, 0.0, 1.0, 0.0], dtype=np.float64)
        self.firmware = tuple(firmware)
        self._sn = sn
        self.report_period = report_period
        self._report = {"state": 4, "mode": 0, "error": 0, "warn": 0}
        self._report_time = -math.inf
        self._reply_flag = False
        self._pause = threading.Condition()
        # reduced mode and safety boundary (x_max, x_min, y_max, y_min, z_max, z_min), mm
        self.reduced_on = False
        self.fence_on = boundary_mm is not None
        self.reduced_xyz = ([boundary_mm[1], boundary_mm[0], boundary_mm[3], boundary_mm[2],
                             boundary_mm[5], boundary_mm[4]] if boundary_mm is not None else [0] * 6)
        self.reduced_tcp_speed = 1000.0
        self.reduced_joint_speed = math.pi
        self.reduced_jrange = [v for lim in self.joint_limits for v in lim] + [0.0, 0.0]
        self.gripper_pulse = 850.0
        self.gripper_enabled = False
        self.gripper_speed = 0
        self.gripper_fault = 0  # xArm Gripper error code; nonzero -> 102 from the gripper calls
        self.connect_count = 0
        self.sticky_error = sticky_error  # an error clean_error cannot clear (C1: button pushed in)
        self._error = sticky_error
        self.warn_next_move = 0  # the next motion reply carries this warning (W12, W14)
        self.read_timeouts: dict[str, int] = {}  # read name -> replies still to time out
        self.freeze_motion = False  # accepted targets are recorded, the arm does not move
        self.moving_speed = 0.0  # mm/s of the last accepted target
        if not do_not_open:
            self.connect()

    # --- the report (5 Hz) ------------------------------------------------------------------
    def _reported(self, name):
        now = time.monotonic()
        if now - self._report_time >= self.report_period:
            self.report_now()
        return self._report[name]

    def report_now(self):
        """A state report arrives now (tests use it to skip the report's lag)."""
        self._report_time = time.monotonic()
        self._report.update(state=self._state, mode=self._mode, error=self._error, warn=self._warn)

    def _reply(self, code=0):
        """The status bits of this reply: has_err_warn until the next command."""
        self._reply_flag = bool(self._error or self._warn)
        return code

    # --- properties as in XArmAPI -----------------------------------------------------------
    @property
    def connected(self):
        return self._connected

    @property
    def mode(self):
        return self._reported("mode")

    @property
    def state(self):
        return self._reported("state")

    @property
    def error_code(self):
        return self._reported("error")

    @property
    def warn_code(self):
        return self._reported("warn")

    @property
    def has_err_warn(self):
        return bool(self.error_code or self.warn_code or self._reply_flag)

    @property
    def version_number(self):
        return self.firmware if self._connected else (0, 0, 0)

    @property
    def version(self):
        return "6,6,{},AC1300,v{}.{}.{}".format(self._sn, *self.firmware)

    @property
    def sn(self):
        return self._sn if self._connected else None

    @property
    def joint_limits(self):
        digits = self._sn[2:6]
        tight = digits.isdigit() and 1305 <= int(digits) < 8500
        return JOINT_LIMITS_1305 if tight else JOINT_LIMITS

    @property
    def realtime_tcp_speed(self):
        return self.moving_speed

    # --- test controls ----------------------------------------------------------------------
    def drop_link(self):
        """The network goes away (cable pulled, controller rebooting)."""
        self._connected = False

    def raise_controller_error(self, code):
        """A controller error (C31 collision, C35 boundary): stop, disable, drop to mode 0."""
        self._error = code
        self._state = 4
        self._mode = 0
        self._pending_mode = 0
        self._enabled = False
        self.moving_speed = 0.0

    def outside_enable(self, mode=0):
        """Another client (UFACTORY Studio) clears the error and re-enables the arm."""
        self._error = self.sticky_error
        self._warn = 0
        self._enabled = True
        self._mode = self._pending_mode = mode
        self._state = 2

    def pause(self):
        """The arm is paused (state 3: set_state(3) from another client, the control box)."""
        self._state = 3
        self.report_now()

    def _log(self, name, *args, **kwargs):
        self.calls.append((name, args, kwargs))

    def names(self):
        return [c[0] for c in self.calls]

    def _wait_until_not_pause(self):
        """`xarm_wait_until_not_pause`: no timeout, woken by set_state."""
        with self._pause:
            while self._connected and self.state == 3:
                self._pause.wait(0.05)

    def _move_code(self):
        if not self._connected:
            return NOT_CONNECTED
        if self._error:
            return self._reply(HAS_ERROR)
        if not (self._enabled and self._state in (1, 2)):
            return self._reply(NOT_READY)
        return None

    def _read_timeout(self, name):
        left = self.read_timeouts.get(name, 0)
        if left:
            self.read_timeouts[name] = left - 1
            return True
        return False

    # --- connection -------------------------------------------------------------------------
    def connect(self, port=None, baudrate=None, timeout=None, axis=None, **kwargs):
        self._log("connect", port)
        if self._connected:
            return
        if not self.reachable:
            raise Exception('connect socket failed')
        self._connected = True
        self.connect_count += 1
        self.report_now()

    def disconnect(self):
        self._log("disconnect")
        self._connected = False
        with self._pause:
            self._pause.notify_all()

    # --- enable sequence --------------------------------------------------------------------
    def clean_warn(self):
        self._log("clean_warn")
        if not self._connected:
            return NOT_CONNECTED
        self._warn = 0
        return self._reply(HAS_ERROR if self._error else 0)  # raw status

    def clean_error(self):
        self._log("clean_error")
        if not self._connected:
            return NOT_CONNECTED
        self._error = self.sticky_error
        self.get_state()
        return self._reply(HAS_ERROR if self._error else HAS_WARN if self._warn else 0)  # raw

    def motion_enable(self, enable=True, servo_id=None):
        self._log("motion_enable", enable=enable)
        if not self._connected:
            return NOT_CONNECTED
        self._enabled = bool(enable)
        self.get_state()
        return 0

    def set_mode(self, mode=0, detection_param=0):
        self._log("set_mode", mode)
        if not self._connected:
            return NOT_CONNECTED
        if not self._error:
            self._pending_mode = mode
        return 0

    def set_state(self, state=0):
        self._log("set_state", state)
        if not self._connected:
            return NOT_CONNECTED
        if state == 0:
            if self._enabled and not self._error:
                self._mode = self._pending_mode
                self._state = 2
            else:
                self._state = 4
        elif state in (3, 4, 6):
            self._state = {3: 3, 4: 4, 6: 4}[state]
        if state == 4:
            self.moving_speed = 0.0
        self.get_state()
        if self._state != 3:
            with self._pause:
                self._pause.notify_all()
        return 0

    def get_state(self):
        if not self._connected:
            return NOT_CONNECTED, NOT_CONNECTED_READ
        self._report["state"] = self._state
        return 0, self._state

    def get_err_warn_code(self, show=False, lang='en'):
        if not self._connected:
            return NOT_CONNECTED, NOT_CONNECTED_READ
        if self._read_timeout("get_err_warn_code"):
            return REPLY_TIMEOUT, [self._report["error"], self._report["warn"]]
        self._report["error"], self._report["warn"] = self._error, self._warn
        return 0, [self._error, self._warn]

    def emergency_stop(self):
        """`XArm.emergency_stop`: set_state(4) (repeated until the state reads 4)."""
        self._log("emergency_stop")
        if not self._connected:
            return
        self._state = 4
        self.moving_speed = 0.0
        self.get_state()
        with self._pause:
            self._pause.notify_all()

    # --- reduced mode and safety boundary ---------------------------------------------------
    def set_reduced_mode(self, on_off):
        self._log("set_reduced_mode", on_off)
        if not self._connected:
            return NOT_CONNECTED
        self.reduced_on = bool(on_off)
        return self._reply()

    def set_fence_mode(self, on_off):
        self._log("set_fence_mode", on_off)
        if not self._connected:
            return NOT_CONNECTED
        self.fence_on = bool(on_off)
        return [self._reply()]  # the SDK returns the reply list here

    def set_reduced_max_tcp_speed(self, speed):
        self._log("set_reduced_max_tcp_speed", speed)
        if not self._connected:
            return NOT_CONNECTED
        self.reduced_tcp_speed = float(speed)
        return self._reply()

    def set_reduced_max_joint_speed(self, speed, is_radian=None):
        self._log("set_reduced_max_joint_speed", speed)
        if not self._connected:
            return NOT_CONNECTED
        radian = self.is_radian if is_radian is None else is_radian
        self.reduced_joint_speed = float(speed) if radian else math.radians(speed)
        return self._reply()

    def set_reduced_tcp_boundary(self, boundary):
        self._log("set_reduced_tcp_boundary", list(boundary))
        if not self._connected:
            return NOT_CONNECTED
        assert len(boundary) >= 6
        b = list(map(int, boundary))
        self.reduced_xyz = [*sorted(b[0:2], reverse=True), *sorted(b[2:4], reverse=True),
                            *sorted(b[4:6], reverse=True)]
        return self._reply()

    def set_reduced_joint_range(self, joint_range, is_radian=None):
        self._log("set_reduced_joint_range", list(joint_range))
        if not self._connected:
            return NOT_CONNECTED
        assert len(joint_range) >= 12
        radian = self.is_radian if is_radian is None else is_radian
        limits = [0.0] * 14
        for i in range(6):
            lo, hi = sorted(map(float, joint_range[2 * i:2 * i + 2]))
            if not radian:
                lo, hi = math.radians(lo), math.radians(hi)
            lim_lo, lim_hi = self.joint_limits[i]
            lo, hi = max(lo, lim_lo), min(hi, lim_hi)
            if lo >= lim_hi or hi <= lim_lo:
                return OUT_OF_RANGE
            limits[2 * i:2 * i + 2] = [lo, hi]
        self.reduced_jrange = limits
        return self._reply()

    def get_reduced_states(self, is_radian=None):
        if not self._connected:
            return NOT_CONNECTED, NOT_CONNECTED_READ
        radian = self.is_radian if is_radian is None else is_radian
        jspeed = self.reduced_joint_speed if radian else round(math.degrees(self.reduced_joint_speed), 1)
        jrange = (list(self.reduced_jrange) if radian
                  else [round(math.degrees(v), 2) for v in self.reduced_jrange])
        return 0, [int(self.reduced_on), list(self.reduced_xyz), self.reduced_tcp_speed, jspeed,
                   jrange, int(self.fence_on), 0]

    def _inside_boundary(self, xyz_mm):
        if not self.fence_on:
            return True
        b = self.reduced_xyz
        return b[1] <= xyz_mm[0] <= b[0] and b[3] <= xyz_mm[1] <= b[2] and b[5] <= xyz_mm[2] <= b[4]

    # --- reads ------------------------------------------------------------------------------
    def _pose_mm_deg(self):
        m = self.kin.fk_matrix(self._joints)
        xyz = (m[:3, 3] * 1000.0).tolist()
        return xyz + [math.degrees(a) for a in _rpy(m[:3, :3])]

    def get_position(self, is_radian=None):
        if not self._connected:
            return NOT_CONNECTED, NOT_CONNECTED_READ
        pose = self._pose_mm_deg()
        if self.is_radian if is_radian is None else is_radian:
            pose = pose[:3] + [math.radians(a) for a in pose[3:]]
        code = REPLY_TIMEOUT if self._read_timeout("get_position") else 0
        return code, [round(v, 6) for v in pose]

    def get_servo_angle(self, servo_id=None, is_radian=None, is_real=False):
        if not self._connected:
            return NOT_CONNECTED, NOT_CONNECTED_READ
        q = self._joints.tolist() + [0.0]
        if not (self.is_radian if is_radian is None else is_radian):
            q = [math.degrees(a) for a in q]
        code = REPLY_TIMEOUT if self._read_timeout("get_servo_angle") else 0
        return code, [round(v, 6) for v in q]

    # --- motion -----------------------------------------------------------------------------
    def set_position(self, x=None, y=None, z=None, roll=None, pitch=None, yaw=None, radius=None,
                     speed=None, mvacc=None, mvtime=None, relative=False, is_radian=None,
                     wait=False, timeout=None, **kwargs):
        self._wait_until_not_pause()
        self._log("set_position", x=x, y=y, z=z, roll=roll, pitch=pitch, yaw=yaw, speed=speed,
                  mvacc=mvacc, wait=wait, mode=self._mode)
        code = self._move_code()
        if code is not None:
            return code
        if self.warn_next_move:
            self._warn, self.warn_next_move = self.warn_next_move, 0
            return self._reply(0)  # the SDK maps a warning on a motion reply to 0
        xyz_mm = [float(x), float(y), float(z)]
        if not self._inside_boundary(xyz_mm):
            reply = self._reply(0)  # accepted; the controller trips C35 at the boundary
            self.raise_controller_error(35)
            return reply
        target = np.array(xyz_mm) / 1000.0
        res = self.kin.ik(self._joints, target)
        if not res.ok:
            self._warn = 14  # W14: instruction has no solution; the target is dropped
            return self._reply(0)
        self.moves.append((self._mode, xyz_mm + [roll, pitch, yaw]))
        if not self.freeze_motion:
            self._joints = res.joints
        self.moving_speed = float(speed or 0.0)
        self._state = 1 if self.freeze_motion else 2
        return self._reply(0)

    def set_servo_angle(self, servo_id=None, angle=None, speed=None, mvacc=None, mvtime=None,
                        relative=False, is_radian=None, wait=False, timeout=None, radius=None,
                        **kwargs):
        self._wait_until_not_pause()
        self._log("set_servo_angle", angle=angle, speed=speed, mvacc=mvacc, wait=wait)
        code = self._move_code()
        if code is not None:
            return code
        if self.warn_next_move:
            self._warn, self.warn_next_move = self.warn_next_move, 0
            return self._reply(0)
        q = np.asarray(angle[:6], dtype=np.float64)
        self._joints = q if (self.is_radian if is_radian is None else is_radian) else np.radians(q)
        return self._reply(0)

    # --- gripper ----------------------------------------------------------------------------
    def set_gripper_enable(self, enable, **kwargs):
        self._log("set_gripper_enable", enable)
        if not self._connected:
            return NOT_CONNECTED
        self.gripper_enabled = bool(enable)
        return 0

    def set_gripper_mode(self, mode, **kwargs):
        self._log("set_gripper_mode", mode)
        return NOT_CONNECTED if not self._connected else 0

    def set_gripper_speed(self, speed, **kwargs):
        self._log("set_gripper_speed", speed)
        if not self._connected:
            return NOT_CONNECTED
        if self.gripper_fault:
            return END_EFFECTOR_HAS_FAULT
        self.gripper_speed = speed
        return 0

    def set_gripper_position(self, pos, wait=False, speed=None, auto_enable=False, timeout=None,
                             **kwargs):
        self._wait_until_not_pause()
        self._log("set_gripper_position", pos, wait=wait)
        if not self._connected:
            return NOT_CONNECTED
        if self.gripper_fault:
            return END_EFFECTOR_HAS_FAULT
        self.gripper_pulse = float(pos)
        return 0

    def get_gripper_position(self, **kwargs):
        if not self._connected:
            return NOT_CONNECTED, None
        if self.gripper_fault:
            return END_EFFECTOR_HAS_FAULT  # a bare int, as `_get_modbus_gripper_position`
        if self._read_timeout("get_gripper_position"):
            return REPLY_TIMEOUT, None
        return 0, self.gripper_pulse


def _rpy(r):
    """xArm roll/pitch/yaw (R = Rz Ry Rx), radians."""
    pitch = math.asin(-max(-1.0, min(1.0, float(r[2, 0]))))
    return [math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])]
