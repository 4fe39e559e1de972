"""A phase that fails on many vehicles says so once per reason, the vehicles as ranges."""

from __future__ import annotations

from types import SimpleNamespace

from commander.dialect.codec import mavlink
from commander.link.errors import CommandError, CommandTemporarilyRejected
from commander.link.ids import vehicle_id
from commander.swarm.phases import refusal, refusals

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM


def link(vid: int, said: list[str] | None = None):
    """What ``refusal`` reads of a link: its id and PX4's warnings since a time."""
    return SimpleNamespace(sysid=vid, telemetry=SimpleNamespace(
        messages_since=lambda t0, severity: list(said or [])))


def test_a_thousand_alike_refusals_make_one_reason_and_the_odd_ones_keep_theirs():
    vids = [vehicle_id(k, 1 + j) for k in range(4) for j in range(250)]
    pairs = [(link(v), CommandError(v, ARM, "not acknowledged after 5 tries")) for v in vids]
    odd = vids[7]
    pairs[7] = (link(odd, ["Arming denied: low battery"]),
                CommandTemporarilyRejected(odd, ARM, "refused: TEMPORARILY_REJECTED"))
    text = refusals(pairs, 0.0)
    assert text == (
        "vehicle(s) [1..7, 9..250, 1:1..1:250, 2:1..2:250, 3:1..3:250]: "
        "COMPONENT_ARM_DISARM not acknowledged after 5 tries; "
        'vehicle 8: COMPONENT_ARM_DISARM refused: TEMPORARILY_REJECTED '
        '(PX4: "Arming denied: low battery")')
    assert len(text) < 300


def test_one_vehicle_reads_as_before_and_the_suffix_goes_on_every_reason():
    lk, err = link(2), CommandError(2, ARM, "refused: DENIED")
    assert refusals([(lk, err)], 0.0) == refusal(lk, err, 0.0) == \
        "vehicle 2: COMPONENT_ARM_DISARM refused: DENIED"
    pairs = [(link(v), CommandTemporarilyRejected(v, ARM, "refused: TEMPORARILY_REJECTED"))
             for v in (1, 2, 3)]
    assert refusals(pairs, 0.0, " for 30 s") == (
        "vehicle(s) [1..3]: COMPONENT_ARM_DISARM refused: TEMPORARILY_REJECTED for 30 s")
    # Different PX4 texts are different reasons.
    pairs = [(link(1, ["Arming denied: A"]), CommandError(1, ARM, "refused: DENIED")),
             (link(2, ["Arming denied: B"]), CommandError(2, ARM, "refused: DENIED"))]
    assert refusals(pairs, 0.0).count("vehicle ") == 2
