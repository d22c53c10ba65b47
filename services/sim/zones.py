"""Traffic whose character changes along the road: a slow zone (a jam, roadworks) on a highway.

A :class:`~services.sim.scenarios.SlowZone` is a stretch ahead of the ego's start where the traffic
drives at the zone's speed. :func:`populate` fills it with a queue on every lane when the episode
starts, in place of highway-env's cars there (from its own RNG, seeded by the episode's seed: highway-env's own draws stay as they were);
:func:`pace` sets each car's IDM target speed every step, the zone's inside it and the car's own
outside, so the queue crawls through the zone and speeds off at its end. The ego's context
(:func:`context`) is ``dense`` inside the zone, ``free`` elsewhere.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

#: The speed a car of the queue takes once it leaves the zone, drawn per car (m/s).
FREE_SPEED_MPS = (23.0, 28.0)
#: highway-env's own cars this far before the zone, or in it, are taken off the road when the queue
#: is placed (m): at their speed they would run into it.
CLEAR_BEFORE_M = 60.0


@dataclasses.dataclass
class ActiveZone:
    """A zone in one episode: where it lies on the road (x, m) and each car's speed outside it."""

    start_x: float
    end_x: float
    speed_mps: float
    free_speeds: dict[int, float]  # id(vehicle) -> its own target speed

    def contains(self, x: float) -> bool:
        return self.start_x <= x <= self.end_x


def populate(env, zone, seed: int) -> ActiveZone:
    """Put the zone's queue on the road of ``env`` (after its reset) and return the active zone."""
    rng = np.random.default_rng([seed, 0x5A0E])
    road, ego = env.road, env.vehicle
    x0 = float(ego.position[0])
    active = ActiveZone(x0 + zone.start_m, x0 + zone.end_m, zone.speed_mps,
                        {id(v): float(getattr(v, "target_speed", v.speed)) for v in road.vehicles})
    # highway-env's own cars in the zone or just before it would run into the queue at their
    # speed: they leave the road, the queue takes their place
    road.vehicles[:] = [v for v in road.vehicles
                        if v is ego or not active.start_x - CLEAR_BEFORE_M <= v.position[0] <= active.end_x]
    for lane in road.network.graph["0"]["1"]:
        s = active.start_x + rng.uniform(0.0, zone.spacing_m)
        while s < active.end_x:
            car = IDMVehicle(road, lane.position(s, 0.0), heading=lane.heading_at(s), speed=zone.speed_mps,
                             target_speed=zone.speed_mps)
            road.vehicles.append(car)
            active.free_speeds[id(car)] = float(rng.uniform(*FREE_SPEED_MPS))
            s += zone.spacing_m * rng.uniform(0.8, 1.2)
    return active


def pace(road, ego, zone: ActiveZone) -> None:
    """Each car's target speed for the next step: the zone's inside it, its own outside."""
    for v in road.vehicles:
        if v is ego or not hasattr(v, "target_speed"):
            continue
        v.target_speed = zone.speed_mps if zone.contains(float(v.position[0])) \
            else zone.free_speeds.get(id(v), v.target_speed)


def context(zone: ActiveZone | None, ego) -> str:
    """The part of the road the ego is in: ``dense`` inside the zone, ``free`` elsewhere; "" on a
    road without parts."""
    if zone is None:
        return ""
    return "dense" if zone.contains(float(ego.position[0])) else "free"
