"""Demonstration translation: customized-hand episodes -> state-action demos of other hands.

Per (episode, hand) -- the unit of work of the process pool:

1. read the episode (a corrupt file fails alone, with its reason, the folder goes on);
2. the customized hand's keypoint tracks (:mod:`manyhands.retarget.episode_keypoints`);
3. keypoint retargeting to the hand (:func:`retarget_source`, the one place that
   talks to the retargeting optimizer);
4. low-pass filter, inverse dynamics and env actions (:mod:`manyhands.retarget.actions`);
5. open-loop replay in the hand's task env from the recorded scene
   (:mod:`manyhands.retarget.replay`): success (judged after a hold at the
   last targets where the task has one, :func:`default_task_replay_holds`),
   tracking error, and the observations / rewards a dataset needs.

:func:`translate_folder` runs those jobs over a folder and several hands and
writes one Minari dataset per (task, object, hand) with
:mod:`manyhands.data.minari_export`. Unfinished (``.partial.h5``) and unreadable
files are skipped and listed in the report; a folder with nothing to translate is
a UserError. Datasets are written in a staging folder and moved into place whole,
so a failed or killed translation never leaves a half-written dataset (nor
removes the previous one).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from manyhands.data.recording import episode_header, list_episodes, read_episode, unfinished_episodes
from manyhands.errors import UserError
from manyhands.retarget.actions import (
    ActionConfig,
    RobotModel,
    TranslatedActions,
    compute_actions,
    tracking_error,
)
from manyhands.retarget.episode_keypoints import SourceTrajectory, extract_source, rebuild_scene, task_kwargs
from manyhands.retarget.replay import ReplayResult, check_hold_seconds, replay_actions

DEFAULT_HANDS: tuple[str, ...] = ("allegro", "svh", "adroit")


def default_retarget_configs() -> dict[str, Any]:
    """Per-hand retargeting settings the replay check asks for; hands not listed use their defaults.

    Left unresolved: scale and palm offset are derived per episode against its
    operator's hand shape (:func:`translate_episode`).

    SVH: its fingers cannot curl as far as a person's (proximal joints stop at
    46 degrees), so with its root pinned to the wrist the curled fingertips end
    short of the operator's and the can slips out; a root slack of 4 cm lets the
    palm move in on the grasp (median shift about 3 cm while holding the can,
    about 1.3 cm on the approach, over 8 soup-can demos). Its long thumb sweeps
    through the can on the approach unless kept 2 cm clear of it. Its two-DoF
    thumb cannot open as far as the operator's, and on the mustard bottle it
    points up beside the bottle or knocks it over; a rotation slack of 0.35 rad
    per angle (weight 0.01 per rad^2) lets the wrist turn so that the thumb goes
    across the bottle's front (replay over 50 demos: mustard 2 % -> 82 %, soup can
    72 % -> 100 %, door 100 % either way; potted meat stays at 0 %).

    Adroit: the same slack. Its thumb cannot open as far from the palm as the
    operator's does before a grasp (on the potted-meat approach its tip stays
    2.5-4 cm short of the target, up to 1 cm above the box's top face), so with the
    palm pinned it closes onto the top of the box instead of its side, and the
    box drops as the lift starts; with the slack the palm moves so that the thumb
    comes down beside the box (potted-meat replay 20 % -> 100 % over 10 demos).
    """
    from manyhands.retarget.config import RetargetConfig

    return {
        "svh": RetargetConfig(hand="svh", root_slack=0.04, root_slack_weight=0.3, clearance=0.02,
                              root_rotation_slack=0.35, root_rotation_slack_weight=0.01),
        "adroit": RetargetConfig(hand="adroit", root_slack=0.04, root_slack_weight=0.3),
    }


def default_task_retarget_configs() -> dict[str, dict[str, Any]]:
    """Per task, hand configs that replace :func:`default_retarget_configs`' for that task's episodes.

    Flip mug, SVH: no root slack, nor rotation slack (flip replay 2 of 10 demos with
    the turn, 6 without). The slack is for wrapping grasps (fingers that cannot
    curl as far reach the object with the palm); in the flip two straight
    fingers go into the mug's mouth while the ring and little fingers are curled
    out of the way, and the slack moved the palm by up to 2.5 cm to chase those
    curled fingers, pulling the index and middle tips out of the mouth (SVH flip
    replay 2 % with the slack; see docs/translate/README.md).

    Flip mug, Allegro and Adroit: root slack and the contact term at weight 20.
    The keypoint targets, scaled about the palm, do not put the fingertips where
    the operator's touched the mug: the Allegro's (scale 1.38) go 3-4 cm deeper
    into it, the Adroit's stay up to 1 cm shallower and off the inner wall the
    operator pressed. The mug then hangs on the fingers tilted further from
    upright than the operator's did and is carried off as the hand withdraws,
    instead of sliding off onto its bottom. On contact frames the contact rows
    pull the fingertips onto the points the operator touched (unscaled), moved by
    how far the operator's finger targets pressed past them, and the slack lets
    the palm move so that they can get there (replay over 50 demos: Allegro 20 % ->
    58 % with the touched points, 64 % with the press; Adroit 10 % -> 44 % -> 54 %;
    slack or contact alone does less).

    Flip mug, xArm6 + Allegro: the wrist-pose rows at weight 1 instead of 10 (a
    fingertip weighs 1), so the palm may move towards the fingertips' targets as the
    flying Allegro's root slack lets it (replay over 50 flip demos from Flip's own
    arm base: 13 of 50 at 10, 33 of 50 at 1; docs/sim2real/training.md#demos).
    """
    from manyhands.retarget.config import RetargetConfig, RootConfig

    contact_grasp = {"root_slack": 0.04, "root_slack_weight": 0.3, "contact_weight": 20.0}
    return {"manyhands/FlipMug-v0": {
        "svh": RetargetConfig(hand="svh", clearance=0.02),
        "allegro": RetargetConfig(hand="allegro", **contact_grasp),
        "adroit": RetargetConfig(hand="adroit", **contact_grasp),
        "xarm6_allegro": RetargetConfig(hand="xarm6_allegro", root=RootConfig(arm_pose_weight=1.0)),
    }}


def default_task_replay_holds() -> dict[str, float]:
    """Per task, seconds the replay check keeps the hand at its last targets before it judges success; others 0.

    Flip mug, 1 s: the scripted operator stands the mug up in the last ~10 of
    its 200 steps, and the replayed mug lags the operator's, so at the last
    action many are still on their way up or rocking on their bottom. Judged
    after the hold, the mug must stand upright with the hand still: the ones
    that get there count, and a mug that passes upright at step 200 and falls
    over does not (see docs/translate/README.md for the figures).
    """
    return {"manyhands/FlipMug-v0": 1.0}


@dataclass(frozen=True)
class TranslateConfig:
    """What a translation does besides the defaults of its stages."""

    actions: ActionConfig = field(default_factory=ActionConfig)
    # hand name -> RetargetConfig; a hand missing here gets the hand's own default
    retarget: dict[str, Any] = field(default_factory=default_retarget_configs)
    # task env id -> hand name -> RetargetConfig, ahead of ``retarget`` for that task's episodes
    task_retarget: dict[str, dict[str, Any]] = field(default_factory=default_task_retarget_configs)
    keep_failed: bool = False  # keep demos whose replay failed (they are always reported)
    include_failed_sources: bool = False  # also translate episodes the operator did not solve
    finger_pose: str = "target"  # customized-hand finger keypoints at the PD targets or the simulated joints
    # s the replay check holds the last targets before judging success, every task; None: task_replay_hold's
    replay_hold: float | None = None
    # task env id -> s of that hold where replay_hold is None; a task not listed: 0 (judged at the last action)
    task_replay_hold: dict[str, float] = field(default_factory=default_task_replay_holds)

    def __post_init__(self) -> None:
        if self.replay_hold is not None:
            check_hold_seconds(self.replay_hold)
        for task, seconds in self.task_replay_hold.items():
            check_hold_seconds(seconds, f"the replay hold of {task}")

    def hold_seconds(self, task: str) -> float:
        """Seconds the replay check of ``task``'s demos holds the last targets."""
        if self.replay_hold is not None:
            return float(self.replay_hold)
        return float(self.task_replay_hold.get(task, 0.0))


@dataclass
class TranslatedDemo:
    """One source episode translated to one hand and replay-checked."""

    source_episode: str
    hand: str
    task: str
    env_kwargs: dict[str, Any]
    seed: int | None
    translated: TranslatedActions
    replay: ReplayResult
    keypoint_error_mm: np.ndarray  # (N, K) retargeting keypoint error per frame, mm
    tracking: dict[str, float]  # replay vs the filtered reference, see actions.tracking_error
    seconds: float  # wall time of this job
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    hold_s: float = 0.0  # the replay check's hold asked for (replay.hold_steps says how many steps ran)

    @property
    def success(self) -> bool:
        """Whether the open-loop replay solved the task (judged after the hold, where there is one)."""
        return self.replay.success

    @property
    def actions(self) -> np.ndarray:
        """The normalized actions (T, n_act) float32 that were replayed."""
        return self.translated.actions

    def metadata(self) -> dict[str, Any]:
        """Per-demo metadata (JSON-ready scalars and strings), as stored beside the dataset episode."""
        return {
            "source_episode": self.source_episode,
            "source_seed": -1 if self.seed is None else int(self.seed),
            "hand": self.hand,
            "mean_keypoint_error_mm": float(self.keypoint_error_mm.mean()),
            "max_keypoint_error_mm": float(self.keypoint_error_mm.max()),
            "replay_success": bool(self.success),
            "replay_success_at_end": bool(self.replay.success_at_end),
            "replay_hold_steps": int(self.replay.hold_steps),
            "action_saturation": float(self.translated.saturation),
            **{f"tracking_{k}": float(v) for k, v in self.tracking.items()},
        }


@dataclass
class TranslationFailure:
    """A job that raised: which episode, which hand, why."""

    source_episode: str
    hand: str
    error: str


# ----------------------------------------------------------------- retargeting


def retarget_source(source: SourceTrajectory, env, robot: RobotModel, config=None) -> tuple[np.ndarray, np.ndarray]:
    """Retarget the source tracks to ``env``'s hand: joint trajectory (N, n_joints) in ``robot`` order, keypoint error (N, K) m.

    The one adapter to :func:`manyhands.retarget.trajectory.retarget_trajectory`.
    That optimizer works on the hand alone (its root body at the hand model's
    own rest pose), the source lives in the task scene, whose root body sits
    at the task's start wrist pose: the tracks are moved into the hand model's
    frame first, so the root joint values it returns are the scene's too. An
    arm-mounted hand's frame is its arm's base (the scene stands and turns it;
    the hand model has it at the origin), with no further shift; its arm starts
    from the joints ``env`` holds now (its reset pose).
    """
    from dataclasses import replace

    from manyhands.retarget.config import RetargetConfig
    from manyhands.retarget.trajectory import retarget_trajectory

    hand = env.hand
    root_start = None
    frame_body = hand.root_body
    if hand.mounting == "arm":
        model = env.model
        frame_body = model.body(int(model.body_rootid[model.body(hand.root_body).id])).name
        root_start = env.data.qpos[[model.joint(j).qposadr[0] for j in hand.root_joints]].copy()
        config = (config or RetargetConfig(hand=hand.name)).resolve(hand)
        if config.root.arm_origin is None:  # the scene's frame is the arm base's: no shift to the home pose
            config = replace(config, root=replace(config.root, arm_origin=(0.0, 0.0, 0.0)))
    o_s, r_s = _root_rest_pose(env.model, frame_body)
    o_h, r_h = _root_rest_pose(_hand_model(hand), frame_body)
    turn = r_h @ r_s.T  # scene world -> hand-model world

    def move(p: np.ndarray) -> np.ndarray:
        return (p - o_s) @ turn.T + o_h

    keypoints = {name: move(track) for name, track in source.keypoints.items()}
    objects = source.objects.moved(turn, o_h - turn @ o_s) if source.objects is not None else None
    result = retarget_trajectory(
        keypoints, hand, config, wrist_pos=move(source.wrist_pos),
        wrist_rot=np.einsum("ij,tjk->tik", turn, source.wrist_rot), include_root=True, objects=objects,
        root_start=root_start,
    )
    index = {name: i for i, name in enumerate(result.joint_names)}
    missing = [n for n in robot.joint_names if n not in index]
    if missing:
        raise UserError(f"hand {hand.name!r}: the retargeting result lacks the joints {missing}")
    return result.q[:, [index[n] for n in robot.joint_names]], np.asarray(result.keypoint_error)


_HAND_MODELS: dict[int, mujoco.MjModel] = {}


def _hand_model(hand) -> mujoco.MjModel:
    """The hand compiled alone, once per hand object."""
    key = id(hand)
    if key not in _HAND_MODELS:
        _HAND_MODELS[key] = hand.compile()
    return _HAND_MODELS[key]


def _root_rest_pose(model: mujoco.MjModel, body: str) -> tuple[np.ndarray, np.ndarray]:
    """Rest position and rotation of a top-level body (its pos/quat in the model)."""
    b = model.body(body).id
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.body_quat[b])
    return model.body_pos[b].copy(), rot.reshape(3, 3)


# ----------------------------------------------------------------- one job

# Per-process caches: envs and robot models per (task, kwargs, hand), the last
# few sources per episode path (a worker gets an episode's hands together).
_ENVS: dict[tuple[str, str, str], tuple[Any, RobotModel]] = {}
_SOURCES: dict[str, SourceTrajectory] = {}
_SOURCE_ENVS: dict[str, Any] = {}
_MAX_SOURCES = 4


def target_env(task: str, env_kwargs: dict[str, Any], hand: str) -> tuple[Any, RobotModel]:
    """The (cached) task env of ``hand`` (gymnasium-wrapped, with its time limit) and its RobotModel."""
    import gymnasium as gym

    import manyhands  # noqa: F401  (registers the env ids)

    key = (task, json.dumps(env_kwargs, sort_keys=True), hand)
    if key not in _ENVS:
        env = gym.make(task, hand=hand, disable_env_checker=True, **env_kwargs)
        _ENVS[key] = (env, RobotModel(env.unwrapped))
    return _ENVS[key]


def _source_of(path: str, episode, finger_pose: str) -> SourceTrajectory:
    key_path = f"{path}|{finger_pose}"
    if key_path not in _SOURCES:
        if len(_SOURCES) >= _MAX_SOURCES:
            _SOURCES.pop(next(iter(_SOURCES)))
        # One customized-hand scene per recorded hand model (the operator's shape).
        meta = episode.metadata
        hand_key = hash(meta.hand_mjcf or json.dumps(list(map(float, meta.betas))))
        key = f"{meta.task}|{json.dumps(task_kwargs(meta.env_kwargs), sort_keys=True)}|{hand_key}"
        if key not in _SOURCE_ENVS:
            _SOURCE_ENVS.clear()  # one operator at a time: hold one scene
            _SOURCE_ENVS[key] = rebuild_scene(episode)
        _SOURCES[key_path] = extract_source(episode, _SOURCE_ENVS[key], finger_pose)
    return _SOURCES[key_path]


def translate_episode(path: str | Path, hand: str, config: TranslateConfig | None = None) -> TranslatedDemo:
    """Translate one recorded episode to ``hand`` and replay-check it (raises ValueError for a bad file)."""
    config = config or TranslateConfig()
    start, cpu_start = time.perf_counter(), time.process_time()
    timings: dict[str, float] = {}
    path = str(path)
    episode = read_episode(path)
    source = _source_of(path, episode, config.finger_pose)
    timings["source"] = time.perf_counter() - start
    meta = episode.metadata
    kwargs = task_kwargs(meta.env_kwargs)
    env, robot = target_env(meta.task, kwargs, hand)
    raw = env.unwrapped

    t0 = time.perf_counter()
    env.reset(seed=meta.seed)  # before retargeting: an arm starts from the reset pose
    hand_config = config.task_retarget.get(meta.task, {}).get(hand) or config.retarget.get(hand)
    q, kp_error = retarget_source(source, raw, robot, _episode_config(hand_config, raw.hand, meta))
    timings["retarget"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    # The replay starts from the env's reset pose, not from the first retargeted
    # frame: make that the trajectory's first frame so the filter leads from it.
    q = q.copy()
    q[0] = raw.data.qpos[robot.qpos_ids]
    translated = compute_actions(robot, q, raw.data.ctrl[robot.root_act], config.actions)
    timings["actions"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    hold_s = config.hold_seconds(meta.task)
    replay = replay_actions(env, meta.seed, translated.actions, robot.qpos_ids, translated.codec, hold_s=hold_s)
    timings["replay"] = time.perf_counter() - t0
    n = len(replay.robot_qpos)
    tracking = tracking_error(replay.robot_qpos, translated.qpos[:n], flying=raw.hand.mounting == "flying")
    # CPU time tells the work apart from waiting on a shared machine.
    timings["cpu"] = time.process_time() - cpu_start
    return TranslatedDemo(
        source_episode=path, hand=hand, task=meta.task, env_kwargs=kwargs, seed=meta.seed,
        translated=translated, replay=replay, keypoint_error_mm=1000.0 * kp_error, tracking=tracking,
        seconds=time.perf_counter() - start, timings=timings, hold_s=hold_s,
    )


def _episode_config(config, hand, meta):
    """The hand's retarget config resolved against the episode's operator (its recorded hand shape)."""
    from manyhands.hand.shape import HandShape
    from manyhands.retarget.config import RetargetConfig

    operator = HandShape(np.asarray(meta.betas)) if meta.betas is not None else None
    return (config or RetargetConfig(hand=hand.name)).resolve(hand, operator)


def _job(args: tuple[str, str, TranslateConfig]) -> TranslatedDemo | TranslationFailure:
    """Pool entry point: a demo, or the failure (never raises, so one bad file stops nothing)."""
    path, hand, config = args
    try:
        return translate_episode(path, hand, config)
    except Exception as exc:  # noqa: BLE001  (any failure of one job is reported, the others go on)
        return TranslationFailure(str(path), hand, f"{type(exc).__name__}: {exc}")


# ----------------------------------------------------------------- a folder


@dataclass
class TranslationReport:
    """Everything a folder translation gave: demos (kept or not), failures, timings, datasets."""

    demos: list[TranslatedDemo]
    failures: list[TranslationFailure]
    skipped: list[str]  # unsuccessful source episodes left out
    seconds: float
    workers: int
    datasets: dict[str, str] = field(default_factory=dict)  # "task|object|hand" -> Minari dataset id
    partial: list[dict[str, Any]] = field(default_factory=list)  # unfinished recordings: {path, reason, steps}
    unreadable: list[dict[str, Any]] = field(default_factory=list)  # not episodes / corrupt: {path, reason}

    def kept(self, hand: str | None = None, config: TranslateConfig | None = None) -> list[TranslatedDemo]:
        """Demos that go into the datasets (successful replays unless ``keep_failed``)."""
        keep_failed = bool(config and config.keep_failed)
        return [d for d in self.demos if (hand is None or d.hand == hand) and (keep_failed or d.success)]

    def summary(self, keep_failed: bool = False) -> dict[str, Any]:
        """JSON-ready report: per hand, per task x hand cell, failures, datasets."""
        hands: dict[str, Any] = {}
        cells: dict[str, Any] = {}
        names = sorted({d.hand for d in self.demos} | {f.hand for f in self.failures})
        for hand in names:
            demos = [d for d in self.demos if d.hand == hand]
            hands[hand] = _stats(demos, keep_failed)
            hands[hand]["failures"] = sum(f.hand == hand for f in self.failures)
        for key in sorted({(d.task, _object_of(d.env_kwargs), d.hand) for d in self.demos}):
            demos = [d for d in self.demos if (d.task, _object_of(d.env_kwargs), d.hand) == key]
            cells["|".join(k or "-" for k in key)] = _stats(demos, keep_failed)
        return {
            "hands": hands,
            "cells": cells,
            "seconds": self.seconds,
            "workers": self.workers,
            "skipped_unsuccessful_sources": len(self.skipped),
            "skipped_partial": list(self.partial),
            "skipped_unreadable": list(self.unreadable),
            "failures": [f.__dict__ for f in self.failures],
            "datasets": dict(self.datasets),
        }


def _object_of(env_kwargs: dict[str, Any]) -> str | None:
    return env_kwargs.get("object")


def _stats(demos: list[TranslatedDemo], keep_failed: bool) -> dict[str, Any]:
    """The per-hand numbers: ``replay_successes`` judged after the hold, ``success_at_end`` at the last action."""
    if not demos:
        return {"translated": 0, "demos": 0, "mean_keypoint_error_mm": None, "max_keypoint_error_mm": None,
                "replay_success_rate": None, "replay_successes": 0, "success_at_end": 0, "success_after_hold": 0,
                "passed_only_after_hold": 0, "lost_in_hold": 0, "replay_hold_s": [], "seconds": 0.0}
    errors = np.concatenate([d.keypoint_error_mm.ravel() for d in demos])
    tracking = {k: float(np.mean([d.tracking[k] for d in demos])) for k in demos[0].tracking}
    return {
        "translated": len(demos),
        "demos": sum(1 for d in demos if keep_failed or d.success),
        "mean_keypoint_error_mm": float(errors.mean()),
        "max_keypoint_error_mm": float(errors.max()),
        "replay_success_rate": float(np.mean([d.success for d in demos])),
        "replay_successes": sum(d.success for d in demos),
        "success_at_end": sum(d.replay.success_at_end for d in demos),
        "success_after_hold": sum(d.replay.success_after_hold for d in demos),
        "passed_only_after_hold": sum(d.success and not d.replay.success_at_end for d in demos),
        "lost_in_hold": sum(d.replay.success_at_end and not d.success for d in demos),
        "replay_hold_s": sorted({d.hold_s for d in demos}),
        "seconds": float(sum(d.seconds for d in demos)),
        "stage_seconds": {k: float(sum(d.timings.get(k, 0.0) for d in demos))
                          for k in ("source", "retarget", "actions", "replay", "cpu")},
        "tracking": tracking,
    }


@dataclass
class EpisodeSelection:
    """A folder's episode files sorted out for translation."""

    chosen: list[Path]  # to translate
    unsuccessful: list[str]  # finished, the operator did not solve them (left out unless asked)
    partial: list[dict[str, Any]]  # unfinished recordings: {path, reason, steps}
    unreadable: list[dict[str, Any]]  # not an episode file, or a corrupt one: {path, reason}

    def nothing_to_translate(self, demo_dir: str | Path) -> UserError:
        """The error for a selection that chose nothing, saying what was there instead."""
        there = []
        if self.unsuccessful:
            there.append(f"{len(self.unsuccessful)} unsuccessful (--include-failed-sources takes them)")
        if self.partial:
            there.append(f"{len(self.partial)} unfinished (.partial.h5)")
        if self.unreadable:
            there.append(f"{len(self.unreadable)} unreadable (first: {self.unreadable[0]['reason']})")
        return UserError(f"{demo_dir}: no episodes to translate" + (f": {'; '.join(there)}" if there else ""))


def select_episodes(demo_dir: str | Path, include_failed: bool = False) -> EpisodeSelection:
    """Sort a folder's files: episodes to translate, unsuccessful ones left out, partial and unreadable ones skipped."""
    chosen, unsuccessful, unreadable = [], [], []
    for path in list_episodes(demo_dir):
        try:
            # The header alone, without the steps (the job reads them).
            header = episode_header(path)
        except UserError as exc:
            unreadable.append({"path": str(path), "reason": str(exc)})
            continue
        if not header["complete"]:
            unreadable.append({"path": str(path), "reason": f"{path} is an unfinished episode"})
        elif include_failed or header["success"]:
            chosen.append(path)
        else:
            unsuccessful.append(str(path))
    return EpisodeSelection(chosen, unsuccessful, unfinished_episodes(demo_dir), unreadable)


def run_jobs(
    paths: Sequence[str | Path],
    hands: Sequence[str],
    config: TranslateConfig | None = None,
    workers: int = 2,
    progress: bool = True,
) -> Iterable[TranslatedDemo | TranslationFailure]:
    """Translate every (episode, hand) pair in a process pool; yields results as they finish."""
    from tqdm import tqdm

    config = config or TranslateConfig()
    jobs = [(str(p), h, config) for p in paths for h in hands]
    bar = tqdm(total=len(jobs), desc="translate", unit="demo", disable=not progress)
    try:
        if workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                yield _job(job)
                bar.update()
            return
        # fork: workers start at once with everything imported; the parent holds no GL context.
        method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
        with multiprocessing.get_context(method).Pool(min(workers, len(jobs))) as pool:
            # An episode's hands travel together, so a worker extracts its source once.
            for result in pool.imap_unordered(_job, jobs, chunksize=len(hands)):
                yield result
                bar.update()
    finally:
        bar.close()


def translate_folder(
    demo_dir: str | Path,
    hands: Sequence[str] = DEFAULT_HANDS,
    out_dir: str | Path | None = None,
    config: TranslateConfig | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> TranslationReport:
    """Translate a folder of episodes to ``hands``; with ``out_dir`` also write the Minari datasets there.

    A folder with no episode to translate is a UserError saying what it holds instead.
    """
    config = config or TranslateConfig()
    workers = workers if workers is not None else min(2, os.cpu_count() or 1)
    start = time.perf_counter()
    if not Path(demo_dir).is_dir():
        raise UserError(f"{demo_dir} is not a folder of episodes")
    selection = select_episodes(demo_dir, config.include_failed_sources)
    if not selection.chosen:
        raise selection.nothing_to_translate(demo_dir)
    demos: list[TranslatedDemo] = []
    failures: list[TranslationFailure] = []
    for result in run_jobs(selection.chosen, hands, config, workers, progress):
        (failures if isinstance(result, TranslationFailure) else demos).append(result)
    # Deterministic order whatever the pool's: by episode, then by hand.
    demos.sort(key=lambda d: (d.source_episode, d.hand))
    failures.sort(key=lambda f: (f.source_episode, f.hand))
    report = TranslationReport(demos, failures, selection.unsuccessful, 0.0, workers,
                               partial=selection.partial, unreadable=selection.unreadable)
    kept = report.kept(config=config)
    if out_dir is not None and kept:
        report.datasets = write_datasets_whole(kept, out_dir)
    report.seconds = time.perf_counter() - start
    return report


def write_datasets_whole(demos: Sequence[TranslatedDemo], root: str | Path) -> dict[str, str]:
    """Write the Minari datasets of ``demos`` under ``root``, each complete or not at all.

    They are written in a staging folder beside ``root``, then each dataset folder is
    moved into place (an earlier dataset of the same id is replaced only then).
    """
    from manyhands.data.minari_export import write_datasets

    root = Path(root).resolve()
    root.mkdir(parents=True, exist_ok=True)
    staging = root.with_name(f".{root.name}.staging-{os.getpid()}")
    try:
        ids = write_datasets(demos, staging)
        for dataset in ids.values():
            src, dst = staging / dataset, root / dataset
            dst.parent.mkdir(parents=True, exist_ok=True)
            old = dst.with_name(f".{dst.name}.old-{os.getpid()}")
            if dst.exists():
                os.replace(dst, old)  # a folder cannot be renamed over a non-empty one
            os.replace(src, dst)
            shutil.rmtree(old, ignore_errors=True)
        for meta in staging.glob("*/*.json"):  # Minari's namespace metadata, if it wrote any
            target = root / meta.relative_to(staging)
            if not target.exists():
                os.replace(meta, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return ids
