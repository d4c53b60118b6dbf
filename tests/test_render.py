"""Flight videos (reforma_jax/render.py): a few real frames rendered offscreen on the CPU (EGL or OSMesa, never
skipped), checked for content (the gate's orange, the rotors' blue, the target's green), the .mp4 read back, the
flights deterministic and disturbed, and clear errors."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from reforma_jax import render, tasks
from reforma_jax.config import build_config
from reforma_jax.policy import Policy, export_policy
from reforma_jax.rl import networks
from reforma_jax.rundir import RunDir

W, H, STEPS = 160, 120, 8


def _run_dir(path, task="gate"):
    """A finished run's layout (config.json, policy_seed0.msgpack) holding a tiny exported policy."""
    cfg = build_config("tiny", {"method": "ppo", "task": task, "task.episode_s": 0.5})
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps(cfg.to_dict()))
    p = networks.init_params(jax.random.PRNGKey(3), tasks.OBS_DIM, 0, tasks.ACT_DIM, cfg.ppo.network)
    export_policy(RunDir(path).policy(0), Policy(p), {"task": task, "method": "ppo"})
    return path


def _masks(frame):
    """Boolean masks of the scene's distinctive colours in an RGB frame."""
    r, g, b = (frame[..., i].astype(np.int32) for i in range(3))
    return {"orange": (r > 1.5 * g) & (g > 2 * b) & (r > 80),  # the gate frame (0.9, 0.45, 0.1)
            "blue": (b > 2 * r) & (b > 2 * g) & (b > 80),  # rotors 1 and 2 (0.1, 0.1, 0.8)
            "green": (g > 2 * r) & (g > 2 * b) & (g > 80)}  # the target (0.1, 0.85, 0.2)


def _assert_not_blank(frame, gate=True):
    assert frame.shape == (H, W, 3) and frame.dtype == np.uint8
    assert frame.std() > 20, frame.std()  # not a flat image
    m = _masks(frame)
    assert m["blue"].sum() >= 2, "the drone's rotors are not in the frame"
    assert (m["orange"].sum() >= 100) == gate, m["orange"].sum()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return _run_dir(tmp_path_factory.mktemp("render") / "gate-tiny")


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # imageio's ffmpeg reader (fork + exec)
def test_cli_writes_a_video_of_real_frames(run, tmp_path):
    out = tmp_path / "flight.mp4"
    assert render.main([str(run), "--task", "gate", "--out", str(out), "--width", str(W), "--height", str(H),
                        "--steps", str(STEPS)]) == 0
    assert out.stat().st_size > 1000
    import imageio.v2 as imageio

    frames = np.stack(imageio.mimread(out))
    assert frames.shape == (STEPS + 1, H, W, 3)  # the start and one frame per policy step
    for f in frames[[0, -1]]:
        assert f.std() > 20 and _masks(f)["orange"].sum() >= 100  # survives H.264


def test_frames_show_drone_gate_target_and_differ(run, tmp_path):
    s = render.render_run(run, tmp_path / "frames", disturbance="none", width=W, height=H, steps=STEPS,
                          log=lambda *_: None)
    frames = s["frames_array"]
    assert s["backend"] in render.BACKENDS and s["frames"] == STEPS + 1 == len(frames)
    for f in frames:
        _assert_not_blank(f)
    assert any(_masks(f)["green"].sum() >= 1 for f in frames), "the target is never drawn"
    assert np.abs(frames[0].astype(int) - frames[-1]).max() > 50  # the drone (and the tracking camera) moved
    assert len(list((tmp_path / "frames").glob("frame*.png"))) == STEPS + 1  # no suffix: a PNG folder
    # a blank frame fails the check
    with pytest.raises(AssertionError):
        _assert_not_blank(np.zeros((H, W, 3), np.uint8))


def test_flights_are_deterministic_and_disturbed(run):
    cfg, policy = render.load_for_render(run)
    assert render.flight_task(cfg, "gate") == cfg.task_config()  # --task of the run's own: its overrides stay
    assert render.flight_task(cfg, "hover").max_steps == 480
    env = render.flight_env(cfg.task_config(), policy.history_len)
    a = render.fly(env, policy, steps=STEPS)
    b = render.fly(env, policy, steps=STEPS)
    n = render.fly(env, policy, disturbance="noiseX", steps=STEPS)  # the same compiled program
    np.testing.assert_array_equal(a.qpos, b.qpos)
    assert a.qpos.shape == (STEPS + 1, 7) and np.abs(n.qpos - a.qpos).max() > 1e-6
    gif = render.write_video(render.render_flight(n, W, H, trail=False), run.parent / "noise.gif", 48)
    assert gif.stat().st_size > 1000
    # the hover task has no gate: none is drawn
    hover = dataclasses.replace(a, gate=False)
    _assert_not_blank(render.render_flight(hover, W, H, max_frames=1)[0], gate=False)


def test_clear_errors(run, tmp_path, capsys, monkeypatch):
    assert render.main([str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert render.main([str(run), "--policy-seed", "3"]) == 2
    assert "no policy_seed3.msgpack" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        render.main([str(run), "--disturbance", "windX"])
    assert "unknown disturbance 'windX'; valid: none, noiseX" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        render.main([str(run), "--out", "f.avi"])
    assert "use .mp4, .gif" in capsys.readouterr().err
    render.gl_backend.cache_clear()
    try:
        monkeypatch.setenv("MUJOCO_GL", "wgl")
        with pytest.raises(render.RenderError, match="MUJOCO_GL='wgl'"):
            render.gl_backend()
        monkeypatch.delenv("MUJOCO_GL")
        monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
        monkeypatch.setattr(render, "_probe", lambda backend: "no display")
        with pytest.raises(render.RenderError, match="MUJOCO_GL is unset.*libosmesa6"):
            render.gl_backend()
    finally:
        render.gl_backend.cache_clear()
