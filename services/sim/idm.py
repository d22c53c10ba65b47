"""highway-env's IDM cars acting and moving on Python floats, step for step as its own code.

Each ``IDMVehicle`` (that class exactly) acts as ``IDMVehicle.act`` says, in its order, with its
own road following and MOBIL decisions (:func:`idm_act`); the lane-keeping steering
(``ControlledVehicle.steering_control``), the IDM acceleration and gap (MOBIL asks the same,
:func:`acceleration_method`) and the bicycle step (``Vehicle.step``, :func:`vehicle_step`) do their
``np.clip``, ``np.arcsin``, ``np.power`` ... on Python floats (:mod:`services.sim.floats`). Any
other vehicle class, or a machine whose math differs from numpy's, runs highway-env's own code
(:func:`act_one`, :func:`step_one`).
"""

from __future__ import annotations

import math
import types

import numpy as np
from highway_env.utils import not_zero
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from services.sim.floats import PI, SCALAR_MATH, clip, power, wrap_to_pi


def _plain_motion(entity) -> bool:
    """Whether ``entity``'s direction and velocity are highway-env's ``RoadObject`` ones
    (``[cos, sin]`` of its heading, times its speed)."""
    kind = type(entity)
    return kind.direction is RoadObject.direction and kind.velocity in (RoadObject.velocity, Vehicle.velocity)


def _steering_control(vehicle: IDMVehicle, target_lane_index) -> float:
    """``ControlledVehicle.steering_control`` on Python floats."""
    target_lane = vehicle.road.network.get_lane(target_lane_index)
    lane_coords = target_lane.local_coordinates(vehicle.position)
    lane_next_coords = lane_coords[0] + vehicle.speed * vehicle.TAU_PURSUIT
    lane_future_heading = target_lane.heading_at(lane_next_coords)
    lateral_speed_command = -vehicle.KP_LATERAL * lane_coords[1]
    heading_command = math.asin(clip(lateral_speed_command / not_zero(vehicle.speed), -1, 1))
    heading_ref = lane_future_heading + clip(heading_command, -PI / 4, PI / 4)
    heading_rate_command = vehicle.KP_HEADING * wrap_to_pi(float(heading_ref - vehicle.heading))
    slip_angle = math.asin(clip(vehicle.LENGTH / 2 / not_zero(vehicle.speed) * heading_rate_command, -1, 1))
    steering_angle = math.atan(2 * math.tan(slip_angle))
    return float(clip(steering_angle, -vehicle.MAX_STEERING_ANGLE, vehicle.MAX_STEERING_ANGLE))


def _desired_gap(vehicle: IDMVehicle, ego, front) -> float:
    """``IDMVehicle.desired_gap(ego, front)`` (projected) on Python floats."""
    if not (_plain_motion(ego) and _plain_motion(front)):
        return vehicle.desired_gap(ego, front)
    ab = -vehicle.COMFORT_ACC_MAX * vehicle.COMFORT_ACC_MIN
    ego_cos, ego_sin = math.cos(ego.heading), math.sin(ego.heading)
    front_speed = front.speed
    dvx = ego.speed * ego_cos - front_speed * math.cos(front.heading)
    dvy = ego.speed * ego_sin - front_speed * math.sin(front.heading)
    dv = dvx * ego_cos + dvy * ego_sin  # np.dot of 2-vectors, the elementwise sum here (_VECTOR_PROJECTION)
    return vehicle.DISTANCE_WANTED + ego.speed * vehicle.TIME_WANTED + ego.speed * dv / (2 * math.sqrt(ab))


def _acceleration(vehicle: IDMVehicle, ego, front) -> float:
    """``IDMVehicle.acceleration(ego_vehicle=ego, front_vehicle=front)`` on Python floats."""
    if not ego or not isinstance(ego, Vehicle):
        return 0
    ego_target_speed = getattr(ego, "target_speed", 0)
    if ego.lane and ego.lane.speed_limit is not None:
        ego_target_speed = clip(ego_target_speed, 0, ego.lane.speed_limit)
    acceleration = vehicle.COMFORT_ACC_MAX * (
        1 - power(max(ego.speed, 0) / abs(not_zero(ego_target_speed)), vehicle.DELTA))
    if front:
        d = ego.lane_distance_to(front)
        gap_ratio = _desired_gap(vehicle, ego, front) / not_zero(d)
        acceleration -= vehicle.COMFORT_ACC_MAX * (gap_ratio * gap_ratio)  # np.power(x, 2) is x * x
    return acceleration


def acceleration_method(self: IDMVehicle, ego_vehicle=None, front_vehicle=None, rear_vehicle=None) -> float:
    """``IDMVehicle.acceleration`` as an IDM car's own method (MOBIL asks it): :func:`_acceleration`."""
    return _acceleration(self, ego_vehicle, front_vehicle)


def idm_act(vehicle: IDMVehicle) -> None:
    """``IDMVehicle.act``: highway-env's steps in its order (its own road following and MOBIL
    lane-change policy), the steering and the IDM acceleration on Python floats."""
    if vehicle.crashed:
        return
    vehicle.follow_road()
    if vehicle.enable_lane_change:
        vehicle.change_lane_policy()
    steering = clip(_steering_control(vehicle, vehicle.target_lane_index),
                     -vehicle.MAX_STEERING_ANGLE, vehicle.MAX_STEERING_ANGLE)
    front, _rear = vehicle.road.neighbour_vehicles(vehicle, vehicle.lane_index)
    acceleration = _acceleration(vehicle, vehicle, front)
    if vehicle.lane_index != vehicle.target_lane_index:
        front, _rear = vehicle.road.neighbour_vehicles(vehicle, vehicle.target_lane_index)
        acceleration = min(acceleration, _acceleration(vehicle, vehicle, front))
    Vehicle.act(vehicle, {"steering": steering,
                          "acceleration": clip(acceleration, -vehicle.ACC_MAX, vehicle.ACC_MAX)})


def act_one(vehicle) -> None:
    """One vehicle's ``act``: highway-env's IDM car (exactly that class) through :func:`idm_act`
    where this machine's math is numpy's, every other kind its own."""
    if SCALAR_MATH and type(vehicle) is IDMVehicle:
        if "acceleration" not in vars(vehicle):  # for MOBIL (a car placed after install too)
            vehicle.acceleration = types.MethodType(acceleration_method, vehicle)
        idm_act(vehicle)
    else:
        vehicle.act()


def vehicle_step(vehicle: Vehicle, dt: float) -> None:
    """``Vehicle.step`` (and ``IDMVehicle.step``'s timer first): highway-env's bicycle model in its
    order, the angles on Python floats, the position moved in place."""
    if type(vehicle) is IDMVehicle:
        vehicle.timer += dt
    vehicle.clip_actions()
    beta = math.atan(1 / 2 * math.tan(vehicle.action["steering"]))
    angle = vehicle.heading + beta
    position = vehicle.position
    position[0] += vehicle.speed * math.cos(angle) * dt
    position[1] += vehicle.speed * math.sin(angle) * dt
    if vehicle.impact is not None:
        vehicle.position += vehicle.impact
        vehicle.crashed = True
        vehicle.impact = None
    # np.sin makes highway-env's heading a numpy float after the first step: the same type here
    vehicle.heading += np.float64(vehicle.speed * math.sin(beta) / (vehicle.LENGTH / 2) * dt)
    vehicle.speed += vehicle.action["acceleration"] * dt
    vehicle.on_state_update()


def step_one(vehicle, dt: float) -> None:
    """One vehicle's ``step``: highway-env's plain and IDM vehicles (exactly those classes) through
    :func:`vehicle_step` where this machine's math is numpy's, every other kind its own."""
    if SCALAR_MATH and type(vehicle) in (IDMVehicle, Vehicle):
        vehicle_step(vehicle, dt)
    else:
        vehicle.step(dt)
