"""An in-memory stand-in for `xarm.wrapper.XArmAPI` (SDK 1.18), for unit tests.

It mirrors the methods the bridge uses, with the SDK's names and keyword arguments, its
`(code, value)` returns for reads and bare `code` returns for writes, and its error behaviour
(read from the SDK's source, xarm/x3/base.py, xarm/x3/xarm.py, xarm/x3/decorator.py):

- not connected: writes return -1, reads return (-1, 'xArm is not connect');
  `connect()` on an unreachable address raises a bare `Exception('connect socket failed')`;
- reads pass through uncleared errors and warnings with code 0 (`_check_code` maps 1, 2, 9 to 0
  for non-move commands);
- motion commands return 1 while a controller error is uncleared, 9 while the state is not
  ready (not enabled, stopped, or after `set_mode` until `set_state(0)`); a warning alone
  does not block motion;
- a controller error arises after a command was accepted (the target is checked by the
  controller, C35 for a safety boundary), stops the arm (state 4), and blocks motion until
  `clean_error`, `motion_enable(True)`, `set_state(0)`;
- `emergency_stop()` sets state 4; `get_servo_angle` returns 7 values on a 6-axis arm.

Poses are mm / degrees; the arm reaches each accepted target at once (joints by our IK).
"""

from __future__ import annotations

import math

import numpy as np

from services.robot_bridge.kinematics import XArm6Kinematics

NOT_CONNECTED = -1
HAS_ERROR = 1
NOT_READY = 9


class FakeXArmAPI:
    """Fake `XArmAPI(port, is_radian=False, do_not_open=True)`."""

    def __init__(self, port=None, is_radian=False, do_not_open=False, *, kinematics=None,
                 joints=None, boundary_mm=None, reachable=True, sticky_error=0, **kwargs):
        self.port = port
        self.is_radian = is_radian
        self.kin = kinematics or XArm6Kinematics()
        self.reachable = reachable
        self.calls: list[tuple[str, tuple, dict]] = []
        self._connected = False
        self._enabled = False
        self._state = 4
        self._mode = 0
        self._warn = 0
        self._joints = np.array(joints if joints is not None else
                                [0.0, -0.4, -0.6, 0.0, 1.0, 0.0], dtype=np.float64)
        # controller safety boundary (x_min, x_max, y_min, y_max, z_min, z_max), mm
        self.boundary_mm = boundary_mm
        self.gripper_pulse = 850.0
        self.gripper_enabled = False
        self.connect_count = 0
        self.sticky_error = sticky_error  # an error clean_error cannot clear (C1: button pushed in)
        self._error = sticky_error
        if not do_not_open:
            self.connect()

    # --- properties as in XArmAPI -----------------------------------------------------------
    @property
    def connected(self):
        return self._connected

    @property
    def mode(self):
        return self._mode

    @property
    def state(self):
        return self._state

    @property
    def error_code(self):
        return self._error

    @property
    def warn_code(self):
        return self._warn

    @property
    def has_err_warn(self):
        return bool(self._error or self._warn)

    # --- test controls ----------------------------------------------------------------------
    def drop_link(self):
        """The network goes away (cable pulled, controller rebooting)."""
        self._connected = False

    def raise_controller_error(self, code):
        self._error = code
        self._state = 4

    def _log(self, name, *args, **kwargs):
        self.calls.append((name, args, kwargs))

    def names(self):
        return [c[0] for c in self.calls]

    def _ready(self):
        return self._enabled and self._state in (1, 2)

    def _move_code(self):
        if not self._connected:
            return NOT_CONNECTED
        if self._error:
            return HAS_ERROR
        if not self._ready():
            return NOT_READY
        return 0

    # --- connection -------------------------------------------------------------------------
    def connect(self, port=None, baudrate=None, timeout=None, axis=None, **kwargs):
        self._log("connect", port)
        if not self.reachable:
            raise Exception('connect socket failed')
        self._connected = True
        self.connect_count += 1
        self._state = 4 if not self._enabled else self._state

    def disconnect(self):
        self._log("disconnect")
        self._connected = False

    # --- enable sequence --------------------------------------------------------------------
    def clean_warn(self):
        self._log("clean_warn")
        if not self._connected:
            return NOT_CONNECTED
        self._warn = 0
        return 0

    def clean_error(self):
        self._log("clean_error")
        if not self._connected:
            return NOT_CONNECTED
        self._error = self.sticky_error
        return 0

    def motion_enable(self, enable=True, servo_id=None):
        self._log("motion_enable", enable=enable)
        if not self._connected:
            return NOT_CONNECTED
        self._enabled = bool(enable)
        return 0

    def set_mode(self, mode=0, detection_param=0):
        self._log("set_mode", mode)
        if not self._connected:
            return NOT_CONNECTED
        self._mode = mode
        self._state = 4  # a new mode takes effect after set_state(0)
        return 0

    def set_state(self, state=0):
        self._log("set_state", state)
        if not self._connected:
            return NOT_CONNECTED
        if state == 0:
            self._state = 2 if (self._enabled and not self._error) else 4
        elif state in (3, 4, 6):
            self._state = {3: 3, 4: 4, 6: 4}[state]
        return 0

    def get_state(self):
        if not self._connected:
            return NOT_CONNECTED, 'xArm is not connect'
        return 0, self._state

    def get_err_warn_code(self, show=False, lang='en'):
        if not self._connected:
            return NOT_CONNECTED, 'xArm is not connect'
        return 0, [self._error, self._warn]

    def emergency_stop(self):
        self._log("emergency_stop")
        self._state = 4

    # --- reads ------------------------------------------------------------------------------
    def get_position(self, is_radian=None):
        if not self._connected:
            return NOT_CONNECTED, 'xArm is not connect'
        m = self.kin.fk_matrix(self._joints)
        xyz = (m[:3, 3] * 1000.0).tolist()
        rpy = _rpy(m[:3, :3])
        if not (self.is_radian if is_radian is None else is_radian):
            rpy = [math.degrees(a) for a in rpy]
        return 0, [round(v, 6) for v in xyz + rpy]

    def get_servo_angle(self, servo_id=None, is_radian=None, is_real=False):
        if not self._connected:
            return NOT_CONNECTED, 'xArm is not connect'
        q = self._joints.tolist() + [0.0]
        if not (self.is_radian if is_radian is None else is_radian):
            q = [math.degrees(a) for a in q]
        return 0, [round(v, 6) for v in q]

    # --- motion -----------------------------------------------------------------------------
    def set_position(self, x=None, y=None, z=None, roll=None, pitch=None, yaw=None, radius=None,
                     speed=None, mvacc=None, mvtime=None, relative=False, is_radian=None,
                     wait=False, timeout=None, **kwargs):
        self._log("set_position", x=x, y=y, z=z, roll=roll, pitch=pitch, yaw=yaw, speed=speed,
                  mvacc=mvacc, wait=wait)
        code = self._move_code()
        if code:
            return code
        target = np.array([x, y, z], dtype=np.float64) / 1000.0
        if self.boundary_mm is not None:
            b = self.boundary_mm
            mm = target * 1000.0
            if not (b[0] <= mm[0] <= b[1] and b[2] <= mm[1] <= b[3] and b[4] <= mm[2] <= b[5]):
                self.raise_controller_error(35)  # accepted, then the controller trips C35
                return 0
        res = self.kin.ik(self._joints, target)
        if not res.ok:
            self.raise_controller_error(40 if res.reason == "no_ik_solution" else 23)
            return 0
        self._joints = res.joints
        self._state = 2
        return 0

    def set_servo_angle(self, servo_id=None, angle=None, speed=None, mvacc=None, mvtime=None,
                        relative=False, is_radian=None, wait=False, timeout=None, radius=None,
                        **kwargs):
        self._log("set_servo_angle", angle=angle, speed=speed, mvacc=mvacc, wait=wait)
        code = self._move_code()
        if code:
            return code
        q = np.asarray(angle[:6], dtype=np.float64)
        self._joints = q if (self.is_radian if is_radian is None else is_radian) else np.radians(q)
        return 0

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

    def set_gripper_position(self, pos, wait=False, speed=None, auto_enable=False, timeout=None,
                             **kwargs):
        self._log("set_gripper_position", pos, wait=wait)
        if not self._connected:
            return NOT_CONNECTED
        self.gripper_pulse = float(pos)
        return 0

    def get_gripper_position(self, **kwargs):
        if not self._connected:
            return NOT_CONNECTED, None
        return 0, self.gripper_pulse


def _rpy(r):
    """xArm roll/pitch/yaw (R = Rz Ry Rx), radians."""
    pitch = math.asin(-max(-1.0, min(1.0, float(r[2, 0]))))
    return [math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])]
