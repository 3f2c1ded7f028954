"""Physically plausible object placement with pybullet (DIRECT mode, no GUI).

Objects are convex hulls of their meshes, dropped from above onto a table
(the plane z = 0) and optional static boxes (a bin's walls), and simulated
until they rest. pybullet works in metres; inputs and outputs here are in mm.
Given the same inputs the simulation is the same, step for step.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["DropBody", "StaticBox", "hull_points", "drop_heights", "settle"]

_M = 1e-3  # metres per mm


@dataclass(frozen=True)
class DropBody:
    """A body to drop: its collision points and its starting pose.

    Attributes:
        points: (K, 3) mm, points in object coordinates whose convex hull collides.
        start: (4, 4) world-from-object transform (mm) it starts at.
        density: kg / m^3.
    """

    points: np.ndarray
    start: np.ndarray
    density: float = 400.0


@dataclass(frozen=True)
class StaticBox:
    """A fixed box: centre (3,) and half extents (3,) in mm, turned by ``yaw_deg`` about the world z axis."""

    centre: tuple[float, float, float]
    half_extents: tuple[float, float, float]
    yaw_deg: float = 0.0


def hull_points(vertices: np.ndarray, max_points: int = 96) -> np.ndarray:
    """At most ``max_points`` convex-hull vertices of ``vertices`` (mm), by farthest-point sampling.

    Fewer hull points keep collision queries fast; the sampled hull lies inside
    the true one by about a millimetre for the shapes here.
    """
    from scipy.spatial import ConvexHull, QhullError

    v = np.asarray(vertices, np.float64)
    try:
        v = v[np.sort(ConvexHull(v).vertices)]
    except (QhullError, ValueError):
        pass
    if len(v) <= max_points:
        return v
    chosen = [int(np.argmax(np.linalg.norm(v - v.mean(0), axis=1)))]
    dist = np.linalg.norm(v - v[chosen[0]], axis=1)
    for _ in range(max_points - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(v - v[nxt], axis=1))
    return v[np.sort(chosen)]


def drop_heights(xy: np.ndarray, radii: np.ndarray, floor: float = 0.0, gap: float = 10.0) -> np.ndarray:
    """(N,) start heights (mm) of bounding spheres at ``xy`` (N, 2) so that none overlap.

    Bodies are stacked in order: each starts just above every earlier sphere
    whose footprint it overlaps, and at least ``gap`` above ``floor``.
    """
    xy = np.asarray(xy, np.float64)
    r = np.asarray(radii, np.float64)
    z = np.zeros(len(r))
    for i in range(len(r)):
        z[i] = floor + r[i] + gap
        if i:
            d = np.linalg.norm(xy[:i] - xy[i], axis=1)
            reach = r[:i] + r[i] + gap
            over = d < reach
            if over.any():
                z[i] = max(z[i], float((z[:i][over] + np.sqrt(reach[over] ** 2 - d[over] ** 2)).max()))
    return z


def _quat_to_matrix(q: Sequence[float]) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _matrix_to_quat(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat().tolist()  # x, y, z, w as pybullet


def settle(
    bodies: Sequence[DropBody],
    static_boxes: Sequence[StaticBox] = (),
    *,
    max_steps: int = 1200,
    check_every: int = 60,
    rest_speed_mm_s: float = 5.0,
) -> list[np.ndarray]:
    """Drop ``bodies`` under gravity onto the table (z = 0) and ``static_boxes``; return their (4, 4) rest poses (mm).

    Simulates at 240 Hz until every body moves slower than ``rest_speed_mm_s``
    (checked every ``check_every`` steps) or ``max_steps`` is reached.
    """
    from scipy.spatial import ConvexHull, QhullError

    pb, cid = _connect()
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        pb.setTimeStep(1.0 / 240.0, physicsClientId=cid)
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=cid)
        table = pb.createMultiBody(0, plane, physicsClientId=cid)
        pb.changeDynamics(table, -1, lateralFriction=0.8, physicsClientId=cid)
        for box in static_boxes:
            shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[h * _M for h in box.half_extents],
                                            physicsClientId=cid)
            yaw = pb.getQuaternionFromEuler([0.0, 0.0, np.radians(box.yaw_deg)])
            wall = pb.createMultiBody(0, shape, basePosition=[c * _M for c in box.centre], baseOrientation=yaw,
                                      physicsClientId=cid)
            pb.changeDynamics(wall, -1, lateralFriction=0.6, physicsClientId=cid)
        ids, offsets = [], []
        for body in bodies:
            pts = np.asarray(body.points, np.float64)
            centre = pts.mean(0)  # the body's frame sits at the hull points' centroid
            try:
                volume = ConvexHull(pts).volume * _M**3
            except (QhullError, ValueError):
                volume = float(np.prod(np.ptp(pts, 0) + 1.0)) * _M**3
            shape = pb.createCollisionShape(pb.GEOM_MESH, vertices=((pts - centre) * _M).tolist(),
                                            physicsClientId=cid)
            start = np.asarray(body.start, np.float64)
            pos = (start[:3, :3] @ centre + start[:3, 3]) * _M
            bid = pb.createMultiBody(max(volume * body.density, 1e-3), shape, basePosition=pos.tolist(),
                                     baseOrientation=_matrix_to_quat(start[:3, :3]), physicsClientId=cid)
            pb.changeDynamics(bid, -1, lateralFriction=0.7, rollingFriction=1e-3, spinningFriction=1e-3,
                              restitution=0.05, linearDamping=0.05, angularDamping=0.5, collisionMargin=1e-4,
                              physicsClientId=cid)
            ids.append(bid)
            offsets.append(centre)
        for step in range(1, max_steps + 1):
            pb.stepSimulation(physicsClientId=cid)
            if step % check_every == 0 and _at_rest(pb, cid, ids, rest_speed_mm_s * _M):
                break
        poses = []
        for bid, centre in zip(ids, offsets):
            pos, quat = pb.getBasePositionAndOrientation(bid, physicsClientId=cid)
            T = np.eye(4)
            T[:3, :3] = _quat_to_matrix(quat)
            T[:3, 3] = np.asarray(pos) / _M - T[:3, :3] @ centre
            poses.append(T)
        return poses
    finally:
        pb.disconnect(physicsClientId=cid)


def _connect():
    """(pybullet, client id) of a DIRECT connection, without the banner pybullet writes to stderr.

    The build-time banner would cut through the progress bar; it is printed on
    import or connect, so both happen with stderr pointed at /dev/null.
    """
    import os
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 2)
        os.close(null)
        import pybullet as pb

        return pb, pb.connect(pb.DIRECT)
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _at_rest(pb, cid: int, ids: Sequence[int], speed: float) -> bool:
    for bid in ids:
        lin, ang = pb.getBaseVelocity(bid, physicsClientId=cid)
        if np.linalg.norm(lin) > speed or np.linalg.norm(ang) > 0.05:
            return False
    return True
