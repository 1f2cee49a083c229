"""Offscreen pictures of a hand on its own (headless, the GL backend is picked by :mod:`manyhands.sim.rendering`)."""

from __future__ import annotations

import mujoco
import numpy as np

from manyhands.robots.base import RobotHand
from manyhands.sim.rendering import offscreen_renderer


def hand_preview_spec(hand: RobotHand, width: int = 640, height: int = 480) -> mujoco.MjSpec:
    """A copy of the hand's spec with lights and a backdrop, ready to render."""
    spec = hand.spec.copy()
    spec.visual.global_.offwidth = max(width, spec.visual.global_.offwidth)
    spec.visual.global_.offheight = max(height, spec.visual.global_.offheight)
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.worldbody.add_light(name="preview_key", pos=[0.3, -0.3, 0.8], dir=[-0.3, 0.3, -0.8], diffuse=[0.7, 0.7, 0.7])
    spec.worldbody.add_light(name="preview_fill", pos=[-0.4, 0.4, 0.6], dir=[0.4, -0.4, -0.6], diffuse=[0.3, 0.3, 0.3])
    return spec


def render_hand(
    hand: RobotHand,
    width: int = 640,
    height: int = 480,
    qpos: np.ndarray | None = None,
    azimuth: float = 200.0,
    elevation: float = -35.0,
) -> np.ndarray:
    """An RGB image (H, W, 3) of the hand at ``qpos`` (default: its rest pose), framed to fit."""
    model = hand_preview_spec(hand, width, height).compile()
    data = mujoco.MjData(model)
    if qpos is not None:
        data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    # Frame the hand's own bodies (the arm of an arm-mounted hand stays out of focus).
    root = model.body(hand.root_body).id if hand.mounting == "flying" else 1
    bodies = [b for b in range(1, model.nbody) if _descends_from(model, b, root)]
    points = data.xpos[bodies]
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = centre
    camera.distance = max(1.6 * extent, 0.25)
    camera.azimuth = azimuth
    camera.elevation = elevation
    with offscreen_renderer(model, height, width) as renderer:
        renderer.update_scene(data, camera=camera)
        return renderer.render().copy()


def _descends_from(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = model.body_parentid[body]
    return ancestor == 0
