"""Composable MuJoCo scenes: the shipped FR3 MJCF plus a floor, lights and task objects.

A scene is the robot spec edited by a sequence of *additions*, callables that take the
``mujoco.MjSpec`` and add bodies, cameras or options to it. Tasks bring their own additions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import mujoco
import numpy as np

from mori.description import fr3_mjcf

SceneAddition = Callable[[mujoco.MjSpec], None]


def add_floor_and_light(spec: mujoco.MjSpec) -> None:
    """A ground plane at z = 0 and two lights, no textures (nothing to load)."""
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[2.0, 2.0, 0.05],
        rgba=[0.55, 0.55, 0.5, 1.0],
        contype=1,
        conaffinity=1,
    )
    spec.worldbody.add_light(name="key", pos=[0.5, -0.5, 2.0], dir=[-0.2, 0.2, -1.0])
    spec.worldbody.add_light(name="fill", pos=[-0.5, 0.5, 2.0], dir=[0.2, -0.2, -1.0])


def set_offscreen_quality(spec: mujoco.MjSpec) -> None:
    """Cheap offscreen rendering on a CPU: no shadow map, no multisampling."""
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0


def build_spec(additions: Sequence[SceneAddition] = ()) -> mujoco.MjSpec:
    """The FR3 spec with a floor and lights, then each addition applied in order."""
    spec = mujoco.MjSpec.from_file(str(fr3_mjcf()))
    add_floor_and_light(spec)
    set_offscreen_quality(spec)
    for addition in additions:
        addition(spec)
    return spec


def build_scene(additions: Sequence[SceneAddition] = ()) -> mujoco.MjModel:
    """Compile the scene made of the FR3, a floor, lights and ``additions``."""
    return build_spec(additions).compile()


def add_box_geom(body, name: str, center, half, rgba, **kw) -> None:
    """A box geom on an MjSpec body (centre and half sizes in the body frame, m)."""
    body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=list(center),
        size=list(half),
        rgba=list(rgba),
        **kw,
    )


def add_box(
    name: str,
    pos: Sequence[float],
    half_size: Sequence[float],
    *,
    mass: float = 0.1,
    free: bool = True,
    rgba: Sequence[float] = (0.8, 0.3, 0.2, 1.0),
) -> SceneAddition:
    """An addition placing a box (free or fixed) in the world."""

    def add(spec: mujoco.MjSpec) -> None:
        body = spec.worldbody.add_body(name=name, pos=list(pos))
        if free:
            body.add_freejoint(name=f"{name}_free")
        add_box_geom(
            body,
            f"{name}_geom",
            (0.0, 0.0, 0.0),
            half_size,
            rgba,
            mass=mass,
            contype=1,
            conaffinity=1,
            condim=4,
            friction=np.array([1.0, 0.01, 0.001]),
        )

    return add
