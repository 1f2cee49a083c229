"""Every registered hand: compiles, has the contract's names and counts, obeys the frame convention,
and simulates 1,000 steps of random targets with no NaN and zero MuJoCo warnings."""

from __future__ import annotations

import copy
import functools
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import yaml

from manyhands.errors import UnknownNameError, UserError
from manyhands.hand.skeleton import LANDMARK_NAMES
from manyhands.robots.base import PALM_ANGULAR_SPEED, PALM_LINEAR_SPEED, RobotHand, check_names
from manyhands.robots.from_yaml import build_from_config, load_hand_config, register_hand_from_yaml
from manyhands.robots.mjcf_utils import quiet_attach
from manyhands.robots.registry import build_hand, list_hands, register_hand, unregister_hand
from manyhands.robots.shadow import SHADOW_YAML

HANDS = list_hands()
EXPECTED_DOF = {
    "allegro": [4, 4, 4, 4],
    "svh": [4, 4, 3, 4, 5],
    "adroit": [5, 4, 4, 4, 5],
    "shadow": [5, 4, 4, 4, 5],
    "xarm6_allegro": [4, 4, 4, 4],
    "customized": [9, 9, 9, 9, 9],
}
STEPS = 1000


@functools.cache
def _hand(name: str) -> RobotHand:
    return build_hand(name)


def _model(name: str) -> mujoco.MjModel:
    return _hand(name).compile()


def _reset_home(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    if model.nkey and mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home") >= 0:
        mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    else:
        mujoco.mj_resetData(model, data)
    mujoco.mj_forward(model, data)


def _in_root(model, data, hand: RobotHand, site: str) -> np.ndarray:
    """Site position in the root body (wrist) frame."""
    root = data.body(hand.root_body)
    return root.xmat.reshape(3, 3).T @ (data.site(site).xpos - root.xpos)


def _tip_sites(hand: RobotHand) -> dict[str, str]:
    return {k.landmark[: -len("_tip")]: k.site for k in hand.keypoints if k.landmark.endswith("_tip")}


# --------------------------------------------------------------------------- structure
@pytest.mark.parametrize("name", HANDS)
def test_compiles_with_contract_names(name):
    hand = _hand(name)
    model = _model(name)
    spec = hand.spec
    check_names(spec, name, "joint", hand.all_finger_joints + hand.root_joints)
    check_names(spec, name, "actuator", hand.finger_actuators + hand.root_actuators)
    check_names(spec, name, "site", [k.site for k in hand.keypoints] + [hand.palm_site])
    check_names(spec, name, "body", [hand.root_body])
    assert len(hand.root_joints) == 6 and len(hand.root_actuators) == 6
    assert hand.fingers[0] == "thumb"
    assert model.nu >= len(hand.finger_actuators) + len(hand.root_actuators)
    assert model.opt.timestep > 0


@pytest.mark.parametrize("name", [n for n in HANDS if n in EXPECTED_DOF])
def test_dof_per_finger(name):
    assert _hand(name).dof_per_finger == EXPECTED_DOF[name]


@pytest.mark.parametrize("name", HANDS)
def test_finger_actuators_span_joint_limits(name):
    hand, model = _hand(name), _model(name)
    for act in hand.finger_actuators:
        a = model.actuator(act)
        assert a.trntype[0] == mujoco.mjtTrn.mjTRN_JOINT
        j = a.trnid[0]
        np.testing.assert_allclose(a.ctrlrange, model.jnt_range[j], atol=1e-9, err_msg=act)
        assert model.actuator_biastype[a.id] == mujoco.mjtBias.mjBIAS_AFFINE  # position servo
        assert model.actuator_gainprm[a.id, 0] > 0
        assert model.dof_armature[model.jnt_dofadr[j]] > 0, f"{act}: joint without armature"


@pytest.mark.parametrize("name", HANDS)
def test_hand_bodies_gravity_compensated(name):
    hand, model = _hand(name), _model(name)
    root = model.body(hand.root_body).id
    bodies = [b for b in range(model.nbody) if _is_below(model, b, root)]
    assert bodies and all(model.body_gravcomp[b] == 1.0 for b in bodies)


def _is_below(model, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = model.body_parentid[body]
    return False


def test_svh_counts_and_couplings():
    hand = _hand("svh")
    model = _model("svh")
    assert len(hand.finger_actuators) == 9
    assert len(hand.all_finger_joints) == 20
    assert len(hand.couplings) == 11 and model.neq == 11
    coupled = {c.joint for c in hand.couplings}
    actuated = {model.joint(model.actuator(a).trnid[0]).name for a in hand.finger_actuators}
    assert coupled.isdisjoint(actuated)
    assert coupled | actuated == set(hand.all_finger_joints)


@pytest.mark.parametrize("name", HANDS)
def test_keypoints(name):
    hand = _hand(name)
    model = _model(name)
    valid = set(LANDMARK_NAMES) | {"palm"}
    for kp in hand.keypoints:
        assert kp.landmark in valid
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, kp.site) >= 0, kp.site
    assert any(k.landmark == "palm" for k in hand.keypoints)
    assert set(_tip_sites(hand)) == set(hand.fingers)  # one tip per finger


# --------------------------------------------------------------------------- frame convention
@pytest.mark.parametrize("name", HANDS)
def test_frame_convention(name):
    """Root frame = wrist frame: fingers along +x, thumb towards +y, palm facing -z."""
    hand, model = _hand(name), _model(name)
    data = mujoco.MjData(model)
    _reset_home(model, data)
    tips = _tip_sites(hand)
    palm = _in_root(model, data, hand, hand.palm_site)
    tip_pos = {f: _in_root(model, data, hand, s) for f, s in tips.items()}
    centroid = np.mean(list(tip_pos.values()), axis=0)
    assert palm[0] > 0.02, "palm must lie distal of the wrist (+x)"
    assert centroid[0] > palm[0] + 0.03, "fingertips must lie distal of the palm"
    assert tip_pos["thumb"][1] > tip_pos["index"][1], "thumb must be on the +y side"
    if "ring" in tip_pos:
        assert tip_pos["index"][1] > tip_pos["ring"][1], "right hand: index at +y of ring"
    # Curling the middle finger (index when there is none) moves its tip to -z:
    # its flexion hinges (axis along +-y in the wrist frame) turned 40% of the way
    # to their larger limit (flexion ranges exceed extension ranges).
    finger = "middle" if "middle" in hand.fingers else "index"
    joints = hand.finger_joints[hand.fingers.index(finger)]
    before = tip_pos[finger]
    root_rot = data.body(hand.root_body).xmat.reshape(3, 3)
    for j in joints:
        jid = model.joint(j).id
        axis = root_rot.T @ data.joint(j).xaxis
        if abs(axis[1]) < np.cos(np.radians(30)):
            continue
        lo, hi = model.jnt_range[jid]
        data.qpos[model.jnt_qposadr[jid]] = 0.4 * (hi if abs(hi) >= abs(lo) else lo)
    mujoco.mj_forward(model, data)
    after = _in_root(model, data, hand, tips[finger])
    assert after[2] < before[2] - 0.01, f"flexing {finger} must move its tip towards the palm side (-z)"


@pytest.mark.parametrize("name", HANDS)
def test_no_self_contact_at_home(name):
    model = _model(name)
    data = mujoco.MjData(model)
    _reset_home(model, data)
    pairs = [(model.geom(c.geom1).name, model.geom(c.geom2).name) for c in data.contact]
    assert not pairs, pairs


# --------------------------------------------------------------------------- stability
def _simulate(hand: RobotHand, model: mujoco.MjModel, steps: int, move_root: bool, seed: int = 0):
    """Random finger targets (new every 25 steps); optionally a random-walk root within speed limits."""
    data = mujoco.MjData(model)
    _reset_home(model, data)
    rng = np.random.default_rng(seed)
    fingers = np.array([model.actuator(a).id for a in hand.finger_actuators])
    roots = np.array([model.actuator(a).id for a in hand.root_actuators])
    root_q = np.array([model.jnt_qposadr[model.joint(j).id] for j in hand.root_joints])
    lo, hi = model.actuator_ctrlrange[fingers].T
    data.ctrl[roots] = data.qpos[root_q]
    if hand.mounting == "flying":
        vmax = np.array([PALM_LINEAR_SPEED] * 3 + [PALM_ANGULAR_SPEED] * 3)
        bound_lo, bound_hi = np.array([-0.3] * 3 + [-1.0] * 3), np.array([0.3] * 3 + [1.0] * 3)
    else:
        vmax = np.ones(len(roots))
        bound_lo, bound_hi = data.qpos[root_q] - 1.0, data.qpos[root_q] + 1.0
    velocity = np.zeros(len(roots))
    max_qvel = 0.0
    for k in range(steps):
        if k % 25 == 0:
            data.ctrl[fingers] = rng.uniform(lo, hi)
            velocity = rng.uniform(-vmax, vmax)
        if move_root:  # the env integrates palm velocities into the root targets
            data.ctrl[roots] = np.clip(data.ctrl[roots] + velocity * model.opt.timestep, bound_lo, bound_hi)
        mujoco.mj_step(model, data)
        max_qvel = max(max_qvel, float(np.abs(data.qvel).max()))
    warnings = {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(data.warning) if w.number}
    return data, warnings, max_qvel


@pytest.mark.parametrize("move_root", [False, True], ids=["fingers", "fingers+root"])
@pytest.mark.parametrize("name", HANDS)
def test_stable_under_random_targets(name, move_root):
    hand, model = _hand(name), _model(name)
    data, warnings, max_qvel = _simulate(hand, model, STEPS, move_root)
    assert np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()
    assert warnings == {}, warnings
    assert max_qvel < 100.0, max_qvel


@pytest.mark.parametrize("name", [n for n in HANDS if _hand(n).mounting == "flying"])
def test_flying_hand_hovers(name):
    """Gravity compensation: with the root held, the wrist does not sag."""
    hand, model = _hand(name), _model(name)
    data = mujoco.MjData(model)
    _reset_home(model, data)
    roots = [model.actuator(a).id for a in hand.root_actuators]
    data.ctrl[roots] = 0.0
    start = data.body(hand.root_body).xpos.copy()
    for _ in range(250):
        mujoco.mj_step(model, data)
    assert np.linalg.norm(data.body(hand.root_body).xpos - start) < 1e-3


def test_svh_couplings_hold_after_settling():
    hand, model = _hand("svh"), _model("svh")
    data = mujoco.MjData(model)
    _reset_home(model, data)
    rng = np.random.default_rng(1)
    acts = [model.actuator(a).id for a in hand.finger_actuators]
    lo, hi = model.actuator_ctrlrange[acts].T
    for _ in range(3):
        data.ctrl[acts] = rng.uniform(lo, hi)
        for _ in range(300):
            mujoco.mj_step(model, data)
        for c in hand.couplings:
            q = data.joint(c.joint).qpos[0]
            q_master = data.joint(c.master).qpos[0]
            assert abs(q - (c.multiplier * q_master + c.offset)) < 0.01, c


@pytest.mark.parametrize("name", ["adroit", "shadow"])
def test_tendon_couplings_follow_within_slack(name):
    """Adroit/Shadow couple J0 to J1 through a tendon with about +-0.14 rad of slack."""
    hand, model = _hand(name), _model(name)
    data = mujoco.MjData(model)
    _reset_home(model, data)
    acts = [model.actuator(a).id for a in hand.finger_actuators]
    lo, hi = model.actuator_ctrlrange[acts].T
    data.ctrl[acts] = lo + 0.5 * (hi - lo)
    for _ in range(300):
        mujoco.mj_step(model, data)
    for c in hand.couplings:
        q, q_master = data.joint(c.joint).qpos[0], data.joint(c.master).qpos[0]
        assert abs(q - c.multiplier * q_master) < 0.16, c


# --------------------------------------------------------------------------- scenes and variants
@pytest.mark.filterwarnings("ignore:Attach")
@pytest.mark.parametrize("name", HANDS)
def test_spec_attaches_into_a_scene(name):
    hand = _hand(name)
    scene = mujoco.MjSpec()
    scene.compiler.degree = False
    scene.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.1])
    frame = scene.worldbody.add_frame(pos=[0, 0, 0.3])
    with quiet_attach():
        scene.attach(hand.spec.copy(), frame=frame, prefix="")
    model = scene.compile()
    alone = _model(name)
    assert model.nu == alone.nu and model.nq == alone.nq
    np.testing.assert_allclose(model.jnt_range, alone.jnt_range)  # angles survive the attach


def test_xarm6_allegro():
    from manyhands.robots.xarm6 import build_xarm6

    hand, model = _hand("xarm6_allegro"), _model("xarm6_allegro")
    assert hand.mounting == "arm"
    assert hand.root_joints == tuple(f"joint{i}" for i in range(1, 7))
    assert all(model.actuator(a).trntype[0] == mujoco.mjtTrn.mjTRN_JOINT for a in hand.root_actuators)
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, hand.extra["ee_site"]) >= 0
    # the arm's base is fixed at the world origin: no free joint
    assert not any(model.jnt_type == mujoco.mjtJoint.mjJNT_FREE)
    arm = build_xarm6()
    arm_model = arm.compile()
    assert arm_model.njnt == 6 and arm_model.nu == 6 and len(arm.joints) == 6


def test_adroit_keep_wrist():
    from manyhands.robots.adroit import build_adroit

    hand = build_adroit(keep_wrist=True)
    model = hand.compile()
    assert hand.extra["wrist_joints"] == ("WRJ1", "WRJ0")
    for act in hand.extra["wrist_actuators"]:
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, act) >= 0
    assert hand.dof_per_finger == [5, 4, 4, 4, 5]


# --------------------------------------------------------------------------- add a hand
def _shadow_data() -> dict:
    with open(SHADOW_YAML) as f:
        return yaml.safe_load(f)


def _write(tmp_path: Path, data: dict, name: str = "hand.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture
def private_registry():
    """Hands a test registers are forgotten after it."""
    before = set(list_hands())
    yield
    for name in set(list_hands()) - before:
        unregister_hand(name)


def test_hand_modules_are_imported_only_when_their_hand_is_built():
    code = ("import sys; from manyhands.robots.registry import build_hand, list_hands; names = list_hands(); "
            "hands = lambda: sorted(m for m in sys.modules if m.split('.')[-1] in "
            "('allegro', 'svh', 'adroit', 'shadow', 'xarm6', 'customized')); "
            "print(names, hands()); build_hand('svh'); print(hands())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.splitlines()
    assert out[0].startswith(str(HANDS)) and out[0].endswith(" []")
    assert out[1] == "['manyhands.robots.svh']"


def test_a_hand_that_fails_to_import_leaves_the_others_usable(private_registry):
    register_hand("broken", "manyhands_no_such_module:build")
    with pytest.raises(ModuleNotFoundError, match="manyhands_no_such_module"):
        build_hand("broken")
    assert {"allegro", "svh", "broken"} <= set(list_hands())
    assert build_hand("svh").dof_per_finger == EXPECTED_DOF["svh"]
    with pytest.raises(UnknownNameError, match="registered hands: .*svh"):
        build_hand("no_such_hand")
    with pytest.raises(UserError, match="module:function"):
        register_hand("bad", "not an entry point")


def test_shadow_yaml_registers_and_works(private_registry):
    name = register_hand_from_yaml(SHADOW_YAML, name="shadow_from_yaml")
    assert name in list_hands()
    hand = build_hand(name)
    model = hand.compile()
    assert hand.dof_per_finger == [5, 4, 4, 4, 5]
    assert len(hand.finger_actuators) == 18  # J0 joints follow J1 through tendons
    assert len(hand.couplings) == 4
    _, warnings, _ = _simulate(hand, model, 300, move_root=True)
    assert warnings == {}


BAD_YAML_CASES = {
    "missing palm body": (lambda d: d.update(palm_body="robot0:no_such_palm"), "robot0:no_such_palm"),
    "missing keypoint body": (
        lambda d: d["keypoints"].__setitem__(0, {"body": "robot0:ghost", "landmark": "thumb_mcp"}),
        "robot0:ghost",
    ),
    "missing finger joint": (lambda d: d["fingers"]["index"].__setitem__(0, "robot0:FFJ9"), "robot0:FFJ9"),
    "wrong finger count": (lambda d: d.update(dof_per_finger=[5, 4, 4, 4]), "dof_per_finger"),
    "too few fingers": (lambda d: d.update(fingers={"thumb": d["fingers"]["thumb"]}), "fingers"),
    "unknown landmark": (lambda d: d["keypoints"][1].update(landmark="thumb_nail"), "thumb_nail"),
    "unknown finger": (lambda d: d["fingers"].update(pinky=["robot0:LFJ0"]), "pinky"),
    "missing model file": (lambda d: d.update(model="no_such_model.xml"), "no_such_model.xml"),
    "unknown key": (lambda d: d.update(fingertips=[]), "fingertips"),
}


@pytest.mark.parametrize("case", list(BAD_YAML_CASES))
def test_bad_yaml_raises_naming_the_problem(case, tmp_path, private_registry):
    edit, needle = BAD_YAML_CASES[case]
    data = copy.deepcopy(_shadow_data())
    data["name"] = "bad_shadow"
    edit(data)
    path = _write(tmp_path, data)
    with pytest.raises(ValueError, match=needle):
        register_hand_from_yaml(path)
    assert "bad_shadow" not in list_hands()


def test_missing_yaml_file(tmp_path):
    with pytest.raises(ValueError, match="nothere.yaml"):
        load_hand_config(tmp_path / "nothere.yaml")


TOY_URDF = """<robot name="toy">
  <link name="base"><inertial><mass value="0.3"/><inertia ixx="1e-4" iyy="1e-4" izz="1e-4" ixy="0" ixz="0" iyz="0"/></inertial>
    <collision><origin xyz="0 0 0.04"/><geometry><box size="0.02 0.08 0.08"/></geometry></collision></link>
  {links}
  <joint name="th_j1" type="revolute"><parent link="base"/><child link="th1"/><origin xyz="0 0.045 0.03" rpy="-0.8 0 0"/>
    <axis xyz="1 0 0"/><limit lower="0" upper="1.2" effort="1" velocity="1"/></joint>
  <joint name="th_j2" type="revolute"><parent link="th1"/><child link="th2"/><origin xyz="0 0 0.04"/>
    <axis xyz="0 1 0"/><limit lower="0" upper="1.2" effort="1" velocity="1"/></joint>
  <joint name="if_j1" type="revolute"><parent link="base"/><child link="if1"/><origin xyz="0 0.02 0.09"/>
    <axis xyz="0 1 0"/><limit lower="0" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="if_j2" type="revolute"><parent link="if1"/><child link="if2"/><origin xyz="0 0 0.04"/>
    <axis xyz="0 1 0"/><limit lower="0" upper="1.5" effort="1" velocity="1"/><mimic joint="if_j1" multiplier="0.8" offset="0"/></joint>
  <joint name="if_tip_j" type="fixed"><parent link="if2"/><child link="if_tip"/><origin xyz="0 0 0.045"/></joint>
</robot>"""
_TOY_LINK = """<link name="{name}"><inertial><mass value="0.02"/><inertia ixx="1e-6" iyy="1e-6" izz="1e-6" ixy="0" ixz="0" iyz="0"/></inertial>
    <collision><origin xyz="0 0 0.02"/><geometry><cylinder radius="0.008" length="0.04"/></geometry></collision></link>"""


def test_urdf_hand_gets_actuators_couplings_and_sites(tmp_path):
    links = "\n".join(_TOY_LINK.format(name=n) for n in ("th1", "th2", "if1", "if2")) + '\n<link name="if_tip"/>'
    (tmp_path / "toy.urdf").write_text(TOY_URDF.format(links=links))
    data = {
        "name": "toy",
        "model": "toy.urdf",
        "base_body": "base",
        "palm_pos": [0.0, 0.0, 0.04],
        "frame": {"distal": "+z", "thumb": "+y"},
        "fingers": {"thumb": ["th_j1", "th_j2"], "index": ["if_j1", "if_j2"]},
        "keypoints": [
            {"body": "th2", "landmark": "thumb_tip", "pos": [0, 0, 0.04]},
            {"body": "if_tip", "landmark": "index_tip"},
            {"body": "if2", "landmark": "index_dip"},
        ],
        "couplings": [{"joint": "if_j2", "master": "if_j1", "multiplier": 0.8}],
        "actuators": {"kp": 0.5, "dampratio": 1.0, "force_limit": 0.5},
    }
    hand = build_from_config(load_hand_config(_write(tmp_path, data)))
    model = hand.compile()
    assert hand.finger_actuators == ("th_j1_act", "th_j2_act", "if_j1_act")
    assert model.neq == 1  # the URDF mimic already became an equality: not added twice
    np.testing.assert_allclose(model.actuator("if_j1_act").ctrlrange, [0.0, 1.5])
    for kp in hand.keypoints:
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, kp.site) >= 0
    d, warnings, _ = _simulate(hand, model, 300, move_root=True)
    assert warnings == {}
    assert abs(d.joint("if_j2").qpos[0] - 0.8 * d.joint("if_j1").qpos[0]) < 0.02
