"""Bad input to the hands, envs, models and retarget commands: one ``manyhands: error:`` line, exit 2, nothing left behind.

Also the side effects of any command: rendering without ``MUJOCO_GL``, MuJoCo's
log and numba's cache stay out of the working folder and the package.
"""

from __future__ import annotations

import os
import subprocess
import sys
import urllib.error
from pathlib import Path

import numpy as np
import pytest

import manyhands
from manyhands.cli.main import main
from manyhands.errors import UserError

SHADOW_YAML = Path(manyhands.__file__).parent / "robots" / "hands" / "shadow.yaml"
PACKAGE_DIR = Path(manyhands.__file__).parent


def refused(capsys, *argv: str, leaves: Path | None = None) -> str:
    """Run the CLI in-process and check it refused its input properly; returns the error line.

    Exit status 2, exactly one stderr line starting ``manyhands: error:`` with no
    traceback, and (``leaves``) no file left under that folder besides what was there.
    """
    before = _files(leaves) if leaves is not None else None
    code = main(list(argv))
    _, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("manyhands: error: "), err
    assert "Traceback" not in err
    if leaves is not None:
        assert _files(leaves) == before, "the refused command left files behind"
    return lines[0]


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file())


@pytest.fixture
def inputs(tmp_path: Path) -> Path:
    """A folder of input files; outputs go to ``tmp_path / "out"``."""
    folder = tmp_path / "in"
    folder.mkdir()
    (tmp_path / "out").mkdir()
    return folder


def _hand_sequence(frames: int = 3) -> np.ndarray:
    from manyhands.hand.kinematics import forward_kinematics
    from manyhands.hand.limits import flat_pose
    from manyhands.hand.shape import HandShape

    return forward_kinematics(HandShape().rest_skeleton(), np.repeat(flat_pose()[None], frames, 0))


# ------------------------------------------------------------------ envs render
@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["manyhands/Nope-v0"], "unknown env 'manyhands/Nope-v0'"),
        (["os:system"], "env id 'os:system' has the module:Env form"),
        (["OpenDoor-v0", "--object", "tomato_soup_can"], "takes no 'object'"),
        (["Relocate-v0", "--object", "nope"], "object must be one of"),
        (["OpenDoor-v0", "--hand", "nope"], "unknown hand 'nope'"),
        (["OpenDoor-v0", "--width", "0"], "from 16 to 4096"),
        (["OpenDoor-v0", "--height", "100000"], "from 16 to 4096"),
        (["OpenDoor-v0", "--steps", "-1"], "--steps"),
        (["OpenDoor-v0", "--camera", "nope"], "render_camera must be one of"),
    ],
)
def test_envs_render_refuses_bad_input(capsys, inputs, args, expected):
    out = inputs.parent / "out"
    line = refused(capsys, "envs", "render", *args, "--out", str(out / "scene.png"), leaves=out)
    assert expected in line


def test_envs_render_refuses_a_folder_as_out(capsys, inputs):
    folder = inputs.parent / "out" / "x.png"
    folder.mkdir()
    assert "is a folder" in refused(capsys, "envs", "render", "OpenDoor-v0", "--out", str(folder))


def test_env_kwargs_check_knows_each_envs_arguments():
    from manyhands.sim.registration import check_env_kwargs, resolve_env_id

    assert resolve_env_id("Relocate-v0") == "manyhands/Relocate-v0"
    check_env_kwargs("manyhands/Relocate-v0", {"object": "mustard_bottle", "render_quality": "fast",
                                               "max_episode_steps": 5})  # gymnasium.make's own: allowed
    with pytest.raises(UserError, match="takes no 'ycb_root'"):
        check_env_kwargs("manyhands/OpenDoor-v0", {"ycb_root": "/data/ycb"})


# ------------------------------------------------------------------ retarget
@pytest.mark.parametrize(
    ("array", "expected"),
    [
        (np.zeros((0, 21, 3)), "no frames"),
        (np.zeros((4, 20, 3)), "expected a (T, 21, 3) array"),
        (np.zeros((4, 21, 3)), "are no hand"),
        (np.full((4, 21, 3), np.nan), "NaN or inf"),
        ("huge", "beyond 1 m"),
        ("millimetres", "beyond 1 m"),
        (np.ones((2, 21, 3), dtype=complex), "real numbers"),
    ],
)
def test_retarget_refuses_bad_landmarks_and_writes_nothing(capsys, inputs, array, expected):
    if isinstance(array, str):
        scale = 1e30 if array == "huge" else 1000.0
        array = _hand_sequence() * scale
    path = inputs / "landmarks.npy"
    np.save(path, array)
    out = inputs.parent / "out"
    line = refused(capsys, "retarget", str(path), "--hand", "allegro", "--out", str(out / "q.npy"),
                   "--json", str(out / "summary.json"), leaves=out)
    assert expected in line


@pytest.mark.parametrize("content", [b"hello", b"\x93NUMPY garbage", None])
def test_retarget_refuses_files_that_are_no_npy_array(capsys, inputs, content):
    path = inputs / "landmarks.npy"
    if content is None:  # an object array needs a pickle: never loaded
        np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    else:
        path.write_bytes(content)
    out = inputs.parent / "out"
    line = refused(capsys, "retarget", str(path), "--hand", "allegro", "--out", str(out / "q.npy"), leaves=out)
    assert "is not a .npy array" in line


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("hand: allegro\ntip_weight: [1, 2\n", "is not valid YAML"),
        ("hand: allegro\ntip_weight: abc\n", "'tip_weight' must be a finite number"),
        ("hand: allegro\nmax_iters: 2.5\n", "'max_iters' must be a whole number"),
        ("hand: allegro\nkeypoints: palm\n", "'keypoints' must map"),
        ("hand: allegro\npalm_offset: [0, 0]\n", "'palm_offset' must be three numbers"),
        ("tip_weight: 1.0\n", "missing 'hand'"),
        ("- 1\n- 2\n", "mapping of field names"),
        ("hand: allegro\nbogus: 1\n", "unknown fields ['bogus']"),
    ],
)
def test_retarget_refuses_a_malformed_config(capsys, inputs, text, expected):
    landmarks, config = inputs / "landmarks.npy", inputs / "config.yaml"
    np.save(landmarks, _hand_sequence())
    config.write_text(text)
    out = inputs.parent / "out"
    line = refused(capsys, "retarget", str(landmarks), "--hand", "allegro", "--config", str(config),
                   "--out", str(out / "q.npy"), leaves=out)
    assert expected in line


def test_retarget_config_accepts_yaml_floats_written_as_exponents(tmp_path):
    from manyhands.retarget.config import RetargetConfig

    path = tmp_path / "config.yaml"
    path.write_text("hand: allegro\ntol: 1e-5\nmax_iters: 12\nweights: {thumb_tip: 2}\n")  # YAML 1.1: '1e-5' is a str
    config = RetargetConfig.from_yaml(path)
    assert config.tol == 1e-5 and config.max_iters == 12 and config.weights == {"thumb_tip": 2.0}
    assert RetargetConfig.from_dict(config.to_dict()) == config


def test_retarget_writes_its_outputs_complete(capsys, tmp_path):
    landmarks = tmp_path / "landmarks.npy"
    np.save(landmarks, _hand_sequence(2))
    out = tmp_path / "q.npy"
    assert main(["retarget", str(landmarks), "--hand", "allegro", "--out", str(out), "--json", str(tmp_path / "s.json")]) == 0
    capsys.readouterr()
    assert np.load(out).shape[0] == 2 and (tmp_path / "s.json").stat().st_size > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["landmarks.npy", "q.npy", "s.json"]  # no temporaries


# ------------------------------------------------------------------ YAML files
def test_yaml_bomb_is_refused_in_one_short_line(capsys, inputs):
    bomb = 'a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n'
    for prev, name in zip("abcdefgh", "bcdefghi"):
        bomb += f"{name}: &{name} [" + ",".join([f"*{prev}"] * 9) + "]\n"
    bomb += "name: x\nmodel: x.xml\nbase_body: b\nfingers: {thumb: [j]}\nkeypoints: *i\n"
    path = inputs / "bomb.yaml"
    path.write_text(bomb)
    line = refused(capsys, "hands", "add", str(path))
    assert "aliases" in line and len(line) < 200


def test_yaml_loader_limits_size_and_allows_a_few_aliases(tmp_path):
    from manyhands.config_files import MAX_YAML_BYTES, load_yaml, parse_yaml

    assert parse_yaml("a: &x [1, 2]\nb: *x\n") == {"a": [1, 2], "b": [1, 2]}
    big = tmp_path / "big.yaml"
    big.write_text("a: " + "x" * MAX_YAML_BYTES)
    with pytest.raises(UserError, match="bytes"):
        load_yaml(big)
    with pytest.raises(UserError, match=r"not valid YAML: .* at line 1"):
        parse_yaml("a: [1, 2", "test")
    with pytest.raises(UserError, match="not UTF-8"):
        (tmp_path / "bin.yaml").write_bytes(b"a: \xff\xfe")
        load_yaml(tmp_path / "bin.yaml")


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ("multiplier: 1.1418, enforce: false}", "multiplier: abc, enforce: false}", "multiplier must be a finite number"),
        ("remove_joints: [robot0:WRJ1, robot0:WRJ0]", "remove_joints: robot0:WRJ1", "must be a list of names"),
        ("  thumb: [robot0:THJ4, robot0:THJ3, robot0:THJ2, robot0:THJ1, robot0:THJ0]", "  thumb: robot0:THJ4",
         "fingers.thumb must be a list of names"),
        ("palm_pos: [0.011, 0.0, 0.038]", "palm_pos: [0.011, zero, 0.038]", "palm_pos must be a finite number"),
        ("dof_per_finger: [5, 4, 4, 4, 5]", "dof_per_finger: [5, 4, 4, 4, five]", "must be a whole number"),
        ("name: shadow", "name: [shadow]", "'name' must be a name"),
        ("keypoints:", "gravcomp: maybe\nkeypoints:", "'gravcomp' must be true or false"),
    ],
)
def test_hands_add_type_checks_every_field(capsys, inputs, old, new, expected):
    text = SHADOW_YAML.read_text()
    assert old in text
    path = inputs / "hand.yaml"
    path.write_text(text.replace(old, new, 1))
    assert expected in refused(capsys, "hands", "add", str(path))


# ------------------------------------------------------------------ hands
def test_build_custom_refuses_a_4_km_hand(capsys, inputs):
    shape = inputs / "shape.json"
    shape.write_text('{"betas": [1e9, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]}')
    out = inputs.parent / "out" / "hand"
    line = refused(capsys, "hands", "build-custom", "--shape", str(shape), "--out", str(out))
    assert "size is 1e+09 standard deviations" in line and "-5 to +5" in line
    assert not out.exists()


@pytest.mark.parametrize(
    "content", ['{"betas": ["a", 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]}', '{"betas": "big"}', "[1, 2]", "{not json"]
)
def test_build_custom_refuses_a_malformed_shape(capsys, inputs, content):
    shape = inputs / "shape.json"
    shape.write_text(content)
    refused(capsys, "hands", "build-custom", "--shape", str(shape), "--out", str(inputs.parent / "out" / "h"))


def test_build_custom_refuses_an_out_that_is_a_file(capsys, inputs):
    target = inputs / "taken"
    target.write_text("mine")
    assert "is an existing file" in refused(capsys, "hands", "build-custom", "--out", str(target))
    assert target.read_text() == "mine"


def test_hand_shape_range_is_checked_where_files_enter():
    from manyhands.hand.shape import MAX_ABS_BETA, N_SHAPE, HandShape

    edge = [MAX_ABS_BETA] + [0.0] * (N_SHAPE - 1)
    assert HandShape.from_dict({"betas": edge}).betas[0] == MAX_ABS_BETA
    with pytest.raises(UserError, match="palm_arch"):
        HandShape.from_dict({"betas": [0.0] * (N_SHAPE - 1) + [-5.5]})


@pytest.mark.parametrize(("args", "expected"), [(["--width", "0"], "from 16 to 4096"), ([], "must end in .png")])
def test_hands_render_refuses_bad_sizes(capsys, inputs, args, expected):
    out = inputs.parent / "out"
    name = "hand.png" if args else "hand.jpg"
    assert expected in refused(capsys, "hands", "render", "allegro", *args, "--out", str(out / name), leaves=out)


# ------------------------------------------------------------------ models
def test_models_fetch_refuses_a_file_that_is_no_wheel(capsys, inputs):
    import zipfile

    text = inputs / "mediapipe.whl"
    text.write_text("not a wheel")
    cache = inputs.parent / "out"
    assert "is not a wheel" in refused(capsys, "models", "fetch", "--wheel", str(text), "--cache-dir", str(cache),
                                       leaves=cache)
    other = inputs / "other.whl"
    with zipfile.ZipFile(other, "w") as archive:
        archive.writestr("a.txt", "x")
    assert "not a mediapipe==0.10.21 wheel" in refused(capsys, "models", "fetch", "--wheel", str(other),
                                                       "--cache-dir", str(cache))
    assert not list(cache.rglob("*.task"))


def test_models_fetch_offline_says_how_to_use_a_wheel(capsys, inputs, monkeypatch):
    def offline(*args, **kwargs):
        raise urllib.error.URLError(OSError(-3, "Temporary failure in name resolution"))

    monkeypatch.setattr("urllib.request.urlopen", offline)
    cache = inputs.parent / "out"
    line = refused(capsys, "models", "fetch", "--source", "official", "--cache-dir", str(cache), leaves=cache)
    assert "could not download" in line and "name resolution" in line and "--wheel" in line


# ------------------------------------------------------------------ detect, calibration
@pytest.mark.parametrize("fps", ["0", "-30", "nan"])
def test_detect_refuses_a_bad_frame_rate(capsys, inputs, fps):
    video = inputs / "clip.mp4"
    video.write_bytes(b"never opened")
    out = inputs.parent / "out"
    assert "--fps must be" in refused(capsys, "detect", str(video), "--fps", fps, "--out", str(out / "l.h5"),
                                      leaves=out)


@pytest.mark.parametrize("content", ["{}", '{"shape": {"betas": [0]}}', "[]", "not json"])
def test_a_malformed_calibration_file_is_a_user_error(tmp_path, content):
    from manyhands.perception.calibration import Calibration

    path = tmp_path / "calibration.json"
    path.write_text(content)
    with pytest.raises(UserError, match=str(path)):
        Calibration.load(path)


# ------------------------------------------------------------------ sources
def test_an_unavailable_webcam_is_a_user_error():
    from manyhands.perception.sources import open_source

    class NoCamera:
        def __init__(self, index):
            pass

        def isOpened(self):
            return False

        def release(self):
            pass

    from manyhands.perception.sources.opencv import WebcamSource

    with pytest.raises(UserError, match="no webcam at index 9"):
        WebcamSource(9, capture_factory=NoCamera).open()
    with pytest.raises(UserError, match="not an integer"):
        open_source("webcam:nine")


# ------------------------------------------------------------------ GL backend
@pytest.fixture
def fresh_backend(monkeypatch):
    """choose_gl_backend without its cache, MUJOCO_GL or a display; MuJoCo's context is not reloaded."""
    from manyhands.sim import rendering

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(rendering, "_reload_mujoco_gl_context", lambda: None)
    monkeypatch.setattr(rendering.sys, "platform", "linux")
    rendering.choose_gl_backend.cache_clear()
    yield rendering
    rendering.choose_gl_backend.cache_clear()


def test_gl_backend_falls_back_to_osmesa_then_says_what_to_install(fresh_backend, monkeypatch):
    tried = []
    monkeypatch.setattr(fresh_backend, "probe_backend", lambda b: tried.append(b) or b == "osmesa")
    assert fresh_backend.choose_gl_backend() == "osmesa" and os.environ["MUJOCO_GL"] == "osmesa"
    assert tried == ["egl", "osmesa"]
    fresh_backend.choose_gl_backend.cache_clear()
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setattr(fresh_backend, "probe_backend", lambda b: False)
    with pytest.raises(UserError, match="install one .*MUJOCO_GL=egl"):
        fresh_backend.choose_gl_backend()


def test_gl_backend_keeps_what_the_user_set(fresh_backend, monkeypatch):
    monkeypatch.setattr(fresh_backend, "probe_backend", lambda b: pytest.fail("probed although MUJOCO_GL was set"))
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert fresh_backend.choose_gl_backend() == "osmesa"
    fresh_backend.choose_gl_backend.cache_clear()
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setenv("DISPLAY", ":0")
    assert fresh_backend.choose_gl_backend() is None and "MUJOCO_GL" not in os.environ


# ------------------------------------------------------------------ side effects (subprocesses)
def _clean_env(tmp_path: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY", "NUMBA_CACHE_DIR",
                        "MANYHANDS_CACHE")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "cache")
    env.update(extra)
    return env


def test_render_without_mujoco_gl_picks_a_headless_backend_and_leaves_the_cwd_clean(tmp_path):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    code = ("import sys; from manyhands.cli.main import main; "
            "sys.exit(main(['hands', 'render', 'allegro', '--width', '32', '--height', '24', '--out', 'hand.png']))")
    result = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=_clean_env(tmp_path), capture_output=True,
                            text=True, timeout=120, check=False)
    if result.returncode == 2 and "neither works here" in result.stderr:
        pytest.skip("no EGL or OSMesa on this machine")
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    assert sorted(p.name for p in cwd.iterdir()) == ["hand.png"]


def test_mujoco_log_goes_to_the_cache_folder_not_the_cwd(tmp_path):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    code = (
        "import numpy as np; from manyhands.sim.tasks.open_door import OpenDoorEnv\n"
        "env = OpenDoorEnv('customized'); env.reset(seed=0); env.data.qvel[:] = 1e12\n"
        "assert env.step(np.zeros(env.action_space.shape))[4]['unstable']\n"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=_clean_env(tmp_path), capture_output=True,
                            text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stderr
    assert list(cwd.iterdir()) == []
    assert "unstable" in (tmp_path / "cache" / "manyhands" / "MUJOCO_LOG.TXT").read_text()


def test_numba_caches_under_the_users_cache_not_beside_the_source(tmp_path):
    # A stand-in for manyhands' own cache=True functions (compiling those takes seconds).
    source = tmp_path / "src"
    source.mkdir()
    (source / "jitted.py").write_text("import numba\n\n@numba.njit(cache=True)\ndef twice(x):\n    return 2 * x\n")
    code = "import manyhands, numba, jitted; assert jitted.twice(2) == 4; print(numba.config.CACHE_DIR)"
    result = subprocess.run([sys.executable, "-c", code], cwd=source, env=_clean_env(tmp_path), capture_output=True,
                            text=True, timeout=120, check=True)
    cache = tmp_path / "cache" / "manyhands" / "numba"
    assert Path(result.stdout.strip()) == cache
    assert list(cache.rglob("jitted.twice-*.nbi")) and list(cache.rglob("jitted.twice-*.nbc"))
    assert not [p for p in source.rglob("*") if p.suffix in (".nbi", ".nbc")]
    chosen = tmp_path / "chosen"  # a NUMBA_CACHE_DIR the user set is kept
    result = subprocess.run([sys.executable, "-c", code], cwd=source, capture_output=True, text=True, timeout=120,
                            env=_clean_env(tmp_path, NUMBA_CACHE_DIR=str(chosen)), check=True)
    assert Path(result.stdout.strip()) == chosen and list(chosen.rglob("jitted.twice-*.nbi"))


def test_package_functions_cache_their_compilation():
    # What the cache folder is for: every compiled function of the package keeps its machine code.
    compiled = [p for p in PACKAGE_DIR.rglob("*.py") if "numba" in p.read_text()]
    assert {p.name for p in compiled} >= {"chain_solver.py", "palm.py", "wrist_pose.py", "problem.py", "tree.py"}
    for path in compiled:
        text = path.read_text()
        decorators = text.count("@numba.njit") + text.count("@njit") + text.count("@numba.jit")
        assert decorators == text.count("@numba.njit(cache=True)"), path
