"""Speed of online retargeting (:class:`manyhands.retarget.OnlineRetargeter`): ms per frame, on one core.

Run: ``python benchmarks/retarget_speed.py --json [--frames 1000] [--hands allegro svh adroit]``.

The landmark stream is a smooth synthetic motion of the parametric human hand
(:func:`manyhands.hand.forward_kinematics` of a random operator shape over
:func:`random_pose_sequence`, wrist turning and drifting) with optional Gaussian
landmark noise, as a live camera would give. Each hand and cost mode runs the
whole stream frame by frame (warm-started, the first, cold frame reported apart).
Times: wall clock per frame and the thread's CPU time per frame (``thread_time``:
the same work, without the waits a shared machine adds); the floors (Allegro:
median <= 0.5 ms, p99 <= 2 ms; the paper measured 76 +- 65 ms) are checked on wall time.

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

FLOORS = {"allegro": {"median_ms": 0.5, "p99_ms": 2.0}}


def landmark_stream(frames: int, seed: int = 0, noise: float = 0.0) -> np.ndarray:
    """Synthetic MediaPipe-style world landmarks (frames, 21, 3): smooth random hand motion (~3 s per pose key at 30 fps)."""
    rng = np.random.default_rng(seed)
    skeleton = HandShape.random(rng).rest_skeleton()
    pose = random_pose_sequence(rng, frames, n_keys=max(2, frames // 90), scale=0.9)
    wrist_pos, wrist_rot = wrist_motion(frames)
    landmarks = forward_kinematics(skeleton, pose, wrist_pos, wrist_rot)
    return landmarks + rng.normal(0.0, noise, landmarks.shape) if noise > 0 else landmarks


def _stats(ms: np.ndarray) -> dict:
    return {
        "median_ms": round(float(np.median(ms)), 4),
        "p99_ms": round(float(np.percentile(ms, 99)), 4),
        "max_ms": round(float(np.max(ms)), 4),
    }


def time_hand(hand: str, mode: str, landmarks: np.ndarray) -> dict:
    """Run one hand and mode over the stream; per-frame wall / CPU times, iterations and keypoint error."""
    retargeter = OnlineRetargeter(hand, mode=mode)
    retargeter.retarget_sequence(landmarks[:20])  # warm caches and imports
    retargeter.reset()
    n = landmarks.shape[0]
    wall, cpu, iters = np.empty(n), np.empty(n), np.empty(n, dtype=int)
    errors = np.empty((n, len(retargeter.landmarks)))
    for t in range(n):
        c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
        retargeter.retarget(landmarks[t])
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
        "mean_keypoint_error_mm": round(1e3 * float(errors.mean()), 2),
        "mean_tip_error_mm": round(1e3 * float(errors[:, tips].mean()), 2),
        "scale": retargeter.config.scale,
    }
    floor = FLOORS.get(hand)
    if floor:
        out["floors"] = floor
        out["floors_met"] = bool(
            out["wall"]["median_ms"] <= floor["median_ms"] and out["wall"]["p99_ms"] <= floor["p99_ms"]
        )
        out["floors_met_cpu"] = bool(
            out["cpu"]["median_ms"] <= floor["median_ms"] and out["cpu"]["p99_ms"] <= floor["p99_ms"]
        )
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
    return time_dex_retargeting(landmarks, ours[0], path)


def main() -> None:
    """Time every hand x mode on one landmark stream; print a summary or JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--hands", nargs="+", default=["allegro", "svh", "adroit"])
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    parser.add_argument("--noise", type=float, default=0.0, help="landmark noise per axis, metres")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--dex-path", help="a directory holding dex-retargeting (pip install --target)")
    args = parser.parse_args()

    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    landmarks = landmark_stream(args.frames, args.seed, args.noise)
    results = [time_hand(h, m, landmarks) for h in args.hands for m in args.modes]
    report = {
        "benchmark": "retarget_speed",
        "frames": args.frames,
        "noise_m": args.noise,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "load_average": [round(v, 2) for v in os.getloadavg()] if hasattr(os, "getloadavg") else None,
        "results": results,
        "paper_online_ms": "76 +- 65",
        "dex_retargeting": _dex(landmarks, results, args.dex_path),
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return
    for r in results:
        print(
            f"{r['hand']:8s} {r['mode']:9s} wall median {r['wall']['median_ms']:.3f} p99 {r['wall']['p99_ms']:.3f} ms"
            f" | cpu median {r['cpu']['median_ms']:.3f} p99 {r['cpu']['p99_ms']:.3f} ms"
            f" | {r['mean_iterations']:.1f} it | error {r['mean_keypoint_error_mm']:.1f} mm"
            f" (tips {r['mean_tip_error_mm']:.1f})"
        )
    print("dex_retargeting:", report["dex_retargeting"])


if __name__ == "__main__":
    main()
