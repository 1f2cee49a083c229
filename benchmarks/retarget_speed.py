"""Speed of online retargeting (:class:`manyhands.retarget.OnlineRetargeter`): ms per frame, on one core.

Run: ``python benchmarks/retarget_speed.py --json [--streams synthetic real] [--hands allegro svh adroit]
[--runs 3] [--peer]``.

Two landmark streams:

* ``synthetic``: a smooth motion of the parametric human hand
  (:func:`manyhands.hand.forward_kinematics` of a random operator shape over
  :func:`random_pose_sequence`, wrist turning and drifting) with optional Gaussian
  landmark noise -- landmarks of our own hand model, which the solver fits easily;
* ``real``: MediaPipe's world landmarks of a video made here (:func:`drawn_hand_video`:
  a drawn hand, :mod:`manyhands.perception.drawn_hand`, on the projected landmarks of
  a moving 3D hand -- fingers flexing, wrist turning and drifting, pixel jitter, and a
  few runs of frames without the hand), detected by the real detector
  (``manyhands models fetch`` provides its model). MediaPipe's output has its own
  proportions and noise, as a camera's has; frames without a hand are skipped.

Each hand and cost mode runs a whole stream frame by frame (warm-started; the
first, cold frame reported apart), ``--runs`` times; every run's median and p99 are
listed with their median. Times: wall clock per frame and the thread's CPU time
per frame (``thread_time``: the same work, without the waits a shared machine
adds). Floors, Allegro position cost, on wall time: synthetic median <= 0.5 ms,
p99 <= 2 ms; real landmarks median <= 0.4 ms, p99 <= 1.5 ms (the paper measured
76 +- 65 ms). ``--peer`` also times scipy's L-BFGS-B on the same objective.

``dex-retargeting`` (the peers' library; 0.5 needs pinocchio and nlopt, no torch)
is timed on the same frames when it can be imported (``--dex-path DIR`` for an
install outside the environment, ``pip install --target DIR dex-retargeting pin``),
on a kinematics-only URDF of our Allegro written here (:func:`hand_urdf`); it is
reported ``unavailable`` with the reason otherwise.
"""

from __future__ import annotations

import os

# One core, one BLAS thread: the per-frame cost of a single live stream.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from manyhands.hand import HandShape, forward_kinematics, random_pose_sequence
from manyhands.hand.limits import wrist_motion
from manyhands.hand.skeleton import LANDMARK_NAMES
from manyhands.retarget import MODES, OnlineRetargeter

SYNTHETIC_FLOORS = {"allegro": {"median_ms": 0.5, "p99_ms": 2.0}}
# Issue #14: on real MediaPipe landmarks, Allegro position-mode frames.
REAL_FLOORS = {"allegro": {"median_ms": 0.4, "p99_ms": 1.5}}


def landmark_stream(frames: int, seed: int = 0, noise: float = 0.0) -> np.ndarray:
    """Synthetic MediaPipe-style world landmarks (frames, 21, 3): smooth random hand motion (~3 s per pose key at 30 fps)."""
    rng = np.random.default_rng(seed)
    skeleton = HandShape.random(rng).rest_skeleton()
    pose = random_pose_sequence(rng, frames, n_keys=max(2, frames // 90), scale=0.9)
    wrist_pos, wrist_rot = wrist_motion(frames)
    landmarks = forward_kinematics(skeleton, pose, wrist_pos, wrist_rot)
    return landmarks + rng.normal(0.0, noise, landmarks.shape) if noise > 0 else landmarks


# The real-landmark stream: a drawn hand (manyhands.perception.drawn_hand) on the
# projected landmarks of a moving 3D hand, detected by MediaPipe as a camera's frames
# would be. The camera looks along +z; the palm faces it, fingers up, thumb right.
_CAMERA = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
_FACING_CAMERA = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # hand x up, y right, z away


def drawn_hand_video(frames: int, seed: int = 0, drops: int = 3) -> tuple[list[np.ndarray], np.ndarray]:
    """RGB frames of a drawn moving hand (flexing fingers, turning and drifting wrist, pixel jitter) and the 3D
    landmarks they were drawn from (frames, 21, 3); ``drops`` runs of 5 frames show no hand."""
    from manyhands.perception.drawn_hand import draw_open_hand

    rng = np.random.default_rng(seed)
    skeleton = HandShape.random(rng).rest_skeleton()
    pose = random_pose_sequence(rng, frames, n_keys=max(2, frames // 45), scale=0.9)
    wrist_pos, wrist_rot = wrist_motion(frames)
    # Keep the wrist turns small enough for a frontal drawing (MediaPipe sees a flat, drawn palm).
    wrist_rot = np.einsum("ij,tjk->tik", _FACING_CAMERA, _soften(wrist_rot, 0.4))
    wrist_pos = np.stack([0.3 * wrist_pos[:, 0], 0.08 + 0.3 * wrist_pos[:, 1], 0.45 + 0 * wrist_pos[:, 2]], 1)
    truth = forward_kinematics(skeleton, pose, wrist_pos, wrist_rot)
    pixels = truth @ _CAMERA.T
    pixels = pixels[..., :2] / pixels[..., 2:]
    pixels += rng.normal(0.0, 1.0, pixels.shape)  # detector-scale jitter of where the hand is drawn
    hidden = np.zeros(frames, dtype=bool)
    for start in rng.choice(np.arange(30, frames - 10), size=drops, replace=False):
        hidden[start : start + 5] = True
    images = []
    for t in range(frames):
        image, _ = draw_open_hand(pixels[t], seed=int(t))
        if hidden[t]:  # the hand leaves the view: the background alone
            image = draw_open_hand(pixels[t] + 2000.0, seed=int(t))[0]
        images.append(image)
    return images, truth


def _soften(rot: np.ndarray, fraction: float) -> np.ndarray:
    """Rotations scaled towards identity (the same axes, ``fraction`` of each angle)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(fraction * Rotation.from_matrix(rot).as_rotvec()).as_matrix()


def real_landmark_stream(frames: int, seed: int = 0, model: str | None = None) -> tuple[np.ndarray, dict]:
    """MediaPipe world landmarks (frames, 21, 3; NaN where no hand was detected) of :func:`drawn_hand_video`.

    Cached under the user cache (``retarget_speed/``) per (frames, seed): MediaPipe takes
    ~20 ms a frame, the retargeting being timed a fraction of a millisecond.
    """
    from manyhands.user_cache import cache_dir

    path = cache_dir() / "retarget_speed" / f"drawn_hand_v2_{frames}_{seed}.npy"
    if path.exists():
        world = np.load(path)
    else:
        from manyhands.hand.fitting import mirror_left
        from manyhands.perception.detector import HandDetector
        from manyhands.perception.types import CameraFrame

        images, _ = drawn_hand_video(frames, seed)
        world = np.full((frames, 21, 3), np.nan)
        with HandDetector(model, hand="any") as detector:
            for t, image in enumerate(images):
                out = detector.detect(CameraFrame(t / 30.0, image, intrinsics=_CAMERA, index=t))
                if out.valid:
                    # What MediaPipe labels a left hand is mirrored onto the right-hand model,
                    # as the live loop does (OnlineRetargeter(left=True)).
                    world[t] = mirror_left(out.world) if out.handedness == "Left" else out.world
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, world)
    detected = np.all(np.isfinite(world), axis=(1, 2))
    return world, {"frames": frames, "detected": int(detected.sum()), "cache": str(path)}


def _stats(ms: np.ndarray) -> dict:
    return {
        "median_ms": round(float(np.median(ms)), 4),
        "p99_ms": round(float(np.percentile(ms, 99)), 4),
        "max_ms": round(float(np.max(ms)), 4),
    }


def time_hand(hand: str, mode: str, landmarks: np.ndarray, floors: dict | None = None) -> dict:
    """Run one hand and mode over the stream; per-frame wall / CPU times, iterations and keypoint error.

    Frames without a hand (NaN landmarks) are skipped, as the live loop holds its
    last output then; the next frame is warm-started from before the gap.
    """
    retargeter = OnlineRetargeter(hand, mode=mode)
    frames = landmarks[np.all(np.isfinite(landmarks), axis=(1, 2))]
    retargeter.retarget_sequence(frames[:20])  # warm caches and imports
    retargeter.reset()
    n = frames.shape[0]
    wall, cpu, iters = np.empty(n), np.empty(n), np.empty(n, dtype=int)
    errors = np.empty((n, len(retargeter.landmarks)))
    for t in range(n):
        c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
        retargeter.retarget(frames[t])
        wall[t], cpu[t] = 1e-6 * (time.perf_counter_ns() - w0), 1e-6 * (time.thread_time_ns() - c0)
        iters[t], errors[t] = retargeter.last.iterations, retargeter.last.keypoint_error
    tips = [k for k, lm in enumerate(retargeter.landmarks) if lm.endswith("_tip")]
    out = {
        "hand": hand,
        "mode": mode,
        "wall": _stats(wall[1:]),
        "cpu": _stats(cpu[1:]),
        "cold_frame_ms": round(float(wall[0]), 3),
        "mean_iterations": round(float(iters[1:].mean()), 2),
        "mean_keypoint_error_mm": round(1e3 * float(errors.mean()), 3),
        "mean_tip_error_mm": round(1e3 * float(errors[:, tips].mean()), 3),
        "scale": retargeter.config.scale,
    }
    floor = (floors or {}).get(hand) if mode == "position" else None
    if floor:
        out["floors"] = floor
        out["floors_met"] = bool(
            out["wall"]["median_ms"] <= floor["median_ms"] and out["wall"]["p99_ms"] <= floor["p99_ms"]
        )
        out["floors_met_cpu"] = bool(
            out["cpu"]["median_ms"] <= floor["median_ms"] and out["cpu"]["p99_ms"] <= floor["p99_ms"]
        )
    return out


def time_scipy_peer(hand: str, landmarks: np.ndarray) -> dict:
    """The same position objective per frame by scipy's L-BFGS-B (bounds, analytic gradient), warm-started.

    A quasi-Newton peer of the Levenberg-Marquardt solver on the identical cost
    (:meth:`KeypointProblem.evaluate`), as the paper's code used NLopt's.
    """
    from scipy.optimize import minimize

    retargeter = OnlineRetargeter(hand, mode="position")
    problem = retargeter.problem
    bounds = list(zip(problem.kin.lower, problem.kin.upper))
    frames = landmarks[np.all(np.isfinite(landmarks), axis=(1, 2))]
    x_prev = None
    wall, errors = [], []
    for frame in frames:
        start = time.perf_counter_ns()
        local, palm = retargeter.local_landmarks(frame)
        src = retargeter._source_points(local, palm)
        targets, weights = retargeter._targets(src, palm)
        x0 = problem.kin.default_free() if x_prev is None else x_prev

        def fun(x, targets=targets, weights=weights, x_prev=x_prev):
            ev = problem.evaluate(x, targets, x_prev, weights, derivatives=True)
            return ev.cost, 2.0 * ev.half_gradient

        x_prev = minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=bounds, options={"maxiter": 50}).x
        wall.append(1e-6 * (time.perf_counter_ns() - start))
        target = retargeter.anchor + retargeter.config.scale * (src - palm)
        errors.append(np.linalg.norm(problem.local_positions(x_prev) - target, axis=1))
    return {"solver": "scipy L-BFGS-B, same objective", "hand": hand, "mode": "position",
            "wall": _stats(np.array(wall[1:])), "mean_keypoint_error_mm": round(1e3 * float(np.mean(errors)), 3)}


def repeated(runs: int, hands: list[str], modes: list[str], landmarks: np.ndarray, floors: dict | None) -> list[dict]:
    """Each hand x mode timed ``runs`` times over the stream; every run's figures and their median."""
    out = []
    for hand in hands:
        for mode in modes:
            each = [time_hand(hand, mode, landmarks, floors) for _ in range(runs)]
            summary = {key: each[0][key] for key in ("hand", "mode", "scale")}
            for part in ("wall", "cpu"):
                summary[part] = {
                    k: round(float(np.median([r[part][k] for r in each])), 4) for k in ("median_ms", "p99_ms", "max_ms")
                }
            for key in ("mean_iterations", "mean_keypoint_error_mm", "mean_tip_error_mm"):
                summary[key] = round(float(np.median([r[key] for r in each])), 3)
            summary["runs"] = [
                {"median_ms": r["wall"]["median_ms"], "p99_ms": r["wall"]["p99_ms"],
                 "cpu_median_ms": r["cpu"]["median_ms"], "cpu_p99_ms": r["cpu"]["p99_ms"]}
                for r in each
            ]
            if "floors" in each[0]:
                summary["floors"] = each[0]["floors"]
                summary["floors_met"] = bool(summary["wall"]["median_ms"] <= summary["floors"]["median_ms"]
                                             and summary["wall"]["p99_ms"] <= summary["floors"]["p99_ms"])
                summary["floors_met_cpu"] = bool(summary["cpu"]["median_ms"] <= summary["floors"]["median_ms"]
                                                 and summary["cpu"]["p99_ms"] <= summary["floors"]["p99_ms"])
            out.append(summary)
    return out


def hand_urdf(hand_name: str) -> str:
    """A kinematics-only URDF of a hand's fingers (root body = base link; keypoint sites as fixed links).

    For timing dex-retargeting, which loads robots from URDF: bodies become links,
    each finger body's single hinge a revolute joint (origin = the body's pose in its
    parent, limits = the joint range), each keypoint site a link on a fixed joint.
    No geometry or inertia: retargeting needs forward kinematics only.
    """
    import mujoco

    from manyhands.robots.registry import build_hand

    hand = build_hand(hand_name)
    m = hand.compile()
    root = m.body(hand.root_body).id

    def origin(pos: np.ndarray, quat: np.ndarray) -> str:
        r = np.zeros(9)
        mujoco.mju_quat2Mat(r, quat)
        r = r.reshape(3, 3)
        # URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll), fixed axes.
        pitch = np.arctan2(-r[2, 0], np.hypot(r[0, 0], r[1, 0]))
        if np.hypot(r[0, 0], r[1, 0]) < 1e-6:  # pitch +-90 deg: only roll -+ yaw is defined; take yaw 0
            rpy = (np.arctan2(np.sign(pitch) * r[0, 1], r[1, 1]), pitch, 0.0)
        else:
            rpy = (np.arctan2(r[2, 1], r[2, 2]), pitch, np.arctan2(r[1, 0], r[0, 0]))
        return (
            f'<origin xyz="{" ".join(f"{v:.17g}" for v in pos)}" rpy="{" ".join(f"{v:.17g}" for v in rpy)}"/>'
        )

    lines = [f'<robot name="{hand.name}">', f'  <link name="{hand.root_body}"/>']
    for b in range(root + 1, m.nbody):
        if m.body_rootid[b] != m.body_rootid[root]:
            continue
        name, parent = m.body(b).name, m.body(int(m.body_parentid[b])).name
        lines.append(f'  <link name="{name}"/>')
        if m.body_jntnum[b] == 0:
            lines.append(
                f'  <joint name="{name}_fixed" type="fixed"><parent link="{parent}"/><child link="{name}"/>'
            )
        else:
            j = int(m.body_jntadr[b])
            if (
                m.body_jntnum[b] != 1
                or m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE
                or np.any(m.jnt_pos[j] != 0)
            ):
                raise ValueError(f"{hand.name}: body {name!r} is not a single hinge at its origin")
            lo, hi = m.jnt_range[j]
            lines.append(
                f'  <joint name="{m.joint(j).name}" type="revolute"><parent link="{parent}"/><child link="{name}"/>'
            )
            lines.append(f'    <axis xyz="{" ".join(f"{v:.17g}" for v in m.jnt_axis[j])}"/>')
            lines.append(f'    <limit lower="{lo:.9g}" upper="{hi:.9g}" effort="10" velocity="10"/>')
        lines.append(f"    {origin(m.body_pos[b], m.body_quat[b])}</joint>")
    for k in hand.keypoints:
        site = m.site(k.site)
        body = m.body(int(m.site_bodyid[site.id])).name
        lines.append(f'  <link name="{k.site}_link"/>')
        lines.append(
            f'  <joint name="{k.site}_fixed" type="fixed"><parent link="{body}"/><child link="{k.site}_link"/>'
        )
        lines.append(f"    {origin(m.site_pos[site.id], m.site_quat[site.id])}</joint>")
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def time_dex_retargeting(landmarks: np.ndarray, ours: dict, path: str | None) -> dict:
    """Time dex-retargeting's vector optimizer on the same frames (Allegro, wrist-to-tip vectors, our scale).

    dex-retargeting (and pinocchio, nlopt) may live outside the environment: ``path``
    is added as a site directory (``pip install --target DIR dex-retargeting pin``).
    """
    import site
    import tempfile

    if path:
        site.addsitedir(path)
    try:
        from dex_retargeting.retargeting_config import RetargetingConfig
    except ImportError as exc:
        return {
            "status": "unavailable",
            "reason": f"dex-retargeting cannot be imported ({exc}); install it with pinocchio and nlopt "
            "(e.g. pip install --target DIR dex-retargeting pin) and pass --dex-path DIR",
        }
    from manyhands.retarget.online import OnlineRetargeter

    retargeter = OnlineRetargeter("allegro", mode="vector")
    tips = [k.site for k in retargeter.hand.keypoints if k.landmark.endswith("_tip")]
    human_tips = [
        LANDMARK_NAMES.index(k.landmark) for k in retargeter.hand.keypoints if k.landmark.endswith("_tip")
    ]
    urdf_path = Path(tempfile.mkdtemp(prefix="manyhands-urdf-")) / "allegro.urdf"
    urdf_path.write_text(hand_urdf("allegro"), encoding="utf-8")
    config = RetargetingConfig(
        type="vector",
        urdf_path=str(urdf_path),
        target_joint_names=list(retargeter.hand.all_finger_joints),
        wrist_link_name=retargeter.hand.root_body,
        target_origin_link_names=[retargeter.hand.root_body] * len(tips),
        target_task_link_names=[f"{s}_link" for s in tips],
        target_link_human_indices=np.array([[0] * len(tips), human_tips]),
        scaling_factor=float(retargeter.config.scale),
    )
    retargeting = config.build()
    # The same inputs: wrist-to-tip vectors in our fitted wrist frame (the frame fit is not timed for them).
    local = np.stack([retargeter.local_landmarks(frame)[0] for frame in landmarks])
    vectors = local[:, human_tips] - local[:, [0]]
    ms, cpu = np.empty(len(vectors)), np.empty(len(vectors))
    qs = np.empty((len(vectors), len(retargeting.joint_names)))
    for t, v in enumerate(vectors):
        c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
        qs[t] = retargeting.retarget(v)
        ms[t], cpu[t] = 1e-6 * (time.perf_counter_ns() - t0), 1e-6 * (time.thread_time_ns() - c0)
    stats, cpu_stats = _stats(ms[1:]), _stats(cpu[1:])
    # Their result in our metric (robot keypoints to the palm-anchored scaled source keypoints).
    order = [retargeting.joint_names.index(j) for j in retargeter.joint_names]
    errors = []
    for frame, q in zip(landmarks, qs[:, order]):
        local, palm = retargeter.local_landmarks(frame)
        target = retargeter.anchor + retargeter.config.scale * (retargeter._source_points(local, palm) - palm)
        errors.append(
            np.linalg.norm(
                retargeter.problem.local_positions(retargeter.problem.kin.free(q)) - target, axis=1
            )
        )
    errors = np.array(errors)
    tip_cols = [k for k, lm in enumerate(retargeter.landmarks) if lm.endswith("_tip")]
    return {
        "status": "timed",
        "version": getattr(__import__("dex_retargeting"), "__version__", "unknown"),
        "mode": "vector (wrist-to-tip, scaling_factor = ours, NLopt SLSQP)",
        "wall": stats,
        "cpu": cpu_stats,
        "median_ratio_vs_ours_vector": round(stats["median_ms"] / ours["wall"]["median_ms"], 1),
        "cpu_median_ratio_vs_ours_vector": round(cpu_stats["median_ms"] / ours["cpu"]["median_ms"], 1),
        "mean_keypoint_error_mm": round(1e3 * float(errors.mean()), 2),
        "mean_tip_error_mm": round(1e3 * float(errors[:, tip_cols].mean()), 2),
    }


def _dex(landmarks: np.ndarray, results: list[dict], path: str | None) -> dict:
    ours = [r for r in results if r["hand"] == "allegro" and r["mode"] == "vector"]
    if not ours:
        return {"status": "skipped", "reason": "needs the allegro/vector run to compare with"}
    return time_dex_retargeting(landmarks[np.all(np.isfinite(landmarks), axis=(1, 2))], ours[0], path)


def main() -> None:
    """Time every hand x mode on the synthetic and the real-landmark stream; print a summary or JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000, help="frames of the synthetic stream")
    parser.add_argument("--real-frames", type=int, default=621, help="frames of the drawn-hand video")
    parser.add_argument("--streams", nargs="+", default=["synthetic", "real"], choices=["synthetic", "real"])
    parser.add_argument("--hands", nargs="+", default=["allegro", "svh", "adroit"])
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    parser.add_argument("--runs", type=int, default=3, help="timed runs of each hand x mode")
    parser.add_argument("--noise", type=float, default=0.0, help="synthetic landmark noise per axis, metres")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--hand-model", help="hand_landmarker.task for the real stream (default: the cached one)")
    parser.add_argument("--peer", action="store_true", help="also time scipy's L-BFGS-B on the same objective")
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--dex-path", help="a directory holding dex-retargeting (pip install --target)")
    args = parser.parse_args()

    streams = {}
    if "synthetic" in args.streams:
        streams["synthetic"] = (landmark_stream(args.frames, args.seed, args.noise), {"frames": args.frames},
                                SYNTHETIC_FLOORS)
    if "real" in args.streams:
        world, info = real_landmark_stream(args.real_frames, args.seed, args.hand_model)  # MediaPipe: all CPUs
        streams["real"] = (world, info, REAL_FLOORS)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    report: dict = {
        "benchmark": "retarget_speed",
        "python": platform.python_version(),
        "machine": platform.machine(),
        "noise_m": args.noise,
        "runs": args.runs,
        "paper_online_ms": "76 +- 65",
        "streams": {},
    }
    for name, (landmarks, info, floors) in streams.items():
        results = repeated(args.runs, args.hands, args.modes, landmarks, floors)
        entry = {**info, "results": results}
        if args.peer:
            entry["scipy_peer"] = time_scipy_peer("allegro", landmarks)
        entry["dex_retargeting"] = _dex(landmarks, results, args.dex_path)
        report["streams"][name] = entry
    report["load_average"] = [round(v, 2) for v in os.getloadavg()] if hasattr(os, "getloadavg") else None
    if args.json:
        print(json.dumps(report, indent=2))
        return
    for name, entry in report["streams"].items():
        for r in entry["results"]:
            runs = ", ".join(f"{x['median_ms']:.3f}/{x['p99_ms']:.3f}" for x in r["runs"])
            print(
                f"{name:9s} {r['hand']:8s} {r['mode']:9s} wall median {r['wall']['median_ms']:.3f}"
                f" p99 {r['wall']['p99_ms']:.3f} ms (runs {runs}) | cpu median {r['cpu']['median_ms']:.3f}"
                f" p99 {r['cpu']['p99_ms']:.3f} | {r['mean_iterations']:.1f} it"
                f" | error {r['mean_keypoint_error_mm']:.2f} mm (tips {r['mean_tip_error_mm']:.2f})"
            )
        if "scipy_peer" in entry:
            print(f"{name:9s} scipy peer:", entry["scipy_peer"])
        print(f"{name:9s} dex_retargeting:", entry["dex_retargeting"])


if __name__ == "__main__":
    main()
