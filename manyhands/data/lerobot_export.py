"""Translated demos (``manyhands translate --out``) as one LeRobotDataset v3.0 of one hand.

Per frame t of an episode (T frames for its T actions; with ``fps`` below the
control rate, every k-th step):

* ``observation.state``: the robot's joint positions (root joints, then fingers);
* ``observation.environment_state``: the object's true pose, position (m) and
  quaternion (w, x, y, z), from the simulator;
* ``observation.vector``: the task env's whole observation, as gymnasium gives it
  (what ``manyhands train`` learns from);
* ``action``: the normalized env action of step t;
* ``next.reward``, ``next.success``, ``next.done``: what step t gave;
* ``operator.landmarks_world`` / ``operator.landmarks_image``: the operator's raw
  MediaPipe landmarks (21 x 3, flattened; NaN: no hand seen) that step t of the
  source recording was computed from, and ``operator.hand_shape``: the operator's
  shape parameters (``HandShape.betas``), so the episode can be retargeted to
  another hand later;
* ``observation.images.NAME``: the scene rendered from camera NAME.

The videos are re-rendered from the simulator: each episode's actions are replayed
from its reset seed (as the translation's replay check did) and the states drawn;
a replay that does not reproduce the stored observations is refused, so the
frames show what the numbers say. Cameras are the task scene's (``operator``,
``side``, ``top``), ``front`` (= ``operator``: the table seen from where the
operator stands) and ``wrist`` (a camera fixed to the hand's root body, under the
wrist on its palm side, looking past the fingers). ``meta/manyhands.json`` keeps
what LeRobot's files have no place for: per episode the env id and kwargs, reset
seed, source episode and translation metadata.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from manyhands.data.lerobot_format import Feature, LeRobotWriter
from manyhands.errors import UserError

MANYHANDS_META = "meta/manyhands.json"
CAMERA_ALIASES = {"front": "operator"}
WRIST_CAMERA = "wrist"
# The wrist camera in the hand's root frame (x distal, y to the thumb, z out of the back
# of the hand): 5 cm behind the wrist on its palm side, 6 cm below it, aimed past the
# fingertips, so it sees the fingers close on the object (above the wrist the back of the
# hand fills the picture).
WRIST_CAMERA_POS = (-0.05, 0.0, -0.06)
WRIST_CAMERA_TARGET = (0.15, 0.0, -0.10)
WRIST_CAMERA_FOVY = 70.0
# A stored observation and its replay agree to float32 rounding, the same build of MuJoCo given.
REPLAY_TOLERANCE = 1e-4
TASK_TEXT = {
    "manyhands/Relocate-v0": "pick up the {object} and move it to the target",
    "manyhands/FlipMug-v0": "flip the mug upright",
    "manyhands/OpenDoor-v0": "open the door",
}
LANDMARK_AXES = ("x", "y", "z")


@dataclass(frozen=True)
class ExportOptions:
    """What ``export_lerobot`` writes besides the demos themselves."""

    hand: str  # the translated hand whose demos are exported
    cameras: tuple[str, ...] = ("front",)  # camera names (see the module docstring); () for no videos
    fps: int | None = None  # frames per second: the control rate (None) or a whole divisor of it
    width: int = 256  # video size, px
    height: int = 256
    dataset: str | None = None  # one Minari dataset id of the folder (default: all of the hand's)


@dataclass
class ExportReport:
    """What an export wrote."""

    out: Path
    datasets: list[str]
    episodes: int
    frames: int
    fps: int
    cameras: dict[str, str]  # feature key -> scene camera
    seconds: float
    episode_seconds: list[float] = field(default_factory=list)
    bytes: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {"out": str(self.out), "datasets": self.datasets, "episodes": self.episodes, "frames": self.frames,
                "fps": self.fps, "cameras": self.cameras, "seconds": self.seconds,
                "seconds_per_episode": self.seconds / max(1, self.episodes), "bytes": self.bytes,
                "bytes_per_episode": self.bytes // max(1, self.episodes)}


# ----------------------------------------------------------------- inputs


def camera_plan(names: tuple[str, ...], scene_cameras: tuple[str, ...]) -> dict[str, str]:
    """Feature key per asked camera -> the scene camera that renders it; UserError naming the choices."""
    known = tuple(scene_cameras) + tuple(CAMERA_ALIASES) + (WRIST_CAMERA,)
    plan: dict[str, str] = {}
    for name in names:
        if name not in known:
            raise UserError(f"unknown camera {name!r}; choose from {', '.join(known)}")
        key, camera = f"observation.images.{name}", CAMERA_ALIASES.get(name, name)
        if camera in plan.values():
            raise UserError(f"camera {name!r} is given twice (front is the operator camera)")
        plan[key] = camera
    return plan


def frame_stride(control_hz: float, fps: int | None) -> tuple[int, int]:
    """(fps, every how many control steps a frame is kept) for a dataset at ``fps``."""
    rate = round(control_hz)
    if abs(control_hz - rate) > 1e-6:
        raise UserError(f"the demos' control rate {control_hz:g} Hz is not a whole number of frames per second")
    if fps is None:
        return rate, 1
    divisors = [d for d in range(rate, 0, -1) if rate % d == 0]
    if isinstance(fps, bool) or not isinstance(fps, int) or fps not in divisors:
        raise UserError(f"--fps must divide the demos' {rate} Hz control rate (a frame every k steps): "
                        f"one of {', '.join(map(str, divisors))}; got {fps}")
    return fps, rate // fps


@dataclass
class _Source:
    """One Minari dataset of the hand: its id and the loaded dataset."""

    dataset_id: str
    data: Any
    task: str
    env_kwargs: dict[str, Any]


def find_datasets(translated_dir: Path, hand: str, dataset_id: str | None = None) -> list[_Source]:
    """The Minari datasets of ``hand`` in a ``manyhands translate`` output folder (UserError if none)."""
    import minari

    from manyhands.data.minari_export import datasets_root, load_dataset
    from manyhands.robots.registry import list_hands

    translated_dir = Path(translated_dir)
    if not translated_dir.is_dir():
        raise UserError(f"{translated_dir}: no such folder (give the --out folder of manyhands translate)")
    if hand not in list_hands():
        raise UserError(f"unknown hand {hand!r}; registered: {', '.join(list_hands())}")
    root = translated_dir / "minari"
    if not root.is_dir():
        raise UserError(f"{translated_dir} has no minari/ folder: give the --out folder of manyhands translate")
    with datasets_root(root):
        ids = sorted(minari.list_local_datasets())
    sources = []
    for name in ids:
        data = load_dataset(name, root)
        spec = data.spec.env_spec
        if spec is None or spec.kwargs.get("hand") != hand or (dataset_id and name != dataset_id):
            continue
        kwargs = {k: v for k, v in spec.kwargs.items() if k != "hand"}
        sources.append(_Source(name, data, spec.id, kwargs))
    if dataset_id and not sources:
        raise UserError(f"{translated_dir}: no dataset {dataset_id!r} of hand {hand!r} (there: {', '.join(ids) or 'none'})")
    if not sources:
        raise UserError(f"{translated_dir}: no translated episodes for hand {hand!r} "
                        f"(datasets there: {', '.join(ids) or 'none'})")
    tasks = sorted({s.task for s in sources})
    if len(tasks) > 1:
        raise UserError(f"{translated_dir}: hand {hand!r} has datasets of several tasks ({', '.join(tasks)}), whose "
                        f"observations differ; pick one with --dataset ({', '.join(s.dataset_id for s in sources)})")
    return sources


def task_text(task: str, env_kwargs: dict[str, Any]) -> str:
    """The natural-language task string of a (task, kwargs) cell."""
    template = TASK_TEXT.get(task, task)
    return template.format(object=str(env_kwargs.get("object") or "object").replace("_", " "))


def check_out(out: Path) -> None:
    """Refuse an ``--out`` that is a file or a folder with anything in it."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is an existing file; give a new folder")
    if out.is_dir() and any(out.iterdir()):
        raise UserError(f"--out {out} exists and is not empty; a dataset is never written over another")


# ----------------------------------------------------------------- the scene


class SceneCamera:
    """Renders an env's simulator state from the asked cameras, the wrist camera added to a copy of its scene."""

    def __init__(self, raw, plan: dict[str, str], width: int, height: int) -> None:
        import mujoco

        from manyhands.robots.base import ROOT_BODY
        from manyhands.sim.env import RENDER_QUALITY
        from manyhands.sim.rendering import check_image_size, offscreen_renderer
        from manyhands.sim.scene import look_at_quat

        check_image_size(width, height)
        spec = raw.spec_scene.copy()
        if WRIST_CAMERA in plan.values():
            spec.body(ROOT_BODY).add_camera(name=WRIST_CAMERA, pos=list(WRIST_CAMERA_POS),
                                            quat=look_at_quat(WRIST_CAMERA_POS, WRIST_CAMERA_TARGET, (0, 0, 1)),
                                            fovy=WRIST_CAMERA_FOVY)
        spec.visual.global_.offwidth = max(width, spec.visual.global_.offwidth)
        spec.visual.global_.offheight = max(height, spec.visual.global_.offheight)
        self.model = spec.compile()
        # The env's own render settings ("fast"), so the videos look as the env renders.
        self.model.vis.quality.shadowsize, self.model.vis.quality.offsamples = RENDER_QUALITY["fast"]
        self.data = mujoco.MjData(self.model)
        self.plan = plan
        self.source_model = raw.model
        self.state_spec = int(mujoco.mjtState.mjSTATE_INTEGRATION)
        self.state = np.zeros(mujoco.mj_stateSize(raw.model, self.state_spec))
        if mujoco.mj_stateSize(self.model, self.state_spec) != self.state.size:
            raise RuntimeError("the render copy of the scene has another state size than the env's")
        self.renderer = offscreen_renderer(self.model, height, width) if plan else None

    def render(self, source_data) -> dict[str, np.ndarray]:
        """The images of every planned camera at ``source_data``'s state."""
        import mujoco

        if self.renderer is None:
            return {}
        mujoco.mj_getState(self.source_model, source_data, self.state, self.state_spec)
        mujoco.mj_setState(self.model, self.data, self.state, self.state_spec)
        mujoco.mj_forward(self.model, self.data)
        images = {}
        for key, camera in self.plan.items():
            self.renderer.update_scene(self.data, camera=camera)
            images[key] = self.renderer.render().copy()
        return images

    def close(self) -> None:
        """Free the GL context."""
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


def _features(raw, plan: dict[str, str], width: int, height: int, n_shape: int) -> dict[str, Feature]:
    """The dataset's features for an env (names from its joints, actuators and observation layout)."""
    hand = raw.hand
    joints = tuple(hand.root_joints) + tuple(hand.all_finger_joints)
    fingers = tuple(raw.model.actuator(int(i)).name for i in raw.finger_actuator_ids)
    twist = ("palm_vx", "palm_vy", "palm_vz", "palm_wx", "palm_wy", "palm_wz")
    n_obs = int(np.prod(raw.observation_space.shape))
    obs_names = [""] * n_obs
    for part, sl in raw.observation_layout.items():
        for k, i in enumerate(range(*sl.indices(n_obs))):
            obs_names[i] = f"{part}.{joints[k]}" if part == "robot_qpos" else f"{part}.{k}"
    from manyhands.hand.skeleton import LANDMARK_NAMES

    landmark_names = tuple(f"{name}.{axis}" for name in LANDMARK_NAMES for axis in LANDMARK_AXES)
    features = {
        "observation.state": Feature("float32", (len(joints),), joints),
        "observation.environment_state": Feature("float32", (7,), ("x", "y", "z", "qw", "qx", "qy", "qz")),
        "observation.vector": Feature("float32", (n_obs,), tuple(obs_names)),
        "action": Feature("float32", (len(twist) + len(fingers),), twist + fingers),
        "next.reward": Feature("float32", (1,)),
        "next.success": Feature("bool", (1,)),
        "next.done": Feature("bool", (1,)),
        "operator.landmarks_world": Feature("float32", (len(landmark_names),), landmark_names),
        "operator.landmarks_image": Feature("float32", (len(landmark_names),), landmark_names),
        "operator.hand_shape": Feature("float32", (n_shape,), tuple(f"beta_{i}" for i in range(n_shape))),
    }
    for key in plan:
        features[key] = Feature("video", (height, width, 3))
    return features


# ----------------------------------------------------------------- one episode


def _operator_source(path: str, n_actions: int, what: str) -> dict[str, np.ndarray]:
    """The source recording's landmarks (T, 63) and hand shape of a translated episode."""
    from manyhands.data.recording import read_episode

    if not Path(path).is_file():
        raise UserError(f"{what}: its source episode {path} is missing (the operator's landmarks and hand shape "
                        "come from it)")
    episode = read_episode(path)
    if episode.n_steps != n_actions:
        raise UserError(f"{what}: its source episode {path} has {episode.n_steps} steps for {n_actions} actions")
    from manyhands.hand.shape import N_SHAPE

    betas = episode.metadata.betas if episode.metadata.betas is not None else np.full(N_SHAPE, np.nan)
    return {
        "operator.landmarks_world": episode["landmarks_world"].reshape(n_actions, -1),
        "operator.landmarks_image": episode["landmarks_image"].reshape(n_actions, -1),
        "operator.hand_shape": np.tile(np.asarray(betas, dtype=float), (n_actions, 1)),
    }


def _replay_episode(env, camera: SceneCamera, writer: LeRobotWriter, episode, seed: int | None, stride: int,
                    what: str) -> dict[str, np.ndarray]:
    """Replay one Minari episode, render its kept frames into ``writer``; returns its numeric columns."""
    raw = env.unwrapped
    actions = np.asarray(episode.actions, dtype=np.float32)
    stored = np.asarray(episode.observations, dtype=np.float32)
    n = len(actions)
    layout = raw.observation_layout
    obs, _ = env.reset(seed=seed)
    rows: dict[str, list] = {"observation.state": [], "observation.environment_state": [], "observation.vector": []}
    for t in range(n):
        if not np.allclose(obs, stored[t], atol=REPLAY_TOLERANCE, rtol=REPLAY_TOLERANCE):
            raise UserError(f"{what}: replaying its actions leaves the stored observations at step {t} "
                            "(written by another build of manyhands or MuJoCo?); its frames cannot be rendered")
        if t % stride == 0:
            pos, quat = raw.object_pose()
            rows["observation.state"].append(obs[layout["robot_qpos"]])
            rows["observation.environment_state"].append(np.r_[pos, quat])
            rows["observation.vector"].append(obs)
            for key, image in camera.render(raw.data).items():
                writer.add_video_frame(key, image)
        obs, *_ = env.step(actions[t])
    kept = slice(0, n, stride)
    success = np.asarray(episode.infos["success"], dtype=bool)[1:n + 1]
    done = np.zeros(len(range(0, n, stride)), dtype=bool)
    done[-1] = True
    return {**{k: np.stack(v) for k, v in rows.items()}, "action": actions[kept],
            "next.reward": np.asarray(episode.rewards, dtype=np.float32)[kept], "next.success": success[kept],
            "next.done": done}


# ----------------------------------------------------------------- a folder


def export_lerobot(translated_dir: str | Path, out: str | Path, options: ExportOptions,
                   progress: Callable[[int, int], None] | None = None) -> ExportReport:
    """Write the hand's translated demos of ``translated_dir`` as a LeRobotDataset in the new folder ``out``.

    The dataset is written in a staging folder beside ``out`` and moved into place
    whole: a failed or killed export leaves no half dataset under ``out``.
    """
    import gymnasium as gym

    import manyhands  # noqa: F401  (registers the envs)
    from manyhands.data.minari_export import episode_metadata
    from manyhands.hand.shape import N_SHAPE

    start = time.perf_counter()
    out = Path(out)
    check_out(out)
    sources = find_datasets(Path(translated_dir), options.hand, options.dataset)
    first = sources[0]
    env = gym.make(first.task, hand=options.hand, disable_env_checker=True, **first.env_kwargs)
    raw = env.unwrapped
    fps, stride = frame_stride(1.0 / raw.control_dt, options.fps)
    plan = camera_plan(tuple(options.cameras), tuple(raw.model.camera(i).name for i in range(raw.model.ncam)))
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.with_name(f".{out.name}.staging-{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)
    n_episodes = sum(s.data.total_episodes for s in sources)
    writer = None
    camera = None
    episode_seconds: list[float] = []
    records: list[dict[str, Any]] = []
    try:
        features = _features(raw, plan, options.width, options.height, N_SHAPE)
        writer = LeRobotWriter(staging, fps, features, robot_type=f"manyhands_{options.hand}")
        for source in sources:
            if source is not first:
                env.close()
                env = gym.make(source.task, hand=options.hand, disable_env_checker=True, **source.env_kwargs)
                raw = env.unwrapped
            if camera is not None:
                camera.close()
            camera = SceneCamera(raw, plan, options.width, options.height)
            text = task_text(source.task, source.env_kwargs)
            for i, episode in enumerate(source.data.iterate_episodes()):
                t0 = time.perf_counter()
                meta = episode_metadata(source.data, i)
                what = f"{source.dataset_id} episode {i}"
                seed = None if meta.get("source_seed", -1) < 0 else int(meta["source_seed"])
                operator = _operator_source(str(meta.get("source_episode", "")), len(episode.actions), what)
                columns = _replay_episode(env, camera, writer, episode, seed, stride, what)
                columns.update({k: v[::stride] for k, v in operator.items()})
                index = writer.save_episode(columns, text)
                records.append({"episode_index": index, "dataset": source.dataset_id, "dataset_episode": i,
                                "env_id": source.task, "env_kwargs": {**source.env_kwargs, "hand": options.hand},
                                "seed": seed, "stride": stride, "translation": meta})
                episode_seconds.append(time.perf_counter() - t0)
                if progress is not None:
                    progress(len(records), n_episodes)
        writer.finalize()
        _write_meta(staging, {"format": "manyhands/lerobot", "version": 1, "hand": options.hand,
                              "cameras": {k: v for k, v in plan.items()}, "control_hz": round(1.0 / raw.control_dt),
                              "episodes": records})
        os.replace(staging, out)  # an empty --out folder is replaced, a new one created
    except BaseException:
        if writer is not None:
            writer.abort()
        shutil.rmtree(staging, ignore_errors=True)
        raise
    finally:
        if camera is not None:
            camera.close()
        env.close()
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return ExportReport(out, [s.dataset_id for s in sources], len(records), writer.total_frames, fps, plan,
                        time.perf_counter() - start, episode_seconds, size)


def _write_meta(root: Path, meta: dict[str, Any]) -> None:
    """meta/manyhands.json (NaN-free JSON)."""

    def clean(value: Any) -> Any:
        if isinstance(value, float) and not math.isfinite(value):
            return None
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [clean(v) for v in value]
        if isinstance(value, np.generic):
            return clean(value.item())
        return value

    (root / MANYHANDS_META).write_text(json.dumps(clean(meta), indent=2, allow_nan=False) + "\n")
