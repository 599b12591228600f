"""The World's fault hooks: observations through noisy sensors and the message bus, faulty
actuation and failed robots (:mod:`formula_mpc.faults`, :mod:`formula_mpc.bus`).

A :class:`~formula_mpc.world.World` whose scenario has a ``faults:`` section hands these
three moments to a :class:`FaultInjector`: building the observations (:meth:`observe`),
turning the team's inputs into the applied ones (:meth:`actuate`) and the broadcast of the
plans after a step (:meth:`publish_plans`). A scenario without the section never builds
one, so its runs are exactly those of a world without faults.

Before the run every robot knows the team's start states (they are part of the scenario):
each receiver's mailbox holds them as if sent at step 0, so a delayed link starts from
them instead of from nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from formula_mpc.bus import MessageBus
from formula_mpc.controllers.base import Observation
from formula_mpc.faults import (
    SensorModel,
    failure_inputs,
    failure_steps,
    fault_seed,
    nominal_states_with_failures,
    relay_sources,
)
from formula_mpc.formation import nominal_state

if TYPE_CHECKING:
    from formula_mpc.formation import Formation
    from formula_mpc.world import World

Array = NDArray[np.float64]


class FaultInjector:
    """One run's faults, bound to its world at :meth:`World.reset` (module docstring).

    Args:
        world: The world, just reset (states, specs and formation set).
        seed: The run's seed (:func:`formula_mpc.faults.fault_seed` uses it unless the
            section has its own).
    """

    def __init__(self, world: World, seed: int | None) -> None:
        faults = world.scenario.faults
        assert faults is not None
        self.faults = faults
        self.seed = fault_seed(faults, seed)
        n, dt = world.n_robots, world.sim.dt
        self.sensor = SensorModel(faults, self.seed)
        self.bus = MessageBus(n, faults.comms, dt, self.seed)
        self.bus.state_box[:] = world._states[0][None, :, :]
        self.bus.state_sent[:] = 0
        self.failed_from = failure_steps(faults, world.scenario.names(), dt)
        self.modes = ["stop"] * n
        index = {name: i for i, name in enumerate(world.scenario.names())}
        for f in faults.failures:
            self.modes[index[f.robot]] = f.mode
        self._observed_at = -1
        self._observations: list[Observation] = []

    def failed(self, step: int) -> set[int]:
        """Indices of the robots failed at ``step``."""
        return {int(j) for j in np.flatnonzero(self.failed_from <= step)}

    def fail(self, robot: int, step: int, mode: str = "stop") -> None:
        """Robot ``robot`` fails from ``step`` on (unless it already failed earlier), as a
        scenario's ``failures`` entry makes it (``mode``: ``stop`` or ``drift``)."""
        if mode not in ("stop", "drift"):
            raise ValueError(f"failure mode must be 'stop' or 'drift', got {mode!r}")
        if step < self.failed_from[robot]:
            self.failed_from[robot] = step
            self.modes[robot] = mode
            self._observed_at = -1  # the step's observations are built again

    def _failure_inputs(self, world: World, robots: list[int], x: Array) -> Array:
        lower, upper = world.dynamics.input_bounds(x[robots], world.sim.dt)
        return failure_inputs(
            x[robots], [self.modes[j] for j in robots], lower, upper, world.sim.dt
        )

    # -- the three hooks -------------------------------------------------------------

    def observe(self, world: World) -> list[Observation]:
        """Every robot's observation at the world's current step, drawn once per step."""
        k = world._k
        if self._observed_at == k:
            return self._observations
        x = world._states[k]
        failed = self.failed(k)
        own = self.sensor.own_estimates(x)
        bus = self.bus
        for j in range(world.n_robots):
            if j not in failed:
                bus.publish("state", k, j, own[j])
        bus.deliver(k)
        failed_list = sorted(failed)
        accel = np.zeros((world.n_robots, 2))
        if failed_list:
            u = self._failure_inputs(world, failed_list, x)
            theta = x[failed_list, 2]
            accel[failed_list] = u[:, :1] * np.stack([np.cos(theta), np.sin(theta)], axis=1)
        leader = world._leader
        observations = []
        for i, spec in enumerate(world.specs):
            states, plans, ages = self._messages(world, i, list(spec.sources), failed, k)
            seen = world.neighbours(i)
            down = self.failed_from[seen] <= k
            frame_heading, frame_plan = None, None
            if leader is not None and i != leader:
                estimate = bus.state_estimate(i, leader, k)
                frame_heading = float(x[leader, 2] if estimate is None else estimate[2])
                plan = bus.plan_estimate(i, leader, k)
                frame_plan = None if plan is None else plan[:, 2].copy()
            observations.append(
                Observation(
                    t=k * world.sim.dt,
                    state=own[i].copy(),
                    source_states=states,
                    source_plans=plans,
                    obstacles=self.sensor.perceived_obstacles(world._nearby[i]),
                    obstacle_velocities=world._nearby_velocity[i],
                    others=self.sensor.perceived_states(x[seen]),
                    others_radius=np.full(len(seen), world.radius),
                    frame_heading=frame_heading,
                    frame_plan=frame_plan,
                    walls=world._walls_near(i),
                    others_share=np.where(down, 1.0, 0.5) if down.any() else None,
                    others_acceleration=accel[seen] if down.any() else None,
                    source_ages=ages,
                    others_failed=down if down.any() else None,
                    sources_failed=failed_flags(spec.sources, failed),
                )
            )
        self._observed_at, self._observations = k, observations
        return observations

    def _messages(
        self, world: World, i: int, sources: list[int], failed: set[int], k: int
    ) -> tuple[Array, Array | None, Array]:
        """Receiver ``i``'s sources' states, plans and ages (:func:`source_messages`)."""
        leader = world.formation.leader if world.formation is not None else 0
        return source_messages(
            self.bus,
            world.formation,
            i,
            sources,
            failed,
            k,
            world._states[0],
            float(world._states[k][leader, 2]),
        )

    def actuate(self, world: World, k: int, inputs: Array) -> Array:
        """The inputs the robots apply at step ``k`` (before saturation), shape ``(N, 2)``."""
        u = self.sensor.actuate(inputs)
        failed = sorted(self.failed(k))
        if failed:
            u = u.copy()
            u[failed] = self._failure_inputs(world, failed, world._states[k])
        return u

    def publish_plans(self, k: int, plans: list[Array | None]) -> None:
        """Broadcast the plans made at step ``k`` by the robots that have not failed."""
        failed = self.failed(k)
        for j, plan in enumerate(plans):
            if plan is not None and j not in failed:
                self.bus.publish("plan", k, j, np.asarray(plan, dtype=float))

    def settled(self, world: World, k: int) -> bool:
        """Every robot that has not failed has arrived (:func:`formula_mpc.world.settled`,
        followers of a failed robot at their relayed nominal positions)."""
        x = world._states[k]
        failed = self.failed(k)
        tol = world.sim.goal_tolerance
        for i, goal in enumerate(world.scenario.goals()):
            if goal is not None and (i in failed or np.linalg.norm(x[i, :2] - goal) > tol):
                return False
        formation = world.formation
        if formation is None:
            return True
        nominal = nominal_states_with_failures(
            formation, x[None], np.where(self.failed_from <= k, 0, self.failed_from)
        )[0]
        for i in formation.followers:
            if i not in failed and np.linalg.norm(x[i, :2] - nominal[i, :2]) > tol:
                return False
        return True


def failed_flags(indices: Sequence[int], failed: set[int]) -> NDArray[np.bool_] | None:
    """Which of ``indices`` have failed, shape ``(len(indices),)``; ``None`` if none has
    (``Observation.others_failed``, ``Observation.sources_failed``)."""
    if not failed:
        return None
    flags = np.array([int(j) in failed for j in indices], dtype=bool)
    return flags if flags.any() else None


def source_messages(
    bus: MessageBus,
    formation: Formation | None,
    i: int,
    sources: list[int],
    failed: set[int],
    k: int,
    start_states: Array,
    leader_heading: float,
) -> tuple[Array, Array | None, Array]:
    """What receiver ``i``'s mailbox gives for its sources at step ``k``: their states
    ``(k, 4)``, plans ``(k, H + 1, 4)`` or ``None``, and message ages ``(k,)`` [steps]; a
    failed source relayed (:func:`formula_mpc.faults.relay_sources`).

    Args:
        bus: The mailboxes (receiver ``i``'s row is read).
        formation: The scenario's formation (``None``: no relaying).
        i: The receiver.
        sources: Its sources' indices.
        failed: Indices of the robots failed at ``k``.
        k: The step now.
        start_states: The team's start states, shape ``(N, 4)`` (where nothing was heard).
        leader_heading: The leader's heading where nothing was heard from it [rad].
    """
    states = np.zeros((len(sources), 4))
    ages = np.zeros(len(sources))
    plans: list[Array | None] = []
    for m, j in enumerate(sources):
        if j not in failed or formation is None:
            estimate = bus.state_estimate(i, j, k)
            states[m] = start_states[j] if estimate is None else estimate
            ages[m] = bus.state_age(i, j, k)
            plans.append(bus.plan_estimate(i, j, k))
            continue
        relay = relay_sources(formation, i, j, failed)
        if not relay:  # nobody left to follow: the failed robot's last known state
            states[m] = bus.state_box[i, j]
            ages[m] = bus.state_age(i, j, k)
            plans.append(None)
            continue
        heard = np.array([bus.state_estimate(i, r, k) for r in relay])
        leader = formation.leader
        estimate = bus.state_estimate(i, leader, k)
        heading = float(leader_heading if estimate is None else estimate[2])
        slots = formation.slots
        states[m] = nominal_state(slots[j], slots[relay], heard, heading)
        ages[m] = max(bus.state_age(i, r, k) for r in relay)
        relay_plans = [bus.plan_estimate(i, r, k) for r in relay]
        leader_plan = bus.plan_estimate(i, leader, k)
        if any(p is None for p in relay_plans) or leader_plan is None:
            plans.append(None)
        else:
            stacked = np.stack(relay_plans, axis=1)  # (H + 1, r, 4)
            plans.append(nominal_state(slots[j], slots[relay], stacked, leader_plan[:, 2]))
    usable = bool(plans) and all(p is not None for p in plans)
    usable = usable and len({np.shape(p) for p in plans}) == 1
    return states, (np.stack(plans) if usable else None), ages  # type: ignore[arg-type]


__all__ = ["FaultInjector", "failed_flags", "source_messages"]
