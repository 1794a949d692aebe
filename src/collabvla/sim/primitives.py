"""Primitive object builders for Collab-Sim: nothing here needs a downloaded asset.

Every builder takes a ManiSkill scene (``env.scene``) and returns a ManiSkill ``Actor`` (or ``Articulation``
for the drawer). Shapes: box, capsule (along x; box-shaped collision so it does not roll), sphere, disc (a
cylinder standing on z), basket (a floor and four walls), cloth (a thin flat box, static: it lies on the
table), and a drawer — a static cabinet shell with one prismatic drawer link and a handle, opened along +x.

Imports SAPIEN: only task modules and ``collabvla.sim.env`` import this, never ``collabvla.sim``'s package init.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sapien
import sapien.physx as physx

from collabvla.sim.catalogue import COLOURS, SceneObject

# Grippy, non-bouncy contacts so that small primitives can be grasped by a parallel gripper.
FRICTION = 1.2


def _material() -> physx.PhysxMaterial:
    return physx.PhysxMaterial(static_friction=FRICTION, dynamic_friction=FRICTION, restitution=0.0)


def _render(rgba) -> sapien.render.RenderMaterial:
    return sapien.render.RenderMaterial(base_color=list(rgba), roughness=0.7, metallic=0.0)


# A cylinder in SAPIEN lies along x; this turns it to stand on z.
_X_TO_Z = sapien.Pose(q=[np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0])


def _finish(builder, name: str, body_type: str, initial_pose: sapien.Pose):
    builder.set_initial_pose(initial_pose)
    if body_type == "dynamic":
        return builder.build(name=name)
    if body_type == "static":
        return builder.build_static(name=name)
    if body_type == "kinematic":
        return builder.build_kinematic(name=name)
    raise ValueError(f"body_type must be 'dynamic', 'static' or 'kinematic', got {body_type!r}")


def build_box(scene, name, half_size, rgba, body_type="dynamic", density=500.0, initial_pose=None):
    b = scene.create_actor_builder()
    b.add_box_collision(half_size=list(half_size), material=_material(), density=density)
    b.add_box_visual(half_size=list(half_size), material=_render(rgba))
    return _finish(b, name, body_type, initial_pose or sapien.Pose(p=[0, 0, half_size[2]]))


def build_capsule(scene, name, radius, half_length, rgba, body_type="dynamic", density=500.0, initial_pose=None,
                  rolls: bool = False):
    """A capsule along x. Unless ``rolls``, its collision shape is the capsule's bounding box with the ends
    trimmed, so it lies still where it is put (PhysX has no rolling friction: a round carrot released next to
    a plate's edge rolls off); it still looks like a capsule."""
    b = scene.create_actor_builder()
    if rolls:
        b.add_capsule_collision(radius=radius, half_length=half_length, material=_material(), density=density)
    else:
        b.add_box_collision(half_size=[half_length + 0.7 * radius, radius, radius], material=_material(),
                            density=density)
    b.add_capsule_visual(radius=radius, half_length=half_length, material=_render(rgba))
    return _finish(b, name, body_type, initial_pose or sapien.Pose(p=[0, 0, radius]))


def build_sphere(scene, name, radius, rgba, body_type="dynamic", density=500.0, initial_pose=None):
    b = scene.create_actor_builder()
    b.add_sphere_collision(radius=radius, material=_material(), density=density)
    b.add_sphere_visual(radius=radius, material=_render(rgba))
    return _finish(b, name, body_type, initial_pose or sapien.Pose(p=[0, 0, radius]))


def build_disc(scene, name, radius, half_height, rgba, body_type="dynamic", density=500.0, initial_pose=None):
    b = scene.create_actor_builder()
    b.add_cylinder_collision(pose=_X_TO_Z, radius=radius, half_length=half_height, material=_material(),
                             density=density)
    b.add_cylinder_visual(pose=_X_TO_Z, radius=radius, half_length=half_height, material=_render(rgba))
    return _finish(b, name, body_type, initial_pose or sapien.Pose(p=[0, 0, half_height]))


def build_basket(scene, name, half_size, wall, rgba, body_type="dynamic", density=500.0, initial_pose=None):
    """An open box: a floor of thickness ``wall`` and four walls, outer half sizes ``half_size``."""
    hx, hy, hz = half_size
    b = scene.create_actor_builder()
    parts = [
        ((0, 0, -hz + wall / 2), (hx, hy, wall / 2)),  # floor
        ((hx - wall / 2, 0, 0), (wall / 2, hy, hz)),
        ((-hx + wall / 2, 0, 0), (wall / 2, hy, hz)),
        ((0, hy - wall / 2, 0), (hx - wall, wall / 2, hz)),
        ((0, -hy + wall / 2, 0), (hx - wall, wall / 2, hz)),
    ]
    for p, h in parts:
        b.add_box_collision(pose=sapien.Pose(p=list(p)), half_size=list(h), material=_material(), density=density)
        b.add_box_visual(pose=sapien.Pose(p=list(p)), half_size=list(h), material=_render(rgba))
    return _finish(b, name, body_type, initial_pose or sapien.Pose(p=[0, 0, hz]))


def build_scene_object(scene, obj: SceneObject, body_type: str | None = None):
    """Build one catalogue object (see ``collabvla.sim.catalogue``) at its start pose on the table (z = 0).

    Receptacles that lie flat (cloth, plate) are static by default so that a grasp never drags them along;
    everything else is dynamic.
    """
    spec = obj.spec
    rest_z = spec.half_extents[2]
    pose = sapien.Pose(p=[obj.xy[0], obj.xy[1], rest_z], q=yaw_quat(obj.yaw))
    if body_type is None:
        body_type = "static" if spec.receptacle and spec.shape in ("box", "disc") else "dynamic"
    d, rgba = spec.dims, obj.rgba
    kw = dict(body_type=body_type, density=spec.density, initial_pose=pose)
    if spec.shape == "box":
        return build_box(scene, obj.name, d, rgba, **kw)
    if spec.shape == "capsule":
        return build_capsule(scene, obj.name, d[0], d[1], rgba, **kw)
    if spec.shape == "sphere":
        return build_sphere(scene, obj.name, d[0], rgba, **kw)
    if spec.shape == "disc":
        return build_disc(scene, obj.name, d[0], d[1], rgba, **kw)
    if spec.shape == "basket":
        return build_basket(scene, obj.name, d[:3], d[3], rgba, **kw)
    if spec.shape == "drawer":
        # optional DrawerSpec overrides travel with the script: obj.extra["drawer"] = {"travel": 0.1, ...}
        extra = dict(obj.extra.get("drawer", {}))
        for key in ("handle", "outer"):
            if key in extra:
                extra[key] = tuple(extra[key])
        unknown = set(extra) - set(DrawerSpec.__dataclass_fields__)
        if unknown:
            raise ValueError(f"SceneObject {obj.name!r}: extra['drawer'] has unknown keys {sorted(unknown)}; "
                             f"known: {sorted(DrawerSpec.__dataclass_fields__)}")
        extra.setdefault("outer", tuple(d[:3]))
        extra.setdefault("cabinet_colour", obj.colour)
        return build_drawer(scene, obj.name, pose, DrawerSpec(**extra))
    raise ValueError(f"SceneObject {obj.name!r}: no builder for shape {spec.shape!r}")


def yaw_quat(yaw: float) -> list[float]:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` radians about z."""
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


@dataclass(frozen=True)
class DrawerSpec:
    """Sizes of a drawer cabinet (metres). The cabinet's front faces +x; the drawer slides out along +x.

    ``outer``: cabinet half sizes (x, y, z); ``wall``: shell thickness; ``travel``: how far the drawer opens;
    ``handle``: half sizes of the handle bar on the drawer front.
    """

    outer: tuple[float, float, float] = (0.10, 0.12, 0.06)
    wall: float = 0.008
    travel: float = 0.12
    handle: tuple[float, float, float] = (0.012, 0.04, 0.008)
    cabinet_colour: str = "white"
    drawer_colour: str = "brown"
    handle_colour: str = "grey"


def build_drawer(scene, name: str, pose: sapien.Pose, spec: DrawerSpec = DrawerSpec(), damping: float = 5.0):
    """A cabinet shell (fixed root link) with one drawer on a prismatic joint along +x.

    The joint position is 0 when closed and ``spec.travel`` when fully open. The handle sits on the drawer's
    front face. Returns a ManiSkill ``Articulation`` with links ``"<name>_cabinet"``, ``"<name>_drawer"`` and
    the joint ``"<name>_slide"``.
    """
    hx, hy, hz = spec.outer
    w = spec.wall
    builder = scene.create_articulation_builder()
    cab = builder.create_link_builder(parent=None)
    cab.set_name(f"{name}_cabinet")
    rgba = COLOURS[spec.cabinet_colour]
    shell = [
        ((0, 0, hz - w / 2), (hx, hy, w / 2)),  # top
        ((0, 0, -hz + w / 2), (hx, hy, w / 2)),  # bottom
        ((-hx + w / 2, 0, 0), (w / 2, hy, hz)),  # back
        ((0, hy - w / 2, 0), (hx, w / 2, hz)),  # sides
        ((0, -hy + w / 2, 0), (hx, w / 2, hz)),
    ]
    for p, h in shell:
        cab.add_box_collision(pose=sapien.Pose(p=list(p)), half_size=list(h), material=_material())
        cab.add_box_visual(pose=sapien.Pose(p=list(p)), half_size=list(h), material=_render(rgba))

    drawer = builder.create_link_builder(parent=cab)
    drawer.set_name(f"{name}_drawer")
    # the drawer box fits inside the shell with a small gap
    dx, dy, dz = hx - w, hy - w - 0.002, hz - w - 0.002
    drgba = COLOURS[spec.drawer_colour]
    box = [
        ((0, 0, -dz + w / 2), (dx, dy, w / 2)),  # floor
        ((dx - w / 2, 0, 0), (w / 2, dy, dz)),  # front
        ((-dx + w / 2, 0, 0), (w / 2, dy, dz)),  # back
        ((0, dy - w / 2, 0), (dx, w / 2, dz)),
        ((0, -dy + w / 2, 0), (dx, w / 2, dz)),
    ]
    for p, h in box:
        drawer.add_box_collision(pose=sapien.Pose(p=list(p)), half_size=list(h), material=_material(), density=300)
        drawer.add_box_visual(pose=sapien.Pose(p=list(p)), half_size=list(h), material=_render(drgba))
    hxh = spec.handle
    handle_pose = sapien.Pose(p=[dx + hxh[0], 0, 0])
    drawer.add_box_collision(pose=handle_pose, half_size=list(hxh), material=_material(), density=300)
    drawer.add_box_visual(pose=handle_pose, half_size=list(hxh), material=_render(COLOURS[spec.handle_colour]))
    drawer.set_joint_name(f"{name}_slide")
    drawer.set_joint_properties(
        type="prismatic",
        limits=[[0.0, spec.travel]],
        pose_in_parent=sapien.Pose(p=[w / 2, 0, 0]),
        pose_in_child=sapien.Pose(),
        friction=0.0,
        damping=damping,
    )
    builder.set_initial_pose(pose)
    return builder.build(name=name, fix_root_link=True)
