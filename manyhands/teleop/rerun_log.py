"""A recorded episode, and its translations to other hands, as a Rerun recording (.rrd) to scrub in 3D.

Frames count control steps: frame 0 is the scene after ``reset(seed)``, frame t
the state after step t (episode row t - 1), as in
:mod:`manyhands.retarget.episode_keypoints`; the ``time`` timeline is frame x
control step. Entities:

* ``scene/bodies/<body>``: the recorded scene's bodies, a Transform3D per frame
  (a static one for bodies that never move); their visible geoms (groups 0-2)
  once, as static boxes, spheres, capsules, cylinders and meshes;
* ``scene/landmarks/{points,bones}``: the customized hand's 21 landmark sites as
  simulated; ``scene/target/{points,bones}``: where the operator's fitted hand
  put them (the PD targets, forward kinematics of the recorded pose and wrist);
* ``operator/landmarks/{points,bones}``: the recorded MediaPipe world landmarks,
  in their own frame beside the scene (absent frames: no hand detected);
* ``camera/<field>``: camera frames, where the episode holds image fields
  (uint8, H x W [x 3 | 4]), with the image landmarks over them;
* ``translated/<hand>/bodies/<body>``: each translated demo of the episode
  replayed open loop in its hand's scene (as ``manyhands translate`` checked it),
  side by side along +y;
* ``plots/episode/<field>``: the episode's per-step numbers (confidence, stage
  flags, success, reward, and the target-to-simulated keypoint error);
  ``plots/translated/<hand>/<name>``: the replay's stage flags, reward, joint
  tracking error and the keypoint error the translation stored;
* ``info``: a text summary.

The bone list is :data:`manyhands.hand.skeleton.LANDMARK_PARENT`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import rerun as rr

from manyhands.data.recording import Episode, read_episode
from manyhands.errors import UserError
from manyhands.files import atomic_output
from manyhands.hand.skeleton import LANDMARK_NAMES, LANDMARK_PARENT

SUFFIX = ".rrd"
FRAME, CLOCK = "frame", "time"
# Where the detector's landmarks sit, beside the scene (m).
OPERATOR_OFFSET = (0.0, -0.6, 0.3)
# Gap between side-by-side scenes (m) beyond the scene's own width.
SCENE_GAP = 0.2
# Half size (m) drawn for an infinite MuJoCo plane.
PLANE_HALF_SIZE = 1.0
# Finger colours (thumb .. little), the wrist grey.
FINGER_COLORS = np.array([[230, 80, 60], [240, 180, 40], [70, 190, 90], [60, 140, 230], [170, 90, 220]], np.uint8)
WRIST_COLOR = np.array([200, 200, 200], np.uint8)
BONES = tuple((parent, child) for child, parent in enumerate(LANDMARK_PARENT) if parent >= 0)


@dataclass
class SceneMotion:
    """A scene's model and the world poses of its bodies over frames 0..F-1."""

    model: mujoco.MjModel
    pos: np.ndarray  # (F, nbody, 3) m
    quat: np.ndarray  # (F, nbody, 4) MuJoCo order w, x, y, z
    landmarks: np.ndarray | None = None  # (F, 21, 3) the hand's landmark sites; None: the hand has none

    @property
    def n_frames(self) -> int:
        """Frames, the reset one included."""
        return len(self.pos)


@dataclass
class Translation:
    """One translated demo of the episode, replayed in its hand's scene."""

    hand: str
    dataset: str  # Minari dataset id
    motion: SceneMotion
    scalars: dict[str, np.ndarray]  # name -> (F,) float, NaN where undefined
    metadata: dict[str, Any]  # the translation's per-demo metadata
    reproduced: bool  # the replay ended as the stored one (same length and success)


@dataclass
class RerunSummary:
    """What :func:`write_rrd` wrote."""

    path: Path
    frames: int  # on the frame timeline, the reset frame included
    entities: int
    translated: list[str] = field(default_factory=list)  # hands whose demos were replayed beside the scene
    cameras: list[str] = field(default_factory=list)  # image fields logged
    seconds: float = 0.0  # wall time, reading and replaying included
    bytes: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return {"rerun": str(self.path), "frames": self.frames, "entities": self.entities,
                "translated": self.translated, "cameras": self.cameras, "seconds": round(self.seconds, 3),
                "bytes": self.bytes}


def rrd_target(episode_path: Path, rrd: str | Path | None, out_dir: Path | None = None) -> Path:
    """The .rrd to write: ``rrd`` as given, else the episode's name with .rrd, under ``out_dir`` or beside it."""
    if rrd:
        target = Path(rrd)
    else:
        name = Path(episode_path).name.removesuffix(".h5") + SUFFIX
        target = (Path(out_dir) if out_dir is not None else Path(episode_path).parent) / name
    if target.suffix != SUFFIX:
        raise UserError(f"{target}: a Rerun recording is a {SUFFIX} file; give a name ending in {SUFFIX}")
    if target.is_dir():
        raise UserError(f"{target} is a folder; give a {SUFFIX} file name")
    if target.exists():
        raise UserError(f"{target} exists; it is never overwritten (remove it or give another name)")
    return target


# ----------------------------------------------------------------- the recorded scene


def _poses(data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    return data.xpos.copy(), data.xquat.copy()


def _landmark_sites(model: mujoco.MjModel) -> np.ndarray | None:
    """Site ids of the 21 landmarks on a customized hand; None for a hand without them."""
    try:
        return np.array([model.site(name).id for name in LANDMARK_NAMES], dtype=np.intp)
    except KeyError:
        return None


def rebuild_recorded_scene(episode: Episode):
    """The episode's task env (unwrapped) with the hand it was recorded with."""
    import gymnasium as gym

    import manyhands  # noqa: F401  (registers the env ids)
    from manyhands.retarget.episode_keypoints import rebuild_scene, recorded_hand

    meta = episode.metadata
    if recorded_hand(episode) == "customized":
        return rebuild_scene(episode)  # the stored MJCF: the hand that was simulated
    return gym.make(meta.task, disable_env_checker=True, **meta.env_kwargs).unwrapped


def source_motion(episode: Episode, env) -> SceneMotion:
    """Body poses and landmark sites of the recorded scene: the reset, then every stored state."""
    meta = episode.metadata
    model = env.model
    states = np.asarray(episode["state"], dtype=float)
    if states.ndim != 2 or states.shape[1] != mujoco.mj_stateSize(model, meta.state_spec):
        raise UserError(f"{episode.path}: its states do not fit the rebuilt scene ({meta.task}); "
                        "the hand or the task changed since the recording")
    env.reset(seed=meta.seed)
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, env.get_state(), int(mujoco.mjtState.mjSTATE_INTEGRATION))
    sites = _landmark_sites(model)
    n = len(states) + 1
    pos, quat = np.empty((n, model.nbody, 3)), np.empty((n, model.nbody, 4))
    landmarks = None if sites is None else np.empty((n, len(sites), 3))
    for t in range(n):
        if t:
            mujoco.mj_setState(model, data, states[t - 1], meta.state_spec)
        mujoco.mj_kinematics(model, data)
        pos[t], quat[t] = _poses(data)
        if landmarks is not None:
            landmarks[t] = data.site_xpos[sites]
    return SceneMotion(model, pos, quat, landmarks)


def target_landmarks(episode: Episode) -> np.ndarray | None:
    """(T, 21, 3) the operator's fitted hand in the scene (pose and wrist as sent); None without betas."""
    from manyhands.hand.kinematics import forward_kinematics

    betas = episode.metadata.betas
    if betas is None or "pose" not in episode.steps:
        return None
    return forward_kinematics(betas, episode["pose"], episode["wrist_pos"], episode["wrist_rot"])


# ----------------------------------------------------------------- translations


def _read_report(directory: Path) -> tuple[dict[str, str], Path]:
    """The datasets a ``manyhands translate --out`` folder lists, and their Minari root."""
    if not directory.is_dir():
        raise UserError(f"--translated {directory} is not a folder (give a manyhands translate --out folder)")
    report = directory / "report.json"
    try:
        summary = json.loads(report.read_text())
    except FileNotFoundError:
        raise UserError(f"--translated {directory} holds no report.json: not a manyhands translate --out folder") \
            from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{report} is not a readable translation report ({exc})") from exc
    datasets = summary.get("datasets") if isinstance(summary, dict) else None
    if not isinstance(datasets, dict) or not all(isinstance(v, str) for v in datasets.values()):
        raise UserError(f"{report} has no 'datasets' mapping (a translation run with --no-datasets?)")
    root = directory / "minari"
    if not root.is_dir() and isinstance(summary.get("minari_datasets_path"), str):
        root = Path(summary["minari_datasets_path"])  # written elsewhere (MINARI_DATASETS_PATH)
    if not root.is_dir():
        raise UserError(f"{report}: its datasets folder {root} is missing")
    return datasets, root


def _same_episode(source: str, episode: Path) -> bool:
    """Whether a demo's recorded source file is ``episode``: the same file, or, moved since, the same name."""
    path = Path(source)
    if path.is_file():
        return path.resolve() == episode.resolve()
    return path.name == episode.name


def find_translations(directory: str | Path, episode: Episode) -> list[Translation]:
    """The episode's translated demos in a ``manyhands translate --out`` folder, each replayed; UserError if none."""
    from manyhands.data.minari_export import episode_metadata, load_dataset
    from manyhands.retarget.episode_keypoints import task_kwargs

    directory = Path(directory)
    datasets, root = _read_report(directory)
    meta = episode.metadata
    kwargs = task_kwargs(meta.env_kwargs)
    seed = -1 if meta.seed is None else int(meta.seed)
    found = []
    for key, dataset in sorted(datasets.items()):
        task, obj, hand = (key.split("|") + ["", "", ""])[:3]
        if task != meta.task or obj != str(kwargs.get("object") or "-"):
            continue
        try:
            data = load_dataset(dataset, root)
        except Exception as exc:  # Minari raises many kinds for a missing or broken dataset
            raise UserError(f"{root}: cannot read the Minari dataset {dataset} ({type(exc).__name__}: {exc})") \
                from exc
        for index in data.episode_indices:
            demo = episode_metadata(data, int(index))
            if _same_episode(str(demo.get("source_episode", "")), episode.path) and \
                    int(demo.get("source_seed", -2)) == seed:
                stored = next(data.iterate_episodes([int(index)]))
                found.append(replay_translation(hand, dataset, meta.task, kwargs, meta.seed, stored, demo))
    if not found:
        raise UserError(f"--translated {directory}: no translated demo of {episode.path.name} "
                        f"(datasets for {meta.task}: {len([k for k in datasets if k.startswith(meta.task)])})")
    return found


def replay_translation(hand: str, dataset: str, task: str, kwargs: dict[str, Any], seed: int | None,
                       stored, metadata: dict[str, Any]) -> Translation:
    """Step a stored translated demo's actions open loop in its hand's env, as the translation's replay check did."""
    from manyhands.retarget.translate import target_env

    env, robot = target_env(task, kwargs, hand)
    raw = env.unwrapped
    env.reset(seed=seed)
    poses, qpos, rewards = [_poses(raw.data)], [raw.data.qpos[robot.qpos_ids].copy()], [np.nan]
    raw_success = False
    for action in np.asarray(stored.actions):
        _, reward, terminated, truncated, info = env.step(action)
        raw_success = bool(info.get("success", False))
        poses.append(_poses(raw.data))
        qpos.append(raw.data.qpos[robot.qpos_ids].copy())
        rewards.append(float(reward))
        if terminated or truncated:
            break
    n = len(poses)
    # Stored rows beyond this replay's are cut, missing ones NaN (a replay that did not end as stored).
    infos = {k: _fit(v, n) for k, v in stored.infos.items()}
    reference = infos.get("reference_qpos", np.full((n, len(robot.qpos_ids)), np.nan))
    diff = np.asarray(qpos) - reference
    n_root = len(raw.hand.root_joints)
    scalars = {name: infos[name] for name in ("success", "stage1", "stage2", "unstable") if name in infos}
    scalars["reward"] = np.asarray(rewards)
    scalars["root_position_error_mm"] = 1000.0 * np.linalg.norm(diff[:, :3], axis=1)
    if diff.shape[1] > n_root:
        scalars["finger_joint_error_rms_rad"] = np.sqrt(np.mean(diff[:, n_root:] ** 2, axis=1))
    # Per demo only: the translation keeps the mean and max keypoint error, not one per frame.
    for name in ("mean_keypoint_error_mm", "max_keypoint_error_mm"):
        if name in metadata:
            scalars[name] = np.full(n, float(metadata[name]))
    stored_success = np.asarray(stored.infos["success"]) if "success" in stored.infos else None
    reproduced = stored_success is not None and len(stored_success) == n and \
        bool(stored_success[-1]) == bool(raw_success)
    motion = SceneMotion(raw.model, np.stack([p for p, _ in poses]), np.stack([q for _, q in poses]))
    return Translation(hand, dataset, motion, scalars, metadata, reproduced)


def _fit(values, n: int) -> np.ndarray:
    """``values`` (rows first) as float, cut or NaN-padded to ``n`` rows."""
    values = np.asarray(values, dtype=float)
    out = np.full((n,) + values.shape[1:], np.nan)
    out[: min(n, len(values))] = values[:n]
    return out


# ----------------------------------------------------------------- logging


def _entity(name: str, fallback: str) -> str:
    return rr.escape_entity_path_part(name or fallback)


def _rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    """A geom's colour as MuJoCo draws it: its material's when it has one."""
    rgba = model.mat_rgba[model.geom_matid[g]] if model.geom_matid[g] >= 0 else model.geom_rgba[g]
    return np.clip(np.round(255 * rgba), 0, 255).astype(np.uint8)


def _visible_geoms(model: mujoco.MjModel) -> np.ndarray:
    """Geoms MuJoCo's viewer shows by default: groups 0-2, not fully transparent."""
    rgba_alpha = np.where(model.geom_matid >= 0, model.mat_rgba[model.geom_matid, 3], model.geom_rgba[:, 3])
    return np.flatnonzero((model.geom_group < 3) & (rgba_alpha > 0))


def _xyzw(wxyz: np.ndarray) -> np.ndarray:
    return np.asarray(wxyz)[..., [1, 2, 3, 0]]


def _mesh(model: mujoco.MjModel, geoms: list[int]) -> rr.Mesh3D:
    """The mesh geoms of one body as one Mesh3D in the body's frame, with vertex normals and colours."""
    verts, faces, colors, offset = [], [], [], 0
    for g in geoms:
        m = model.geom_dataid[g]
        v = model.mesh_vert[model.mesh_vertadr[m]: model.mesh_vertadr[m] + model.mesh_vertnum[m]]
        f = model.mesh_face[model.mesh_faceadr[m]: model.mesh_faceadr[m] + model.mesh_facenum[m]]
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[g])
        verts.append(v @ rot.reshape(3, 3).T + model.geom_pos[g])
        faces.append(f + offset)
        colors.append(np.tile(_rgba(model, g), (len(v), 1)))
        offset += len(v)
    vertices, triangles = np.concatenate(verts), np.concatenate(faces)
    # Area-weighted vertex normals: MuJoCo's normals are per face corner, Mesh3D's per vertex.
    face_normals = np.cross(vertices[triangles[:, 1]] - vertices[triangles[:, 0]],
                            vertices[triangles[:, 2]] - vertices[triangles[:, 0]])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, triangles[:, k], face_normals)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles, vertex_normals=normals,
                     vertex_colors=np.concatenate(colors))


def _shapes(model: mujoco.MjModel, geoms: list[int]) -> dict[str, Any]:
    """The primitive and mesh geoms of one body as Rerun archetypes in the body's frame, one per kind."""
    kinds: dict[str, dict[str, list]] = {}
    meshes = []
    t = mujoco.mjtGeom
    for g in geoms:
        kind, size, pos, quat = int(model.geom_type[g]), model.geom_size[g], model.geom_pos[g], model.geom_quat[g]
        if kind == t.mjGEOM_MESH:
            meshes.append(g)
            continue
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat)
        entry = {"color": _rgba(model, g), "quat": _xyzw(quat)}
        if kind in (t.mjGEOM_BOX, t.mjGEOM_PLANE):
            half = size.copy() if kind == t.mjGEOM_BOX else np.array(
                [size[0] or PLANE_HALF_SIZE, size[1] or PLANE_HALF_SIZE, 1e-3])
            entry.update(name="boxes", half=half, at=pos)
        elif kind in (t.mjGEOM_SPHERE, t.mjGEOM_ELLIPSOID):
            entry.update(name="ellipsoids", half=np.full(3, size[0]) if kind == t.mjGEOM_SPHERE else size.copy(),
                         at=pos)
        elif kind == t.mjGEOM_CAPSULE:
            # Rerun's capsule runs from its origin along +z; MuJoCo's is centred on the geom.
            entry.update(name="capsules", radius=size[0], length=2 * size[1],
                         at=pos - rot.reshape(3, 3)[:, 2] * size[1])
        elif kind == t.mjGEOM_CYLINDER:
            entry.update(name="cylinders", radius=size[0], length=2 * size[1], at=pos)
        else:
            continue  # height fields and SDFs: nothing to draw them with
        rows = kinds.setdefault(entry.pop("name"), {})
        for key, value in entry.items():
            rows.setdefault(key, []).append(value)
    out: dict[str, Any] = {}
    for name, rows in kinds.items():
        common = {"quaternions": rows["quat"], "colors": rows["color"]}
        if name == "boxes":
            out[name] = rr.Boxes3D(half_sizes=rows["half"], centers=rows["at"], fill_mode="solid", **common)
        elif name == "ellipsoids":
            out[name] = rr.Ellipsoids3D(half_sizes=rows["half"], centers=rows["at"], fill_mode="solid", **common)
        elif name == "capsules":
            out[name] = rr.Capsules3D(lengths=rows["length"], radii=rows["radius"], translations=rows["at"],
                                      fill_mode="solid", **common)
        else:
            out[name] = rr.Cylinders3D(lengths=rows["length"], radii=rows["radius"], centers=rows["at"],
                                       fill_mode="solid", **common)
    if meshes:
        out["mesh"] = _mesh(model, meshes)
    return out


def _columns(rec: rr.RecordingStream, path: str, frames: np.ndarray, dt: float, columns) -> None:
    rec.send_columns(path, indexes=[rr.TimeColumn(FRAME, sequence=frames),
                                    rr.TimeColumn(CLOCK, duration=frames * dt)], columns=columns)


def log_motion(rec: rr.RecordingStream, root: str, motion: SceneMotion, dt: float) -> int:
    """Log a scene under ``root``: static shapes per body, and its poses (static where a body never moves)."""
    model = motion.model
    by_body: dict[int, list[int]] = {}
    for g in _visible_geoms(model):
        by_body.setdefault(int(model.geom_bodyid[g]), []).append(int(g))
    frames = np.arange(motion.n_frames)
    entities = 0
    for body, geoms in sorted(by_body.items()):
        path = f"{root}/bodies/{_entity(model.body(body).name, f'body_{body}')}"
        for name, archetype in _shapes(model, geoms).items():
            rec.log(f"{path}/{name}", archetype, static=True)
            entities += 1
        pos, quat = motion.pos[:, body], _xyzw(motion.quat[:, body])
        if np.ptp(pos, axis=0).max() < 1e-9 and np.ptp(quat, axis=0).max() < 1e-9:
            rec.log(path, rr.Transform3D(translation=pos[0], quaternion=quat[0]), static=True)
        else:
            _columns(rec, path, frames, dt, rr.Transform3D.columns(translation=pos, quaternion=quat))
        entities += 1
    return entities


def _landmark_colors() -> np.ndarray:
    return np.stack([WRIST_COLOR] + [FINGER_COLORS[(i - 1) // 4] for i in range(1, len(LANDMARK_NAMES))])


def log_landmarks(rec: rr.RecordingStream, path: str, points: np.ndarray, frames: np.ndarray, dt: float,
                  radius: float = 0.004, image: bool = False) -> int:
    """Log 21 landmarks per frame (T, 21, 2 | 3) as points plus the bones as line strips; frames with NaN are empty."""
    points = np.asarray(points, dtype=float)
    seen = np.isfinite(points).all(axis=(1, 2))
    shown = points[seen]
    counts = np.where(seen, points.shape[1], 0)
    colors = _landmark_colors()
    bone_colors = colors[[child for _, child in BONES]]
    strips = [shown[t][[parent, child]] for t in range(len(shown)) for parent, child in BONES]
    points_type, strips_type = (rr.Points2D, rr.LineStrips2D) if image else (rr.Points3D, rr.LineStrips3D)
    # Colours and sizes once (static); the positions per frame.
    rec.log(f"{path}/points", points_type.from_fields(colors=colors, radii=radius), static=True)
    rec.log(f"{path}/bones", strips_type.from_fields(colors=bone_colors, radii=radius / 3), static=True)
    _columns(rec, f"{path}/points", frames, dt,
             points_type.columns(positions=shown.reshape(-1, points.shape[2])).partition(counts))
    _columns(rec, f"{path}/bones", frames, dt,
             strips_type.columns(strips=strips).partition(np.where(seen, len(BONES), 0)))
    return 2


def log_scalars(rec: rr.RecordingStream, root: str, scalars: dict[str, np.ndarray], frames: np.ndarray,
                dt: float) -> int:
    """Log each named series (one value per frame, NaN: none) under ``root/<name>``."""
    for name, values in scalars.items():
        values = np.asarray(values, dtype=float)
        keep = np.isfinite(values)
        _columns(rec, f"{root}/{_entity(name, 'value')}", frames[keep], dt, rr.Scalars.columns(scalars=values[keep]))
    return len(scalars)


def camera_fields(episode: Episode) -> list[str]:
    """Step fields that hold camera frames: uint8 (T, H, W) or (T, H, W, 3 | 4)."""
    return [name for name, a in episode.steps.items()
            if a.dtype == np.uint8 and (a.ndim == 3 or (a.ndim == 4 and a.shape[-1] in (3, 4)))]


def episode_scalars(episode: Episode, motion: SceneMotion | None, targets: np.ndarray | None) -> dict[str, np.ndarray]:
    """The episode's per-step numbers (every scalar field but time), and the target-to-simulated keypoint error."""
    scalars = {name: np.asarray(a, dtype=float) for name, a in episode.steps.items()
               if name != "time" and a.ndim == 1 and a.dtype.kind in "biuf"}
    if targets is not None and motion is not None and motion.landmarks is not None:
        error = np.linalg.norm(motion.landmarks[1:] - targets, axis=2)
        scalars["keypoint_error_mm"] = 1000.0 * error.mean(axis=1)
    return scalars


def _info_text(episode: Episode, translations: list[Translation]) -> str:
    meta = episode.metadata
    lines = [f"# {episode.path.name}", "", f"- task: {meta.task} {json.dumps(meta.env_kwargs)}",
             f"- seed: {meta.seed}, steps: {episode.n_steps}, control step: {meta.timestep} s",
             f"- success: {episode.success}, final info: {json.dumps(episode.final_info)}"]
    for tr in translations:
        summary = {k: tr.metadata[k] for k in ("replay_success", "mean_keypoint_error_mm", "max_keypoint_error_mm",
                                               "action_saturation") if k in tr.metadata}
        note = "" if tr.reproduced else " (this replay did not end as the stored one)"
        lines.append(f"- translated to {tr.hand} ({tr.dataset}): {json.dumps(summary)}{note}")
    return "\n".join(lines) + "\n"


def _scene_width(motion: SceneMotion) -> float:
    """The scene's extent along y at frame 0 (m): its visible non-plane geoms' bounding boxes."""
    model = motion.model
    geoms = [g for g in _visible_geoms(model) if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE]
    if not geoms:
        return 0.5
    low, high = np.inf, -np.inf
    for g in geoms:
        body_rot, geom_rot = np.zeros(9), np.zeros(9)
        mujoco.mju_quat2Mat(body_rot, motion.quat[0, model.geom_bodyid[g]])
        mujoco.mju_quat2Mat(geom_rot, model.geom_quat[g])
        body_rot, geom_rot = body_rot.reshape(3, 3), geom_rot.reshape(3, 3)
        centre, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]  # in the geom's frame
        world = body_rot @ geom_rot
        y = (motion.pos[0, model.geom_bodyid[g]] + body_rot @ (model.geom_pos[g] + geom_rot @ centre))[1]
        reach = float(np.abs(world[1]) @ half)
        low, high = min(low, y - reach), max(high, y + reach)
    return float(high - low)


def log_episode(episode_path: str | Path, target: str | Path, translated: str | Path | None = None) -> RerunSummary:
    """Read an episode (and, from a ``manyhands translate --out`` folder, its demos) and log it into ``target``."""
    start = time.perf_counter()
    episode = read_episode(episode_path)
    translations = find_translations(translated, episode) if translated is not None else []
    summary = write_rrd(episode, target, translations)
    summary.seconds = time.perf_counter() - start
    return summary


def write_rrd(episode: Episode, target: str | Path, translations: list[Translation] | None = None,
              env=None) -> RerunSummary:
    """Log ``episode`` (and its replayed translations) into the new .rrd ``target``, whole or not at all."""
    start = time.perf_counter()
    target = Path(target)
    translations = translations or []
    env = env if env is not None else rebuild_recorded_scene(episode)
    motion = source_motion(episode, env)
    dt = float(episode.metadata.timestep or env.control_dt)
    cameras = camera_fields(episode)
    with atomic_output(target, overwrite=False) as tmp:
        rec = rr.RecordingStream("manyhands")
        rec.save(tmp)
        try:
            entities = _log_all(rec, episode, motion, translations, cameras, dt)
        finally:
            rec.disconnect()  # flushes and closes the file: complete before it takes its final name
    return RerunSummary(target, motion.n_frames, entities, [tr.hand for tr in translations], cameras,
                        time.perf_counter() - start, target.stat().st_size)


def _log_all(rec: rr.RecordingStream, episode: Episode, motion: SceneMotion, translations: list[Translation],
             cameras: list[str], dt: float) -> int:
    """Everything of the module docstring's layout; returns the number of entities logged."""
    steps = np.arange(1, episode.n_steps + 1)  # row t is the state after step t + 1
    targets = target_landmarks(episode)
    rec.send_recording_name(episode.path.name)
    rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # MuJoCo's world: z up
    rec.log("info", rr.TextDocument(_info_text(episode, translations), media_type="text/markdown"), static=True)
    entities = 1 + log_motion(rec, "scene", motion, dt)
    if motion.landmarks is not None:
        entities += log_landmarks(rec, "scene/landmarks", motion.landmarks, np.arange(motion.n_frames), dt)
    if targets is not None:
        entities += log_landmarks(rec, "scene/target", targets, steps, dt, radius=0.003)
    if "landmarks_world" in episode.steps:
        # MediaPipe world landmarks are in the camera's axes (x right, y down, z forward): half a
        # turn about x gives a camera looking straight down (the scripted operator's) the scene's axes.
        rec.log("operator", rr.Transform3D(translation=OPERATOR_OFFSET, quaternion=[1.0, 0.0, 0.0, 0.0]),
                static=True)
        entities += log_landmarks(rec, "operator/landmarks", episode["landmarks_world"], steps, dt)
    for name in cameras:
        path = f"camera/{_entity(name, 'image')}"
        for t, image in zip(steps, episode[name]):
            rec.set_time(FRAME, sequence=int(t))
            rec.set_time(CLOCK, duration=float(t * dt))
            rec.log(path, rr.Image(image))
        entities += 1
        if "landmarks_image" in episode.steps:
            entities += log_landmarks(rec, f"{path}/landmarks", episode["landmarks_image"][..., :2], steps, dt,
                                      radius=2.0, image=True)
    entities += log_scalars(rec, "plots/episode", episode_scalars(episode, motion, targets), steps, dt)
    offset = _scene_width(motion) + SCENE_GAP
    for k, tr in enumerate(translations, start=1):
        root = f"translated/{_entity(tr.hand, 'hand')}"
        rec.log(root, rr.Transform3D(translation=[0.0, k * offset, 0.0]), static=True)
        entities += log_motion(rec, root, tr.motion, dt)
        entities += log_scalars(rec, f"plots/translated/{_entity(tr.hand, 'hand')}", tr.scalars,
                                np.arange(tr.motion.n_frames), dt)
    return entities
