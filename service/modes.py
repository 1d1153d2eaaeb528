"""The mode machine: one explicit table of transitions, each with its reason. Pure.

    STANDBY   disarmed, zero output (start state)
    ACTIVE    tracking the reference (goal through the reference model, or external samples)
    HOLD      station-keeping at the pose held when entered
    FAILSAFE  a fault (nav lost or too slow, loop overruns, the vehicle disarmed, in another
              mode or driven by another pilot, a runaway): the configured safe output
    STOPPING  shutting down: zero output, terminal
"""

from __future__ import annotations

from dataclasses import dataclass

STANDBY, ACTIVE, HOLD, FAILSAFE, STOPPING = "STANDBY", "ACTIVE", "HOLD", "FAILSAFE", "STOPPING"
ARMED = (ACTIVE, HOLD)

# (mode, event) -> (next mode, reason). Events not listed for a mode are refused/ignored.
TRANSITIONS: dict[tuple[str, str], tuple[str, str]] = {
    (STANDBY, "arm"): (HOLD, "armed: holding position"),
    (STANDBY, "stop"): (STOPPING, "shutting down"),
    (HOLD, "setpoint"): (ACTIVE, "new setpoint"),
    (HOLD, "guidance_recovered"): (ACTIVE, "guidance fresh again"),
    (HOLD, "disarm"): (STANDBY, "disarmed"),
    (HOLD, "nav_lost"): (FAILSAFE, "navigation stale"),
    (HOLD, "nav_slow"): (FAILSAFE, "navigation rate below the certified minimum"),
    (HOLD, "overruns"): (FAILSAFE, "run of deadline overruns"),
    (HOLD, "stop"): (STOPPING, "shutting down"),
    (ACTIVE, "hold"): (HOLD, "hold requested"),
    (ACTIVE, "guidance_lost"): (HOLD, "guidance stale"),
    (ACTIVE, "disarm"): (STANDBY, "disarmed"),
    (ACTIVE, "nav_lost"): (FAILSAFE, "navigation stale"),
    (ACTIVE, "nav_slow"): (FAILSAFE, "navigation rate below the certified minimum"),
    (ACTIVE, "overruns"): (FAILSAFE, "run of deadline overruns"),
    (ACTIVE, "stop"): (STOPPING, "shutting down"),
    (HOLD, "hold"): (HOLD, "hold requested"),
    (ACTIVE, "operator_lost"): (HOLD, "operator lost: holding position"),
    (ACTIVE, "operator_surface"): (ACTIVE, "operator lost: surfacing"),
    (HOLD, "operator_surface"): (ACTIVE, "operator lost: surfacing"),
    (ACTIVE, "fault"): (FAILSAFE, "non-finite command"),
    (HOLD, "fault"): (FAILSAFE, "non-finite command"),
    (FAILSAFE, "recovered"): (HOLD, "navigation fresh again: holding position"),
    (FAILSAFE, "rearm"): (HOLD, "vehicle re-armed: holding position"),
    (ACTIVE, "vehicle"): (FAILSAFE, "the vehicle is not phtrack's to command"),
    (HOLD, "vehicle"): (FAILSAFE, "the vehicle is not phtrack's to command"),
    (FAILSAFE, "disarm"): (STANDBY, "disarmed"),
    (ACTIVE, "runaway"): (FAILSAFE, "runaway"),
    (HOLD, "runaway"): (FAILSAFE, "runaway"),
    (FAILSAFE, "reset"): (HOLD, "armed again after a runaway: holding position"),
    (FAILSAFE, "stop"): (STOPPING, "shutting down"),
}


@dataclass(frozen=True)
class Transition:
    old: str
    new: str
    event: str
    reason: str
    t: float  # monotonic time of the tick that made it


def next_mode(mode: str, event: str) -> tuple[str, str] | None:
    """(next mode, reason), or None when the event does not apply in this mode."""
    return TRANSITIONS.get((mode, event))
