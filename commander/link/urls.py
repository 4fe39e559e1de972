"""Connection strings, in MAVSDK and pymavlink spelling, and the fleet range form.

Accepted (host may be empty for udpin, meaning 0.0.0.0):

- ``udpin://0.0.0.0:14540`` / ``udpin:0.0.0.0:14540`` / ``udp://:14540`` (MAVSDK's old form)
  listen; replies go to whoever sent.
- ``udpout://host:port`` / ``udpout:host:port`` send to a fixed address.
- ``tcpout://host:port`` / ``tcp:host:port`` connect over TCP.
- ``serial:///dev/ttyUSB0:57600`` / ``/dev/ttyUSB0:57600`` / ``serial:/dev/ttyUSB0,57600``.
- A range for fleets: ``udpin://0.0.0.0:14540+20`` is twenty listeners on 14540..14559.

Every connection of a list shares one MAVLink network: one set of system ids (1..254),
however many ports and links carry it. A fleet of more than 254 vehicles flies as several
networks (several radios, or port ranges of simulators each numbering its vehicles from
1): ``network_groups`` takes a list of lists, one inner list per network.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass


class ConnectionStringError(ValueError):
    pass


@dataclass(frozen=True)
class Endpoint:
    kind: str
    """``udpin``, ``udpout``, ``tcpout`` or ``serial``."""
    host: str
    port: int
    """UDP/TCP port, or the baud rate for serial."""
    device: str = ""

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial://{self.device}:{self.port}"
        return f"{self.kind}://{self.host}:{self.port}"


_ALIASES = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcpout": "tcpout",
            "tcp": "tcpout", "serial": "serial"}


def parse(url: str) -> list[Endpoint]:
    """One connection string -> its endpoints (several for the range form)."""
    text = url.strip()
    m = re.fullmatch(r"([a-z]+):(?://)?(.*)", text)
    if m is None or m.group(1) not in _ALIASES:
        if text.startswith("/dev/") or text.upper().startswith("COM"):
            return [_serial(text, url)]
        raise ConnectionStringError(
            f"connection {url!r}: expected udpin://HOST:PORT, udpout://HOST:PORT, "
            "tcpout://HOST:PORT or serial:///dev/DEVICE:BAUD")
    kind, rest = _ALIASES[m.group(1)], m.group(2)
    if kind == "serial":
        return [_serial(rest, url)]
    hm = re.fullmatch(r"(\[[^\]]*\]|[^:]*):(\d+)(?:\+(\d+))?", rest)
    if hm is None:
        raise ConnectionStringError(f"connection {url!r}: expected HOST:PORT or HOST:PORT+COUNT")
    host = hm.group(1).strip("[]") or ("0.0.0.0" if kind == "udpin" else "")
    if not host:
        raise ConnectionStringError(f"connection {url!r}: {kind} needs a host")
    port = int(hm.group(2))
    count = int(hm.group(3)) if hm.group(3) else 1
    if not 0 < port < 65536 or count < 1 or port + count - 1 > 65535:
        raise ConnectionStringError(f"connection {url!r}: port out of range")
    return [Endpoint(kind, host, port + k) for k in range(count)]


def _serial(rest: str, url: str) -> Endpoint:
    sm = re.fullmatch(r"(.+?)[:,@](\d+)", rest)
    if sm is None:
        raise ConnectionStringError(f"connection {url!r}: expected serial:///dev/DEVICE:BAUD")
    return Endpoint("serial", "", int(sm.group(2)), device=sm.group(1))


def parse_all(urls: list[str]) -> list[Endpoint]:
    out: list[Endpoint] = []
    for u in urls:
        out.extend(parse(u))
    return out


def network_groups(connect: Sequence[str | Sequence[str]]) -> list[list[str]]:
    """The connection strings of each MAVLink network. A list of strings is one network
    (as ever: all its links share the system ids); a list whose items are lists is one
    network per item (a bare string item is a network of its own)."""
    if all(isinstance(c, str) for c in connect):
        return [list(connect)] if connect else []  # type: ignore[arg-type]
    return [[c] if isinstance(c, str) else list(c) for c in connect]
