"""Settings of the event-triggered deadlock detector and resolver (paper III-C)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DeadlockConfig:
    """Event-triggered deadlock detector and resolver (paper III-C; docs/deadlock.md).

    A robot is *stalled* at a step when it is slower than ``speed_threshold``, its safety
    filter materially changes its nominal input (cuts the acceleration by more than
    ``accel_cut_threshold`` or changes the turn rate by more than ``turn_change_threshold``,
    both against the nominal input clipped to the input box), and it is farther than
    ``distance_threshold`` from its slot (follower) or goal (leader). The detector fires
    once a stall has lasted ``stall_window``. While it is active, a controller with
    ``enabled`` rotates the position part of ``x_hat - x`` clockwise (to the robot's right)
    by ``turn_angle``, or counter-clockwise for a follower stalled by obstacles alone whose
    sources lie to its left (``follow_sources``), or not at all for a robot whose only
    close robots are lower-priority teammates that yield to it (``teammate_priority``).
    It releases after at least
    ``min_active_time`` once the robot has moved at ``release_speed`` or more for
    ``release_window`` (or is near its target), and in any case after ``max_active_time``.
    """

    enabled: bool = True
    """Whether a controller applies the perturbation; the detector runs either way, and
    ``False`` is the ablation without the resolver."""
    speed_threshold: float = 0.08
    """A robot slower than this may be stalled (about a quarter of the leader's cruise
    speed) [m/s]."""
    stall_window: float = 0.5
    """How long the stall condition must hold before the detector fires [s]."""
    accel_cut_threshold: float = 0.1
    """The filter materially changes the nominal input when it cuts the commanded
    acceleration by more than this (or changes the turn rate by more than
    ``turn_change_threshold``) [m/s^2]."""
    turn_change_threshold: float = 0.5
    """The filter materially changes the nominal input when it changes the commanded turn
    rate by more than this (or cuts the acceleration by more than
    ``accel_cut_threshold``) [rad/s]."""
    distance_threshold: float = 0.3
    """A robot farther than this from its slot (follower) or goal (leader) still has a high
    CLF cost [m]."""
    turn_angle: float = 2.0943951023931953
    """Clockwise rotation of the position part of ``x_hat - x``, the same for every robot
    ("keep right"), in (0, pi); 2 pi/3 sends a stalled robot to its right and a little
    back [rad]."""
    rotate_heading: bool = True
    """Also turn the nominal heading clockwise by ``turn_angle``, so the perturbed nominal
    is the nominal rotated rigidly about the robot."""
    min_active_time: float = 2.0
    """The resolver stays active at least this long once it fires [s]."""
    release_speed: float = 0.12
    """The conflict has cleared once the robot has moved at least this fast for
    ``release_window``; above ``speed_threshold`` (hysteresis) [m/s]."""
    release_window: float = 0.5
    """How long the robot must keep ``release_speed`` without a break to clear [s]."""
    max_active_time: float = 8.0
    """The resolver releases after this long even if the conflict persists; a new stall
    window must then pass before it fires again [s]."""
    follow_sources: bool = True
    """A follower stalled by obstacles alone (no other robot within ``crowd_radius``)
    turns towards the side of the robots it follows instead of to its right: their path
    is free, e.g. through a doorway it was pushed away from. ``False``: every robot always
    keeps right."""
    teammate_priority: bool = True
    """In a robot-robot conflict, a robot whose only nearby robots are teammates it hears
    with a higher index holds its nominal while they keep right and yield to it (one of two
    followers wedged in a doorway goes first). ``False``: everyone in a conflict keeps
    right."""
    crowd_radius: float = 0.6
    """A robot with another robot's centre closer than this is in a robot-robot conflict
    and keeps right whatever ``follow_sources`` says (about two robot diameters plus both
    safety distances and margins, 0.54 m for the default robot) [m]."""
    escape_failures: bool = True
    """A robot that stalls where a failure is known to it (it perceives a failed robot, or
    one of its sources failed and is relayed) turns along the shortest free path through
    what it perceives (:mod:`formula_mpc.escape`) instead of by ``turn_angle``: a failed
    robot does not yield, so the traffic rule can keep it turning into a blocked side. A
    FORMULA robot that has known of a failure also parks on a target at rest
    (``park_radius``).
    ``False``: neither, the fixed rotation always. Worlds without failures never use
    them."""
    escape_cell: float = 0.05
    """Grid spacing of the escape's free-space search [m]."""
    escape_lookahead: float = 0.5
    """The escape heading points at the path's point this far along it [m]."""
    escape_reach: float = 1.5
    """Radius of the escape's search around the robot, at most 200 ``escape_cell`` and best
    not beyond the sensing radius (nothing is perceived there) [m]."""
    escape_margin: float = 0.05
    """Gap the escape's path keeps beyond the safety distance, for the filter's margin
    and the grid's spacing [m]."""
    escape_release_angle: float = 0.35
    """An escape is planned again at every step and ends (after ``min_active_time``) once
    its heading is within this of the bearing to the target: the way on is straight
    [rad]."""
    escape_max_time: float = 20.0
    """An escape that has not found the straight way on ends after this long [s]."""
    park_radius: float = 1.0
    """A FORMULA robot that has known of a failure, slower than ``speed_threshold``, whose
    target (a leader's goal, a follower's slot) is at rest nearer than this but not within
    half the goal tolerance, parks on it: it turns to face it and drives onto it
    (:func:`formula_mpc.escape.approach`). A unicycle cannot slide sideways, and the
    MPC-CLF's best plan over its horizon beside a target at rest is to stay put [m]."""
    park_speed: float = 0.1
    """The speed a parking robot drives at, at most [m/s]."""
    escape_align_angle: float = 0.2
    """A robot escaping turns in place (braking) until it faces within this of the
    escape heading, then drives on its nominal input [rad]."""

    def __post_init__(self) -> None:
        positive = (
            "crowd_radius",
            "escape_cell",
            "escape_lookahead",
            "escape_reach",
            "escape_release_angle",
            "escape_max_time",
            "escape_align_angle",
            "park_speed",
            "park_radius",
            "speed_threshold",
            "stall_window",
            "accel_cut_threshold",
            "turn_change_threshold",
            "distance_threshold",
            "release_window",
            "max_active_time",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.escape_reach / self.escape_cell > 200:
            raise ValueError(
                f"escape_reach / escape_cell must be at most 200 cells, got "
                f"{self.escape_reach} / {self.escape_cell}"
            )
        if not 0 < self.turn_angle < 3.141592653589793:
            raise ValueError(f"turn_angle must lie in (0, pi), got {self.turn_angle}")
        if not self.release_speed >= self.speed_threshold:
            raise ValueError("release_speed must be at least speed_threshold (hysteresis)")
        if not self.escape_margin >= 0:
            raise ValueError(f"escape_margin must be >= 0, got {self.escape_margin}")
        if not 0 <= self.min_active_time <= self.max_active_time:
            raise ValueError("0 <= min_active_time <= max_active_time is required")
