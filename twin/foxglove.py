"""MuJoCo model/data -> Foxglove messages, so a recording shows the twin in Foxglove and Rerun.

    scene_update(model)            -> foxglove.SceneUpdate: one entity per body, drawn from the
                                      model's own geoms, each in its body's frame (static bodies
                                      in "world")
    frame_transforms(model, data)  -> foxglove.FrameTransforms: one transform per moving body,
                                      parent "world", child = the body's name
    joint_states(names, q)         -> foxglove.JointStates (radians)

Foxglove has no capsule primitive: a capsule is a cylinder plus two end spheres. Planes become
thin cubes. MuJoCo quaternions are (w, x, y, z); Foxglove's are (x, y, z, w).
"""
from __future__ import annotations

import time

import mujoco
import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

WORLD_FRAME = "world"
SPHERE, BOX, PLANE = int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_PLANE)
CYLINDER, CAPSULE = int(mujoco.mjtGeom.mjGEOM_CYLINDER), int(mujoco.mjtGeom.mjGEOM_CAPSULE)
ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)


def moving_bodies(model: mujoco.MjModel) -> list[int]:
    """Bodies whose pose can change: a joint on it or an ancestor, or a mocap body."""
    out = []
    for b in range(1, model.nbody):
        p, moves = b, False
        while p > 0:
            if model.body_jntnum[p] > 0 or model.body_mocapid[p] >= 0:
                moves = True
                break
            p = model.body_parentid[p]
        if moves:
            out.append(b)
    return out


def body_name(model: mujoco.MjModel, b: int) -> str:
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"


def _pose(pos, quat_wxyz) -> Pose:
    p = Pose()
    p.position.x, p.position.y, p.position.z = map(float, pos)
    w, x, y, z = map(float, quat_wxyz)
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = x, y, z, w
    return p


def _color(rgba) -> Color:
    r, g, b, a = map(float, rgba)
    return Color(r=r, g=g, b=b, a=a)


def _add_geom(entity, model, g: int, pos, quat) -> None:
    """Append geom g (pose relative to the entity's frame) as Foxglove primitives."""
    t, size, color = int(model.geom_type[g]), model.geom_size[g], _color(model.geom_rgba[g])
    if t == SPHERE:
        s = entity.spheres.add(pose=_pose(pos, quat), color=color)
        s.size.x = s.size.y = s.size.z = 2 * float(size[0])
    elif t == BOX:
        c = entity.cubes.add(pose=_pose(pos, quat), color=color)
        c.size.x, c.size.y, c.size.z = (2 * float(v) for v in size)
    elif t == PLANE:
        c = entity.cubes.add(pose=_pose(pos, quat), color=color)
        c.size.x, c.size.y, c.size.z = 2 * float(size[0]), 2 * float(size[1]), 0.001
    elif t in (CYLINDER, CAPSULE):
        c = entity.cylinders.add(pose=_pose(pos, quat), color=color, bottom_scale=1.0, top_scale=1.0)
        c.size.x = c.size.y = 2 * float(size[0])
        c.size.z = 2 * float(size[1])
        if t == CAPSULE:
            mat = np.zeros(9)
            mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=float))
            axis = mat.reshape(3, 3)[:, 2]
            for sign in (-1.0, 1.0):
                s = entity.spheres.add(pose=_pose(np.asarray(pos) + sign * size[1] * axis, quat), color=color)
                s.size.x = s.size.y = s.size.z = 2 * float(size[0])
    elif t == ELLIPSOID:
        s = entity.spheres.add(pose=_pose(pos, quat), color=color)
        s.size.x, s.size.y, s.size.z = (2 * float(v) for v in size)
    # meshes/heightfields are not used by the twin's models


def scene_update(model: mujoco.MjModel, stamp_ns: int | None = None, prefix: str = "twin") -> SceneUpdate:
    stamp_ns = stamp_ns or time.time_ns()
    moving = set(moving_bodies(model))
    msg = SceneUpdate()
    for b in range(model.nbody):
        geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == b]
        if not geoms:
            continue
        ent = msg.entities.add(id=f"{prefix}/{body_name(model, b) if b else WORLD_FRAME}",
                               frame_id=body_name(model, b) if b in moving else WORLD_FRAME, frame_locked=True)
        ent.timestamp.FromNanoseconds(stamp_ns)
        for g in geoms:
            if b in moving:
                pos, quat = model.geom_pos[g], model.geom_quat[g]
            else:  # a static body's geoms are drawn in the world frame: compose body and geom poses
                pos = np.zeros(3)
                quat = np.zeros(4)
                mujoco.mju_mulPose(pos, quat, model.body_pos[b], model.body_quat[b], model.geom_pos[g],
                                   model.geom_quat[g])
            _add_geom(ent, model, g, pos, quat)
    return msg


def frame_transforms(model: mujoco.MjModel, data: mujoco.MjData, stamp_ns: int | None = None,
                     bodies: list[int] | None = None) -> FrameTransforms:
    stamp_ns = stamp_ns or time.time_ns()
    msg = FrameTransforms()
    for b in (moving_bodies(model) if bodies is None else bodies):
        tf = msg.transforms.add(parent_frame_id=WORLD_FRAME, child_frame_id=body_name(model, b))
        tf.timestamp.FromNanoseconds(stamp_ns)
        tf.translation.x, tf.translation.y, tf.translation.z = map(float, data.xpos[b])
        w, x, y, z = map(float, data.xquat[b])
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = x, y, z, w
    return msg


def joint_states(names, positions_rad, stamp_ns: int | None = None) -> JointStates:
    msg = JointStates()
    msg.timestamp.FromNanoseconds(stamp_ns or time.time_ns())
    for n, q in zip(names, positions_rad):
        msg.joints.add(name=n, position=float(q))
    return msg
