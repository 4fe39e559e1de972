"""MAVLink 2 message signing for one endpoint: the key file, the per-stream replay rules,
and the reasons a frame was refused, counted per sending system.

What the MAVLink specification says (mavlink.io, "Message Signing"), and what is done here:

- A signed frame has bit 0x01 of ``incompat_flags`` set and 13 bytes appended: the link id
  (8 bits), a timestamp (48 bits, units of 10 µs since 2015-01-01 00:00 GMT) and the first
  48 bits of ``SHA-256(secret_key + header + payload + CRC + link id + timestamp)``.
- The secret key is 32 bytes shared by every trusted system.
- Timestamps increase strictly per *stream*, one stream per (system id, component id,
  link id); a frame whose timestamp is not newer than the last one accepted on its stream
  is a replay. A stream not seen before is accepted unless its timestamp is more than one
  minute older than the receiver's own timestamp. The receiver's timestamp follows the
  newest accepted frame, and a sender adds one per frame (so a burst above 100,000 frames
  per second runs ahead of the clock).

pymavlink implements the frame (``MAVLink.signing``, ``sign_outgoing``) and this module
signs through it (``Signing.arm_encoder``). Its receive check is not used: it records a
frame's timestamp for the stream *before* it compares the signature, so one forged frame
with a wrong signature and a far-future timestamp makes every genuine frame of that stream
look like a replay afterwards (a denial of service by anyone who can send a datagram); and
it folds every refusal into ``badsig_count``/``reject_count``, where an operator needs to
tell "this vehicle has another key" (bad signature) from "someone replays frames"
(replay). ``Signing.check`` compares the signature first and moves the stream only on a
good one, and counts refusals by reason (``REASONS``) per sending system id.

PX4 (docs.px4.io, "MAVLink Message Signing", v1.17 and later):

- the key lives on the SD card (``/mavlink/mavlink-signing-key.bin``: 32 bytes of key and
  the 8-byte timestamp, mode 0600); no key means no signing: everything goes out unsigned
  and everything is accepted; with a key, signing is active on all links including USB;
- with a key, unsigned or wrongly signed frames are refused except ``HEARTBEAT``,
  ``RADIO_STATUS``, ``ADSB_VEHICLE`` and ``COLLISION`` (``PX4_UNSIGNED_ALLOWED``): radios and
  traffic receivers that cannot sign must still be heard;
- ``SETUP_SIGNING`` is accepted on any link; without a key the first one with a valid key
  enables signing; with a key, changing it or disabling it (all-zero key and timestamp)
  needs the message signed with the current key; it is refused while armed, and applies only
  if addressed to the autopilot (or broadcast). See :func:`setup_signing_verdict`.

The ground side is stricter than PX4's receive list on one message: a vehicle with a key
signs its own heartbeats, and the commander's idea of a vehicle's armed state and mode
comes from them, so an unsigned HEARTBEAT claiming a vehicle is refused
(``GCS_UNSIGNED_ALLOWED``).

Time is passed in: ``clock()`` returns Unix seconds (the transport gives ``time.time``,
tests give fakes).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

__all__ = [
    "GCS_UNSIGNED_ALLOWED", "KEY_BYTES", "PX4_UNSIGNED_ALLOWED", "REASONS", "KeyFileError",
    "Signing", "load_key", "new_key_file", "save_key", "setup_signing_verdict",
    "timestamp_at",
]

KEY_BYTES = 32
"""Length of a MAVLink 2 signing key [bytes]."""
SIGNATURE_BYTES = 13
"""Link id (1) + timestamp (6) + signature (6)."""
MAVLINK_EPOCH = 1420070400.0
"""2015-01-01 00:00:00 GMT in Unix seconds: the signing timestamp's zero."""
TICKS_PER_SECOND = 100_000
"""The signing timestamp counts 10 µs units."""
NEW_STREAM_WINDOW = 60 * TICKS_PER_SECOND
"""A stream not seen before may start at most one minute behind the receiver's timestamp."""
IFLAG_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED

PX4_UNSIGNED_ALLOWED = frozenset({
    mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS,
    mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE, mavlink.MAVLINK_MSG_ID_COLLISION,
})
"""Messages PX4 accepts unsigned (or wrongly signed) while signing is active (its
"unsigned message allowlist")."""
GCS_UNSIGNED_ALLOWED = PX4_UNSIGNED_ALLOWED - {mavlink.MAVLINK_MSG_ID_HEARTBEAT}
"""What the commander accepts unsigned from a signed link: PX4's list without HEARTBEAT
(a signed vehicle signs its heartbeats; a forged one would fake its armed state or mode)."""

REASONS = ("unsigned", "bad_signature", "replay", "stale_stream")
"""Why a frame was refused: no signature; a signature that does not match our key (another
key, or a forgery); a timestamp not newer than the stream's last accepted one (a replay or a
reordered duplicate); a new stream starting more than a minute in the past."""


class KeyFileError(ValueError):
    """A key file that cannot be used, with the reason and the fix."""


def timestamp_at(unix_time: float) -> int:
    """The signing timestamp [10 µs since 2015-01-01 GMT] of a Unix time [s]."""
    return max(0, int((unix_time - MAVLINK_EPOCH) * TICKS_PER_SECOND))


# --- the key file ----------------------------------------------------------------------

def save_key(path: str | os.PathLike, key: bytes) -> Path:
    """Write ``key`` to a new file of mode 0600; an existing file is never overwritten (a
    fleet provisioned with the old key would be locked out)."""
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"a signing key is {KEY_BYTES} bytes, not {len(key)}")
    p = Path(path)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise KeyFileError(f"{p}: exists; a key file is never overwritten (the vehicles "
                           "holding that key would be locked out): remove it first or "
                           "choose another name") from None
    with os.fdopen(fd, "wb") as f:
        os.fchmod(f.fileno(), 0o600)  # the umask must not widen (or narrow) it
        f.write(key)
    return p


def new_key_file(path: str | os.PathLike) -> Path:
    """A fresh random key (``secrets``) in a new file of mode 0600."""
    return save_key(path, secrets.token_bytes(KEY_BYTES))


def load_key(path: str | os.PathLike) -> bytes:
    """The 32-byte key in ``path``; refused if the file is readable or writable by anyone
    but its owner (as ssh does with private keys), has another size, or is all zeros
    (SETUP_SIGNING's "disable signing" value)."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise KeyFileError(f"{p}: no such key file (make one with `swarm keys new {p}`)") \
            from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{p}: not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise KeyFileError(f"{p}: mode {mode:04o} lets other users read or change the key; "
                           f"run `chmod 600 {p}`")
    key = p.read_bytes()
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"{p}: {len(key)} bytes; a MAVLink signing key file holds exactly "
                           f"{KEY_BYTES} bytes (make one with `swarm keys new FILE`)")
    if not any(key):
        raise KeyFileError(f"{p}: an all-zero key means 'signing disabled' in SETUP_SIGNING")
    return key


# --- the signing state of one endpoint --------------------------------------------------

class Signing:
    """Key, own timestamp, per-stream timestamps and refusal counters of one endpoint.

    ``key=None``: signing inactive; frames go out unsigned and everything is accepted (a
    PX4 without a key). ``allow_unsigned``: message ids accepted without a good signature
    while a key is set.
    """

    def __init__(self, key: bytes | None, clock: Callable[[], float], *, link_id: int = 0,
                 allow_unsigned: frozenset[int] = GCS_UNSIGNED_ALLOWED):
        if key is not None and len(key) != KEY_BYTES:
            raise ValueError(f"a signing key is {KEY_BYTES} bytes, not {len(key)}")
        self.key = key
        self.clock = clock
        self.link_id = link_id & 0xFF
        self.allow_unsigned = allow_unsigned
        self.timestamp = timestamp_at(clock())
        """Our timestamp: the last one sent, or the newest accepted if that is later."""
        self.streams: dict[tuple[int, int, int], int] = {}
        """Last accepted timestamp per (system id, component id, link id)."""
        self.rejected: dict[int, Counter[str]] = {}
        """Refused frames by sending system id, then reason (``REASONS``)."""
        self.accepted: Counter[int] = Counter()
        """Frames with a good signature, by sending system id."""
        self.unsigned_allowed: Counter[int] = Counter()
        """Frames taken without a good signature because their message is allowed so."""
        self.last_reason = ""
        """Why ``check`` last refused a frame."""

    @property
    def active(self) -> bool:
        return self.key is not None

    def set_key(self, key: bytes | None, initial_timestamp: int = 0) -> None:
        """Change (or clear, ``None``) the key; streams start afresh, since the old key's
        timestamps say nothing about frames signed with the new one."""
        if key is not None and len(key) != KEY_BYTES:
            raise ValueError(f"a signing key is {KEY_BYTES} bytes, not {len(key)}")
        self.key = key
        self.streams.clear()
        self.timestamp = max(self.timestamp, int(initial_timestamp))

    # tx ---------------------------------------------------------------------------------

    def next_timestamp(self) -> int:
        """The timestamp for the next frame sent: strictly increasing, never behind the
        clock (a timestamp that lags would make a restarted peer's new stream stale)."""
        self.timestamp = max(self.timestamp + 1, timestamp_at(self.clock()))
        return self.timestamp

    def arm_encoder(self, mav: mavlink.MAVLink) -> None:
        """Set up pymavlink's signer for one frame: key, link id, this frame's timestamp
        (pymavlink then adds one, which ``next_timestamp`` does again for the next)."""
        s = mav.signing
        if self.key is None:
            s.sign_outgoing = False
            return
        s.secret_key = self.key
        s.link_id = self.link_id
        s.timestamp = self.next_timestamp()
        s.sign_outgoing = True

    # rx ---------------------------------------------------------------------------------

    def verify(self, frame: bytes) -> str | None:
        """None if ``frame`` (a whole MAVLink 2 frame) carries our signature and a timestamp
        its stream has not seen; else the reason (``REASONS``). Moves the stream (and our
        timestamp) forward only for a frame that passes."""
        if self.key is None:
            return None
        if len(frame) < 10 + 2 + SIGNATURE_BYTES or frame[0] != mavlink.PROTOCOL_MARKER_V2 \
                or not frame[2] & IFLAG_SIGNED:
            return "unsigned"
        digest = hashlib.sha256(self.key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(digest, frame[-6:]):
            return "bad_signature"
        link_id = frame[-13]
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[5], frame[6], link_id)
        last = self.streams.get(stream)
        if last is not None:
            if ts <= last:
                return "replay"
        elif ts + NEW_STREAM_WINDOW < self.timestamp:
            return "stale_stream"
        self.streams[stream] = ts
        if ts > self.timestamp:
            self.timestamp = ts
        return None

    def check(self, msg: mavlink.MAVLink_message) -> bool:
        """Accept or refuse one decoded message (counted either way); marks an accepted one
        ``msg._signed`` when its signature was good (SETUP_SIGNING handling asks)."""
        if self.key is None:
            return True
        sysid = msg.get_srcSystem()
        why = self.verify(bytes(msg.get_msgbuf()))
        if why is None:
            msg._signed = True
            self.accepted[sysid] += 1
            return True
        msg._signed = False
        if msg.get_msgId() in self.allow_unsigned:
            self.unsigned_allowed[sysid] += 1
            return True
        self.rejected.setdefault(sysid, Counter())[why] += 1
        self.last_reason = why
        return False

    def rejected_by(self, sysid: int) -> dict[str, int]:
        """Refused frames of one system by reason (zeros left out)."""
        return {r: n for r, n in self.rejected.get(sysid, Counter()).items() if n}

    def rejected_total(self) -> dict[str, int]:
        """Refused frames of every system by reason (all reasons present)."""
        out = dict.fromkeys(REASONS, 0)
        for c in self.rejected.values():
            for r, n in c.items():
                out[r] += n
        return out

    def failing(self, sysids: list[int]) -> dict[int, dict[str, int]]:
        """Of ``sysids``: the systems heard only through refused frames (not one frame with
        a good signature), with their refusals by reason."""
        return {s: self.rejected_by(s) for s in sysids
                if self.rejected.get(s) and not self.accepted.get(s)}


# --- SETUP_SIGNING, PX4's rules --------------------------------------------------------

def setup_signing_verdict(msg: mavlink.MAVLink_message, *, has_key: bool, armed: bool,
                          sysid: int, compid: int) -> tuple[str, bytes | None] | None:
    """What PX4 does with a SETUP_SIGNING message (docs.px4.io "MAVLink Message Signing"):
    None if it is ignored (addressed to another system or component), else
    ``("set" | "clear" | "refused: ...", key or None)``.

    - accepted on any link, applied only if broadcast or addressed to this autopilot;
    - refused while armed (enable, change and disable alike);
    - no key yet: the first valid key enables signing (the message need not be signed);
    - a key already set: changing or clearing (all-zero key and timestamp) needs the
      message signed with the current key; an unsigned blank key is refused.
    """
    if msg.target_system not in (0, sysid) or msg.target_component not in (0, compid):
        return None
    key = bytes(msg.secret_key)
    blank = not any(key) and msg.initial_timestamp == 0
    if armed:
        return "refused: armed", None
    if has_key and not getattr(msg, "_signed", False):
        return "refused: not signed with the current key", None
    if blank:
        return ("clear", None) if has_key else ("refused: no key to clear", None)
    if len(key) != KEY_BYTES or not any(key):
        return "refused: invalid key", None
    return "set", key
