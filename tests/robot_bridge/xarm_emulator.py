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

What the controller does with each request, and the state report's content, is
`xarm_controller_model.py`; this module serves it on the SDK's sockets.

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
import random
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

from services.robot_bridge.kinematics import XArm6Kinematics
from tests.robot_bridge.xarm_controller_model import TICK, XArmControllerModel

CONTROL_PORT = 502  # XCONF.SocketConf.TCP_CONTROL_PORT
REPORT_NORMAL_PORT = 30001  # TCP_REPORT_NORM_PORT
REPORT_RICH_PORT = 30002  # TCP_REPORT_RICH_PORT


@dataclass
class Request:
    """One request as it arrived: which client, register, payload."""

    client: int
    register: int
    payload: bytes
    time: float = field(default_factory=time.monotonic)


class XArmEmulator(XArmControllerModel):
    """The xArm-6 controller on its TCP ports: command port and state reports.

    Args:
        host: address to bind; None picks a free one in 127.0.0.0/8 (the SDK's ports are fixed).
        control_port, normal_port, rich_port: ports to serve (the SDK's by default).
        report_period: seconds between state reports (0.2: the rich report's 5 Hz).
        kinematics, joints, firmware, sn: the controller's (`XArmControllerModel`).
    """

    def __init__(self, host: str | None = None, *, control_port: int = CONTROL_PORT,
                 normal_port: int = REPORT_NORMAL_PORT, rich_port: int = REPORT_RICH_PORT,
                 report_period: float = 0.2, kinematics: XArm6Kinematics | None = None,
                 joints=None, firmware=(2, 3, 0), sn: str = "XI130412B21C01") -> None:
        super().__init__(kinematics=kinematics, joints=joints, firmware=firmware, sn=sn)
        self.report_period = report_period
        self.withhold: dict[int, int] = {}  # lever: register -> replies still to leave out
        self.requests: list[Request] = []
        self._clients = 0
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

    def requests_of(self, register: int, client: int | None = None) -> list[Request]:
        with self.lock:
            return [r for r in self.requests if r.register == register and client in (None, r.client)]

    def _motion_loop(self) -> None:
        last = time.monotonic()
        while not self._closing.wait(TICK):
            now = time.monotonic()
            with self.lock:
                self._advance(now - last)
            last = now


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
