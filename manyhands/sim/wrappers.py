"""``DomainRandomizationWrapper``: the randomization a manyhands env does not do itself.

The env draws object friction and density, finger PD gains and the object-pose
noise (its keyword arguments, :meth:`DomainRandomization.to_env_kwargs`). This
wrapper adds, per episode:

* **object size**: every geom of the object body (and of the target marker, which
  shares its meshes) scaled uniformly about the body frame, mass x s^3 and
  inertia x s^5 (density unchanged), MuJoCo's mass-derived constants recomputed
  (:func:`~manyhands.sim.dynamics.refresh_mass_constants`), the object lifted or lowered so it starts at
  rest on the table (table top z = 0, the body frame at the object's centre);
* **joint damping and armature** of every robot joint (arm / root and fingers);
* **action latency** of k control steps, k drawn per episode: the action given at
  step t acts at step t + k; for the first k steps the robot *holds* (a zero palm
  twist and the finger targets the reset left), as a real robot holds its start
  pose until the first command arrives;

and per control step **control-rate jitter**: ``model.opt.timestep`` is set to
its nominal value x U(1 - j, 1 + j), so the physics time of the step (always
``n_substeps`` substeps) is the control period x that factor, while the palm
twist still moves the targets by one nominal period's worth (a real loop whose
period wanders). Every reset first writes the saved nominal values back, so scales
never compound. Everything goes through the unwrapped env's public attributes
(``model``, ``data``, ``hand``, ``object_body_id``, ``action_codec``,
``finger_actuator_ids``, ``get_state``) and ``reset(options={"state": ...})``.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import gymnasium
import mujoco
import numpy as np

from manyhands.errors import UserError
from manyhands.sim.dynamics import refresh_mass_constants
from manyhands.sim.randomization import DomainRandomization

TABLE_TOP_Z = 0.0  # manyhands.sim.scene: the table top is the plane z = 0


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(r[0]) if r[0] == r[1] else float(rng.uniform(*r))


class DomainRandomizationWrapper(gymnasium.Wrapper):
    """Applies object size, joint damping / armature, action latency and rate jitter of ``dr``.

    ``seed`` seeds the wrapper's own draws; a ``reset(seed=s)`` reseeds them from
    (seed, s), so a seeded reset repeats the episode's draws exactly. The draws of
    the last reset are in :attr:`sampled`, the timestep of the last step in
    :attr:`last_timestep`.
    """

    def __init__(self, env: gymnasium.Env, dr: DomainRandomization, seed: int | None = None) -> None:
        super().__init__(env)
        if not isinstance(dr, DomainRandomization):
            raise UserError(f"dr must be a DomainRandomization, got {type(dr).__name__}")
        self.dr = dr
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        base = env.unwrapped
        for name in ("model", "data", "hand", "object_body_id", "action_codec", "finger_actuator_ids", "get_state"):
            if not hasattr(base, name):
                raise UserError(f"{type(base).__name__} is not a manyhands env: it has no {name!r}")
        _check_env_built_with(base, dr)
        m = self._model = base.model
        self._base = base
        # Robot DoFs: the arm or flying root, then every finger joint.
        joints = list(base.hand.root_joints) + list(base.hand.all_finger_joints)
        self._dofs = np.array([m.jnt_dofadr[m.joint(n).id] for n in joints], dtype=np.intp)
        self._obj = int(base.object_body_id)
        geoms = np.flatnonzero(m.geom_bodyid == self._obj)
        meshes = np.unique(m.geom_dataid[geoms[m.geom_type[geoms] == int(mujoco.mjtGeom.mjGEOM_MESH)]])
        # Other bodies drawing the same meshes (the target marker) are scaled with the object.
        sharing = np.isin(m.geom_dataid, meshes) & (m.geom_type == int(mujoco.mjtGeom.mjGEOM_MESH))
        bodies = np.unique(np.r_[self._obj, m.geom_bodyid[sharing]])
        self._geoms = np.flatnonzero(np.isin(m.geom_bodyid, bodies))
        self._verts = np.concatenate([np.arange(m.mesh_vertadr[k], m.mesh_vertadr[k] + m.mesh_vertnum[k])
                                      for k in meshes]).astype(np.intp) if len(meshes) else np.zeros(0, np.intp)
        # Bounding-volume hierarchies of those bodies and meshes: the mid-phase culls geom pairs with them.
        spans = [(m.body_bvhadr[b], m.body_bvhnum[b]) for b in bodies] + [(m.mesh_bvhadr[k], m.mesh_bvhnum[k]) for k in meshes]
        self._bvh = np.concatenate([np.arange(a, a + n) for a, n in spans if a >= 0] or [np.zeros(0)]).astype(np.intp)
        joint = m.body_jntadr[self._obj]
        free = joint >= 0 and m.jnt_type[joint] == int(mujoco.mjtJoint.mjJNT_FREE)
        self._obj_z = int(m.jnt_qposadr[joint]) + 2 if free else None
        if dr.object_size_scale != (1.0, 1.0) and self._obj_z is None:
            raise UserError(f"object_size_scale needs a free-floating object; {type(base).__name__}'s is articulated")
        self._nominal = {
            "dof_damping": m.dof_damping[self._dofs].copy(),
            "dof_armature": m.dof_armature[self._dofs].copy(),
            "geom_size": m.geom_size[self._geoms].copy(),
            "geom_pos": m.geom_pos[self._geoms].copy(),
            "geom_rbound": m.geom_rbound[self._geoms].copy(),
            "geom_aabb": m.geom_aabb[self._geoms].copy(),
            "mesh_vert": m.mesh_vert[self._verts].copy(),
            "bvh_aabb": m.bvh_aabb[self._bvh].copy(),
            "body_ipos": m.body_ipos[self._obj].copy(),
            "timestep": float(m.opt.timestep),
        }
        self._scratch = mujoco.MjData(m)  # for refresh_mass_constants, never the env's data
        self._pending: deque[np.ndarray] = deque()
        self.sampled: dict[str, float | int] = {}
        self.last_timestep = self._nominal["timestep"]

    # ------------------------------------------------------------------ model edits
    def restore_nominal(self) -> None:
        """Write the saved nominal model values back (undo every draw of this wrapper)."""
        m, n = self._model, self._nominal
        m.dof_damping[self._dofs] = n["dof_damping"]
        m.dof_armature[self._dofs] = n["dof_armature"]
        m.geom_size[self._geoms] = n["geom_size"]
        m.geom_pos[self._geoms] = n["geom_pos"]
        m.geom_rbound[self._geoms] = n["geom_rbound"]
        m.geom_aabb[self._geoms] = n["geom_aabb"]
        m.mesh_vert[self._verts] = n["mesh_vert"]
        m.bvh_aabb[self._bvh] = n["bvh_aabb"]
        m.body_ipos[self._obj] = n["body_ipos"]
        m.opt.timestep = n["timestep"]
        refresh_mass_constants(m, self._scratch)  # the armature enters dof_M0 and the invweights

    def _scale_object(self, s: float) -> None:
        m, n = self._model, self._nominal
        m.geom_size[self._geoms] = n["geom_size"] * s
        m.geom_pos[self._geoms] = n["geom_pos"] * s
        m.geom_rbound[self._geoms] = n["geom_rbound"] * s
        m.geom_aabb[self._geoms] = n["geom_aabb"] * s  # centre and half-sizes, both lengths
        m.mesh_vert[self._verts] = n["mesh_vert"] * s
        m.bvh_aabb[self._bvh] = n["bvh_aabb"] * s
        m.body_ipos[self._obj] = n["body_ipos"] * s

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        """Restore the nominal model, draw this episode's values, reset the env under them."""
        if seed is not None:
            self._rng = np.random.default_rng([seed] if self._seed is None else [self._seed, seed])
        self.restore_nominal()
        dr, rng, m = self.dr, self._rng, self._model
        size = _uniform(rng, dr.object_size_scale)
        damping = _uniform(rng, dr.joint_damping_scale)
        armature = _uniform(rng, dr.joint_armature_scale)
        lo, hi = dr.action_latency_steps
        latency = int(rng.integers(lo, hi + 1))
        m.dof_damping[self._dofs] = self._nominal["dof_damping"] * damping
        m.dof_armature[self._dofs] = self._nominal["dof_armature"] * armature
        if size != 1.0:
            self._scale_object(size)
        obs, info = self.env.reset(seed=seed, options=options)
        replay = bool(options) and options.get("state") is not None
        if size != 1.0 and not replay:
            # The env places the object at its nominal resting height; move it to the
            # scaled one (a larger object would start inside the table) and reset from that state.
            d = self._base.data
            d.qpos[self._obj_z] = TABLE_TOP_Z + size * (d.qpos[self._obj_z] - TABLE_TOP_Z)
            obs, info = self.env.reset(options={"state": self._base.get_state()})
        if size != 1.0:
            # After the env's reset, which writes mass and inertia from its own nominal x density.
            m.body_mass[self._obj] *= size**3
            m.body_inertia[self._obj] *= size**5
            # The object is a simple body: MuJoCo's mass matrix for it is dof_M0, not body_mass.
            refresh_mass_constants(m, self._scratch)
        codec, d = self._base.action_codec, self._base.data
        hold = np.zeros(codec.n_actions, dtype=np.float32)
        hold[6:] = np.clip(codec.encode_fingers(d.ctrl[self._base.finger_actuator_ids]), -1.0, 1.0)
        self._pending = deque(hold.copy() for _ in range(latency))
        self.sampled = {"object_size": size, "joint_damping": damping, "joint_armature": armature,
                        "action_latency": latency}
        self.last_timestep = self._nominal["timestep"]
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        """Queue ``action`` behind the latency, jitter this step's physics time, step the env."""
        j = self.dr.control_jitter
        if j > 0:
            self.last_timestep = self._nominal["timestep"] * float(self._rng.uniform(1.0 - j, 1.0 + j))
            self._model.opt.timestep = self.last_timestep
        # A copy: a policy may reuse its action buffer while the action waits in the queue.
        self._pending.append(np.array(action, dtype=np.float32, copy=True))
        return self.env.step(self._pending.popleft())


def _check_env_built_with(base: Any, dr: DomainRandomization) -> None:
    """Refuse an env whose own randomization is not ``dr``'s (built without ``dr.to_env_kwargs()``)."""
    kwargs = dr.to_env_kwargs()
    have = {
        "object_friction_scale": base.scales.get("object_friction"),
        "object_density_scale": base.scales.get("object_density"),
        "finger_kp_scale": base.scales.get("finger_kp"),
        "finger_kd_scale": base.scales.get("finger_kd"),
        "object_pos_noise": base.object_pos_noise,
        "object_rot_noise": base.object_rot_noise,
        "fixed_object_pose": base.fixed_object_pose,
    }
    wrong = [k for k, v in kwargs.items() if have[k] != v]
    if wrong:
        raise UserError(f"the env was not built with the domain randomization's kwargs ({', '.join(wrong)} differ); "
                        "build it with dr.to_env_kwargs() or manyhands.sim.randomization.make")
