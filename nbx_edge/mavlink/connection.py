"""Opening MAVLink links: connection strings, MAVLink 2, our HEARTBEAT as an onboard component.

Connection strings are everything pymavlink's ``mavlink_connection`` takes (``udpin:HOST:PORT``,
``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, ``/dev/ttyUSB0`` with ``baud``,
``/dev/ttyACM0,921600``, ``flight.tlog``) plus the short form ``udp:PORT``, which pymavlink rejects:
it listens on 0.0.0.0:PORT (what PX4/ArduPilot companion links send to).
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass

os.environ["MAVLINK20"] = "1"  # before mavutil is imported

from pymavlink import mavutil as _mavutil  # noqa: E402

DIALECT = "common"


def mavutil():
    """pymavlink's mavutil with the MAVLink 2 ``common`` dialect selected."""
    if getattr(_mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "1.0") != "2.0" or _mavutil.current_dialect != DIALECT:
        os.environ["MAVLINK20"] = "1"
        _mavutil.set_dialect(DIALECT)
    return _mavutil


def mavlink():
    """The MAVLink 2 message module (constants, ``MAVLink_*_message`` classes)."""
    return mavutil().mavlink


LOG_SUFFIXES = (".tlog", ".mavlink")


def expand_connection(conn: str) -> str:
    """pymavlink connection string for ``conn``; ``udp:PORT`` -> ``udpin:0.0.0.0:PORT``.

    Raises ValueError naming the problem for an empty string, a bad port, or a missing log file.
    """
    conn = conn.strip()
    if not conn:
        raise ValueError("empty MAVLink connection string (try udp:14550, tcp:127.0.0.1:5760, /dev/ttyACM0,921600, flight.tlog)")
    m = re.fullmatch(r"udp:(\d+)", conn)
    if m:
        port = int(m.group(1))
        if not 0 < port < 65536:
            raise ValueError(f"UDP port out of range in {conn!r}")
        return f"udpin:0.0.0.0:{port}"
    m = re.fullmatch(r"(udp|udpin|udpout|tcp|tcpin):([^:]*):(\d+)", conn)
    if m and not int(m.group(3)) < 65536 or m and int(m.group(3)) == 0 and m.group(1) in ("udpout", "tcp"):
        raise ValueError(f"port out of range in {conn!r} (0 picks a free port only when listening)")
    if is_log(conn) and not os.path.exists(conn):
        raise ValueError(f"MAVLink log {conn!r} does not exist")
    return conn


def is_log(conn: str) -> bool:
    """True for a telemetry log replay (``.tlog``)."""
    return conn.lower().endswith(LOG_SUFFIXES)


@dataclass
class LinkConfig:
    """How we appear on the link. ``system_id`` 0 = take the vehicle's once its heartbeat is seen."""

    system_id: int = 0
    component_id: int = 196  # MAV_COMP_ID_OBSTACLE_AVOIDANCE
    baud: int = 921600
    heartbeat_period_s: float = 1.0


def open_link(conn: str, config: LinkConfig | None = None):
    """Open a pymavlink connection for ``conn`` (see module docstring) speaking MAVLink 2."""
    config = config or LinkConfig()
    mu = mavutil()
    device = expand_connection(conn)
    baud = config.baud
    m = re.fullmatch(r"(/dev/[^,]+),(\d+)", device)
    if m:
        device, baud = m.group(1), int(m.group(2))
    kwargs = dict(
        baud=baud,
        source_system=config.system_id or 1,
        source_component=config.component_id,
        dialect=DIALECT,
        autoreconnect=device.startswith("tcp:"),
    )
    if is_log(device):
        kwargs["notimestamps"] = False
    link = mu.mavlink_connection(device, **kwargs)
    if link.WIRE_PROTOCOL_VERSION != "2.0":
        raise RuntimeError("pymavlink is not speaking MAVLink 2 (MAVLINK20 was not honoured)")
    return link


class Heartbeat:
    """Our HEARTBEAT at ``period_s``: onboard controller, no autopilot, obstacle-avoidance component."""

    def __init__(self, link, period_s: float = 1.0):
        self.link = link
        self.period_s = period_s
        self._next = 0.0
        self.sent = 0

    def poll(self, now: float | None = None) -> bool:
        """Send one heartbeat if it is due; returns True when one was sent."""
        now = time.monotonic() if now is None else now
        if now < self._next:
            return False
        ml = mavlink()
        self.link.mav.heartbeat_send(
            ml.MAV_TYPE_ONBOARD_CONTROLLER, ml.MAV_AUTOPILOT_INVALID, 0, 0, ml.MAV_STATE_ACTIVE
        )
        self.sent += 1
        self._next = now + self.period_s if now - self._next > self.period_s else self._next + self.period_s
        return True
