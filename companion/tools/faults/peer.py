"""The fault rig's autopilot: a pymavlink peer on a real UDP socket on 127.0.0.1.

It is the other end of the service's MAVLink link, not a mock of the service: system 1,
component 1, ArduPilot-like (HEARTBEAT armed, ATTITUDE and DISTANCE_SENSOR stamped in its boot
time, TIMESYNC answered with its boot time). Its boot time is the rig's simulated time plus a
boot offset (so a reboot or a clock stepping back is a change of that offset). A thread receives
(the service's VISION_POSITION_ESTIMATE, STATUSTEXT, HEARTBEAT, TIMESYNC requests) and sends a
HEARTBEAT every wall-clock second; the rig's loop sends the per-frame ATTITUDE and
DISTANCE_SENSOR and any injected bytes (:meth:`send_raw`) from its own thread. One lock keeps
the encoder's sequence numbers whole.
"""
from __future__ import annotations

import select
import socket
import threading
import time

from pymavlink.dialects.v20 import ardupilotmega as M

__all__ = ["AutopilotPeer", "M"]


class AutopilotPeer:
    def __init__(self, boot_offset_s: float = 1000.0):
        self.mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self.rx = M.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx.robust_parsing = True
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        self.port = self.sock.getsockname()[1]
        self.addr = None                     # the service's address (learnt from its first datagram)
        self.boot_offset = float(boot_offset_s)   # boot time = sim time + this
        self.t_sim = 0.0                     # the rig's simulated time (s), set by the rig
        self.silent = False                  # reboot: nothing sent, nothing answered
        self.lock = threading.Lock()
        self.vpe: list[tuple] = []          # (t_sim at arrival, message, time.monotonic() at arrival)
        self.statustext: list[tuple[float, str]] = []
        self.heartbeats = 0
        self.bytes_in = 0
        self.sent_packets = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fault-peer", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ clock
    def boot_time(self, t_sim: float | None = None) -> float:
        return (self.t_sim if t_sim is None else t_sim) + self.boot_offset

    # ------------------------------------------------------------------ sending
    def send(self, msg) -> None:
        with self.lock:
            buf = msg.pack(self.mav)
            self.mav.seq = (self.mav.seq + 1) % 256
        self.send_raw(buf)

    def send_raw(self, buf: bytes) -> None:
        if self.addr is None or self.silent:
            return
        try:
            self.sock.sendto(buf, self.addr)
            self.sent_packets += 1
        except OSError:
            pass

    def heartbeat(self) -> None:
        self.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                              M.MAV_MODE_FLAG_SAFETY_ARMED, 4, M.MAV_STATE_ACTIVE, 3))

    def attitude(self, t_boot: float, roll: float, pitch: float, yaw: float) -> None:
        self.send(M.MAVLink_attitude_message(int(round(t_boot * 1000)) & 0xFFFFFFFF, roll, pitch,
                                             yaw, 0.0, 0.0, 0.0))

    def distance(self, t_boot: float, cm: int, min_cm: int = 20, max_cm: int = 4000) -> None:
        self.send(M.MAVLink_distance_sensor_message(int(round(t_boot * 1000)) & 0xFFFFFFFF, min_cm,
                                                    max_cm, int(cm) & 0xFFFF, 0, 0, 25, 0))

    # ------------------------------------------------------------------ reading
    def vpes(self) -> list:
        with self.lock:
            return list(self.vpe)

    def texts(self) -> list:
        with self.lock:
            return list(self.statustext)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        try:
            self.sock.close()
        except OSError:
            pass

    def _run(self) -> None:
        next_hb = time.monotonic()
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([self.sock], [], [], 0.05)
            except (OSError, ValueError):
                return
            if r:
                try:
                    data, addr = self.sock.recvfrom(65536)
                except OSError:
                    continue
                self.addr = addr
                self.bytes_in += len(data)
                for m in self.rx.parse_buffer(data) or []:
                    typ = m.get_type()
                    if typ == "VISION_POSITION_ESTIMATE":
                        with self.lock:
                            self.vpe.append((self.t_sim, m, time.monotonic()))
                    elif typ == "STATUSTEXT":
                        with self.lock:
                            self.statustext.append((self.t_sim, m.text))
                    elif typ == "HEARTBEAT":
                        self.heartbeats += 1
                    elif typ == "TIMESYNC" and m.tc1 == 0 and not self.silent:
                        self.send(M.MAVLink_timesync_message(int(self.boot_time() * 1e9), m.ts1))
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 1.0
                if not self.silent:
                    self.heartbeat()
