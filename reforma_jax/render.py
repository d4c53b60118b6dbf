"""Flight videos: `python -m reforma_jax.render RUN_DIR --task gate --disturbance learned --out flight.mp4`.

One deterministic episode of a run's exported policy (seed `--policy-seed`; the drone, start and disturbance
noise are a function of `--episode-seed`) is flown in JAX/MJX, its poses are recorded, and the frames are drawn
on the host by MuJoCo's offscreen OpenGL renderer from the same MJCF: the drone, the gate (gate task only; the
very boxes the collision test reads), the target (a green sphere) and the flown path (a cyan trail), seen by a
camera that tracks the drone (`--camera fixed`: a still view of the whole task). One frame per policy step, played
in real time (48 fps at 48 Hz) unless `--fps` says otherwise; the video ends at the first failure or at the time
limit.

Disturbances: `none`, `noiseX` … `randomZ` (the evaluation suite's), or `learned`: a fresh adversary is trained by
the shared PPO core against the frozen policy at α = `--alpha` (default α_train) with a small, stated budget
(`--adv-iters` PPO iterations × `--adv-envs` envs × `--adv-unroll` steps), then attacks deterministically.

OpenGL: MUJOCO_GL picks the backend (egl, osmesa or glfw). Unset, EGL is tried first (an NVIDIA GPU's driver, or
Mesa's software rasterizer on a CPU-only machine), then OSMesa, each in a throw-away subprocess, because PyOpenGL
cannot switch platforms inside a process once one has been loaded. Needs `pip install 'reforma_jax[render]'`
(imageio + imageio-ffmpeg, which bundles ffmpeg) for .mp4 (without them OpenCV, if installed, writes it); .gif
needs only Pillow; an output without a suffix is a folder of PNG frames.

    python -m reforma_jax.render runs/gate-reforma --disturbance learned --out flight.mp4
    python -m reforma_jax.render runs/hover-ppo --disturbance noiseX --out hover.gif --width 320 --height 240
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import importlib
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from reforma_jax import checkpoint, methods, prng, rundir, tasks
from reforma_jax.config import ALPHA_TRAIN, TrainConfig
from reforma_jax.policy import Policy, act_fn, load_policy
from reforma_jax.rl import attack, networks
from reforma_jax.rl.attack import AttackBudget
from reforma_jax.sim import quadrotor as Q
from reforma_jax.treeutil import index, stack

DISTURBANCES = ("none", "noiseX", "noiseY", "noiseZ", "randomX", "randomY", "randomZ", "learned")
BACKENDS = ("egl", "osmesa", "glfw")  # MUJOCO_GL values this module can render with
# A small adversary budget for a video (the evaluation suite's default is 60 × 2048 × 32 per seed, ×3 seeds).
VIDEO_BUDGET = AttackBudget(seeds=1, iterations=30, envs=512, unroll=32, minibatches=4)

TARGET_RGBA = (0.1, 0.85, 0.2, 0.9)
TRAIL_RGBA = (0.1, 0.8, 0.9, 1.0)
TRAIL_SEGMENTS = 120


class RenderError(RuntimeError):
    """Rendering cannot run here (no OpenGL backend, no video writer): the message says what to do."""


# --- the OpenGL backend ----------------------------------------------------------------------------------------
_INSTALL_HINT = ("Both need PyOpenGL (pip install pyopengl, a dependency of mujoco). EGL needs libEGL "
                 "(Debian/Ubuntu: libegl1; with an NVIDIA GPU the driver's libEGL_nvidia, "
                 "without one Mesa's libegl-mesa0); OSMesa needs libosmesa6. Then set MUJOCO_GL=egl or "
                 "MUJOCO_GL=osmesa (MUJOCO_GL=glfw needs a display).")


@contextlib.contextmanager
def _exec_without_fork_warning():
    """JAX warns on every fork; a subprocess that execs at once (our probe, ffmpeg) is safe."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        yield


def _probe(backend: str, timeout: float = 120.0) -> str | None:
    """Try to make a `backend` GL context in a subprocess → None if it works, else the error's last line."""
    code = f"import mujoco.{backend} as g; c = g.GLContext(16, 16); c.make_current(); c.free()"
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    env["MUJOCO_GL"] = backend
    try:
        with _exec_without_fork_warning():
            p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                               timeout=timeout)
    except subprocess.TimeoutExpired:
        return f"timed out after {timeout:.0f} s"
    if p.returncode == 0:
        return None
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else f"exit code {p.returncode}"


@functools.cache
def gl_backend() -> str:
    """The OpenGL backend to render with: MUJOCO_GL if set, else the first of egl, osmesa that works here.

    Sets MUJOCO_GL to the choice (so subprocesses agree). Raises `RenderError` naming what to install."""
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        if chosen not in BACKENDS:
            raise RenderError(f"MUJOCO_GL={chosen!r} cannot render offscreen here; use one of {', '.join(BACKENDS)} "
                              f"(or leave it unset to pick one automatically)")
        return chosen
    platform = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
    if platform in ("egl", "osmesa") and "OpenGL" in sys.modules:  # PyOpenGL is committed to it in this process
        os.environ["MUJOCO_GL"] = platform
        return platform
    errors = []
    for backend in ("egl", "osmesa"):
        err = _probe(backend)
        if err is None:
            os.environ["MUJOCO_GL"] = backend
            return backend
        errors.append(f"{backend}: {err}")
    raise RenderError("no offscreen OpenGL backend works here (MUJOCO_GL is unset; tried "
                      + "; ".join(errors) + "). " + _INSTALL_HINT)


def _gl_context(backend: str, width: int, height: int) -> Any:
    try:
        mod = importlib.import_module(f"mujoco.{backend}")
        ctx = mod.GLContext(width, height)
        ctx.make_current()
    except Exception as e:  # ImportError, RuntimeError, GLError: all mean "this backend does not work here"
        raise RenderError(f"cannot create a {backend} OpenGL context (MUJOCO_GL={backend}): "
                          f"{type(e).__name__}: {e}. {_INSTALL_HINT}") from e
    return ctx


# --- the recorded flight ---------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Flight:
    """A recorded deterministic episode: the drone's pose for every frame and what happened."""

    qpos: np.ndarray  # [F, 7] free-joint pose (pos, quat w x y z); frame 0 is the start, frame i after step i
    rewards: np.ndarray  # [F − 1]
    terminated: bool  # the episode ended in a failure (crash, gate frame, out of bounds)
    max_steps: int  # T_max of the task (the normalized return divides by it)
    target: np.ndarray  # [3]
    gate: bool
    ctrl_hz: int
    label: str = ""

    @property
    def steps(self) -> int:
        return len(self.rewards)

    @property
    def normalized_return(self) -> float:
        return float(self.rewards.sum() / self.max_steps)


@functools.lru_cache(maxsize=8)
def flight_env(task_cfg: tasks.TaskConfig, history_len: int, nominal: bool = False) -> tasks.Env:
    """The env a deployed policy is flown in (as `evaluate`: α from the condition, the history it reads).
    Memoized, so flights of one task share their compiled programs."""
    return tasks.Env(dataclasses.replace(task_cfg, alpha_range=(0.0, 0.0), alpha_norm=1.0, history_len=history_len,
                                         randomize=task_cfg.randomize and not nominal))


@functools.lru_cache(maxsize=8)
def _flight_program(env: tasks.Env, steps: int, with_adversary: bool):
    """jit(policy, adversary, key, disturbance, alpha) → (start pose [7], poses [T, 7], rewards [T], done [T],
    terminated [T]) of one env; the poses are those before any auto-reset."""
    step = jax.vmap(lambda s, a, aa, al, d: env.step(s, a, aa, al, d), in_axes=(0, 0, 0 if with_adversary else None,
                                                                              None, None))

    def program(policy: Policy, adversary, key, disturbance, alpha):
        act = act_fn(policy)
        s0 = jax.vmap(env.reset)(key[None])

        def body(s, _):
            a_adv = networks.deterministic_action(adversary, s.obs[:, :tasks.STATE_DIM]) if with_adversary else None
            s2 = step(s, act(s), a_adv, alpha, disturbance)
            return s2, (s2.final_obs[0, :7], s2.reward[0], s2.done[0], s2.terminated[0])

        _, out = jax.lax.scan(body, s0, None, length=steps)
        return (s0.obs[0, :7], *out)

    return jax.jit(program)


def train_adversary(env: tasks.Env, policy: Policy, alpha: float, budget: AttackBudget = VIDEO_BUDGET,
                    seed: int = 0) -> networks.ACParams:
    """The strongest of `budget.seeds` fresh adversaries trained against the frozen `policy` at α (the one learned
    attack, `rl.attack.learned_attack`, picked on 16 episodes of the env) → its parameters."""
    keys = jax.random.split(prng.stream(jax.random.PRNGKey(seed), "render/attack-episodes"), 16)
    res = attack.learned_attack(env, stack([policy]), alpha, budget, jax.random.PRNGKey(seed)[None], keys)
    return index(index(res.adversaries, 0), int(res.strongest[0]))


def fly(env: tasks.Env, policy: Policy, *, disturbance: str = "none", adversary: networks.ACParams | None = None,
        alpha: float = ALPHA_TRAIN, episode_seed: int = 0, steps: int | None = None) -> Flight:
    """Fly one deterministic episode (until the first failure, the time limit or `steps`) and record it."""
    if disturbance not in DISTURBANCES:
        raise ValueError(f"unknown disturbance {disturbance!r}; valid: {', '.join(DISTURBANCES)}")
    if disturbance == "learned" and adversary is None:
        raise ValueError("disturbance 'learned' needs a trained adversary (train_adversary)")
    T = env.cfg.max_steps if steps is None else int(steps)
    if T < 1:
        raise ValueError(f"steps must be >= 1, got {T}")
    learned = disturbance == "learned"
    dist = tasks.Disturbance.parse("none" if learned else disturbance)
    program = _flight_program(env, T, learned)
    start, poses, rewards, done, term = jax.device_get(
        program(policy, adversary if learned else None, jax.random.PRNGKey(episode_seed), dist, jnp.float32(alpha)))
    ends = np.flatnonzero(done)
    n = int(ends[0]) + 1 if len(ends) else T
    label = disturbance if not learned else f"learned adversary, alpha = {alpha:g}"
    return Flight(qpos=np.concatenate([start[None], poses[:n]]).astype(np.float64), rewards=rewards[:n],
                  terminated=bool(term[:n].any()), max_steps=env.cfg.max_steps,
                  target=np.asarray(env.cfg.target, np.float64), gate=env.cfg.gate, ctrl_hz=env.cfg.sim.ctrl_hz,
                  label=label)


# --- drawing ---------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class CameraSpec:
    mode: str = "track"  # "track": look at the drone, blended with the task's centre; "fixed": the centre only
    distance: float = 1.6
    azimuth: float = -120.0  # degrees; −90 looks along −y (the gate task's direction of flight)
    elevation: float = -20.0

    def __post_init__(self):
        if self.mode not in ("track", "fixed"):
            raise ValueError(f"unknown camera mode {self.mode!r}; valid: track, fixed")
        if not self.distance > 0:
            raise ValueError(f"camera distance must be > 0, got {self.distance}")


def render_mjcf() -> str:
    """The task MJCF plus a sky for the video (the simulated model has none: it needs no textures)."""
    xml = Q.ASSET.read_text()
    sky = ('<texture name="render_sky" type="skybox" builtin="gradient" rgb1="0.6 0.7 0.8" rgb2="0.2 0.22 0.25" '
           'width="256" height="256"/>')
    if "<asset>" not in xml:
        raise ValueError(f"{Q.ASSET} has no <asset> section")
    return xml.replace("<asset>", "<asset>\n    " + sky, 1)


class FrameRenderer:
    """MuJoCo's offscreen renderer over the task MJCF with our own GL context (`gl_backend`), so the backend is
    chosen here rather than by MUJOCO_GL at `import mujoco` time; extra geoms (target, trail) are added to the
    scene after `mjv_updateScene`."""

    def __init__(self, width: int = 640, height: int = 480, backend: str | None = None, max_geom: int = 2000,
                 shadow_size: int | None = None):
        import mujoco

        if width < 16 or height < 16:
            raise ValueError(f"image size must be at least 16 x 16, got {width} x {height}")
        self._mj = mujoco
        self.width, self.height = int(width), int(height)
        self.model = mujoco.MjModel.from_xml_string(render_mjcf())
        self.model.vis.global_.offwidth = max(self.width, self.model.vis.global_.offwidth)
        self.model.vis.global_.offheight = max(self.height, self.model.vis.global_.offheight)
        # MuJoCo's default 4096² shadow map dominates a software rasterizer's frame time; a video needs less
        self.model.vis.quality.shadowsize = int(shadow_size or (1024 if max(width, height) <= 320 else 2048))
        self.data = mujoco.MjData(self.model)
        self.backend = backend or gl_backend()
        self._ctx = _gl_context(self.backend, self.width, self.height)
        self._con = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self.scene = mujoco.MjvScene(self.model, maxgeom=max_geom)
        self.option = mujoco.MjvOption()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        # The MJCF's own "target" site marks hover's target; the task's target is drawn as a user geom instead.
        self.model.site_rgba[:, 3] = 0.0
        self._gate_geoms = np.flatnonzero(self.model.geom_bodyid == self.model.body("gate").id)
        self._gate_rgba = self.model.geom_rgba[self._gate_geoms].copy()

    def show_gate(self, show: bool):
        self.model.geom_rgba[self._gate_geoms] = self._gate_rgba
        if not show:
            self.model.geom_rgba[self._gate_geoms, 3] = 0.0

    def _add(self, kind: int, size, pos, rgba, mat=None) -> Any:
        if self.scene.ngeom >= self.scene.maxgeom:
            return None
        g = self.scene.geoms[self.scene.ngeom]
        mat = np.eye(3).ravel() if mat is None else mat
        self._mj.mjv_initGeom(g, kind, np.asarray(size, np.float64), np.asarray(pos, np.float64),
                              np.asarray(mat, np.float64), np.asarray(rgba, np.float32))
        self.scene.ngeom += 1
        return g

    def _line(self, a, b, width: float, rgba):
        g = self._add(self._mj.mjtGeom.mjGEOM_LINE, (width, 0, 0), a, rgba)
        if g is not None:
            self._mj.mjv_connector(g, self._mj.mjtGeom.mjGEOM_LINE, width, np.asarray(a, np.float64),
                                   np.asarray(b, np.float64))

    def render(self, qpos: np.ndarray, target: np.ndarray, lookat: np.ndarray, camera: CameraSpec,
               trail: np.ndarray | None = None, text: str = "") -> np.ndarray:
        """One RGB frame [H, W, 3] uint8 of the drone at `qpos` [7]."""
        mj = self._mj
        self._ctx.make_current()
        self.data.qpos[:] = qpos
        mj.mj_forward(self.model, self.data)
        self.camera.lookat[:] = lookat
        self.camera.distance, self.camera.azimuth, self.camera.elevation = (camera.distance, camera.azimuth,
                                                                            camera.elevation)
        mj.mjv_updateScene(self.model, self.data, self.option, None, self.camera, mj.mjtCatBit.mjCAT_ALL, self.scene)
        self._add(mj.mjtGeom.mjGEOM_SPHERE, (0.03, 0, 0), target, TARGET_RGBA)
        if trail is not None and len(trail) > 1:
            # lines (unlit, no shadow) of at most TRAIL_SEGMENTS pieces: capsules cost 10x a frame on llvmpipe
            stride = -(-(len(trail) - 1) // TRAIL_SEGMENTS)
            pts = np.concatenate([trail[:-1:stride], trail[-1:]])
            for a, b in zip(pts[:-1], pts[1:], strict=True):
                self._line(a, b, max(1.0, self.height / 240), TRAIL_RGBA)
        mj.mjr_render(self._rect, self.scene, self._con)
        if text and self.width >= 320:
            mj.mjr_overlay(mj.mjtFont.mjFONT_NORMAL, mj.mjtGridPos.mjGRID_TOPLEFT, self._rect, text, "", self._con)
        rgb = np.empty((self.height, self.width, 3), np.uint8)
        mj.mjr_readPixels(rgb, None, self._rect, self._con)
        return np.flipud(rgb)

    def close(self):
        if self._con is not None:
            self._ctx.make_current()
            self._con.free()
            self._con = None
            self._ctx.free()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def render_flight(flight: Flight, width: int = 640, height: int = 480, camera: CameraSpec = CameraSpec(),
                  max_frames: int | None = None, trail: bool = True, backend: str | None = None) -> np.ndarray:
    """The flight's frames [F, H, W, 3] uint8 (the first `max_frames` if given)."""
    n = len(flight.qpos) if max_frames is None else min(len(flight.qpos), int(max_frames))
    pos = flight.qpos[:, :3]
    start = flight.qpos[0, :3]
    centre = 0.5 * (start + flight.target)
    frames = np.empty((n, height, width, 3), np.uint8)
    with FrameRenderer(width, height, backend) as r:
        r.show_gate(flight.gate)
        for i in range(n):
            lookat = centre if camera.mode == "fixed" else 0.5 * (pos[i] + centre)
            ret = flight.rewards[:i].sum() / flight.max_steps
            text = f"{flight.label}   t = {i / flight.ctrl_hz:.2f} s   return {ret:.3f}"
            if flight.terminated and i == len(flight.qpos) - 1:
                text += "   FAILED"
            frames[i] = r.render(flight.qpos[i], flight.target, lookat, camera,
                                 trail=pos[:i + 1] if trail else None, text=text)
    return frames


def _write_mp4_cv2(frames: np.ndarray, out: Path, fps: float) -> bool:
    """Fallback .mp4 writer (MPEG-4 part 2) through OpenCV, where it is installed and imageio-ffmpeg is not."""
    try:
        import cv2
    except ImportError:
        return False
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        return False
    for f in frames:
        writer.write(np.ascontiguousarray(f[..., ::-1]))  # OpenCV wants BGR
    writer.release()
    return out.is_file() and out.stat().st_size > 0


def write_video(frames: np.ndarray, out: str | Path, fps: float) -> Path:
    """Write frames to .mp4 (imageio-ffmpeg's H.264, else OpenCV's MPEG-4 if installed), .gif (Pillow) or, for a
    path without a suffix, a folder of PNGs."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in ("", ".mp4", ".gif"):
        raise ValueError(f"unknown output format {out.suffix!r}: use .mp4, .gif or a folder (no suffix)")
    if suffix == ".mp4":
        out.parent.mkdir(parents=True, exist_ok=True)
        h, w = frames.shape[1:3]
        frames = frames[:, :h - h % 2, :w - w % 2]  # H.264 / yuv420p need even sizes
        try:
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401  (the bundled ffmpeg binary)
        except ImportError as e:
            if _write_mp4_cv2(frames, out, fps):
                return out
            raise RenderError(f"writing .mp4 needs imageio and imageio-ffmpeg: pip install 'reforma_jax[render]' "
                              f"({e}); or write a .gif") from None
        # macro_block_size 1: no rescaling of sizes that are not multiples of 16
        with _exec_without_fork_warning(), imageio.get_writer(out, fps=fps, codec="libx264", quality=8,
                                                             macro_block_size=1, ffmpeg_log_level="error") as writer:
            for f in frames:
                writer.append_data(f)
        return out
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    if suffix == ".gif":
        out.parent.mkdir(parents=True, exist_ok=True)
        images[0].save(out, save_all=True, append_images=images[1:], duration=max(1, round(1000 / fps)), loop=0)
        return out
    out.mkdir(parents=True, exist_ok=True)
    for i, im in enumerate(images):
        im.save(out / f"frame{i:04d}.png")
    return out


# --- CLI -------------------------------------------------------------------------------------------------------
def load_for_render(run_dir: str | Path, policy_seed: int = 0) -> tuple[TrainConfig, Policy]:
    """The run's config and the exported policy of seed `policy_seed`."""
    methods.check_config(rundir.RunDir(Path(run_dir)).config)  # a method of a module not imported: say so
    rd, cfg = rundir.open_run(run_dir)
    have, want = rd.require_policies(), rd.policy(policy_seed)
    if want not in have:
        raise checkpoint.CheckpointError(f"{rd.path} has no {want.name} (has {', '.join(p.name for p in have)})")
    return cfg, load_policy(want)[0]


def flight_task(cfg: TrainConfig, task: str | None = None) -> tasks.TaskConfig:
    """The run's own task config (its overrides included), or another task flown at the run's controller, physics
    and rates (a policy acts at the rate it was trained at)."""
    if task is None or task == cfg.task:
        return cfg.task_config()
    sim = {k: v for k, v in cfg.task_overrides if k in ("ctrl_hz", "physics_hz")}
    return tasks.task_config(task, controller=cfg.controller, physics=cfg.physics, **sim)


def render_run(run_dir: str | Path, out: str | Path, *, task: str | None = None, disturbance: str = "none",
               alpha: float = ALPHA_TRAIN, policy_seed: int = 0, episode_seed: int = 0, steps: int | None = None,
               nominal: bool = False, width: int = 640, height: int = 480, fps: float | None = None,
               camera: CameraSpec = CameraSpec(), trail: bool = True, budget: AttackBudget = VIDEO_BUDGET,
               adv_seed: int = 0, log=print) -> dict[str, Any]:
    """Render one deterministic episode of a run to `out`; returns a summary (and the frames under "frames")."""
    if disturbance not in DISTURBANCES:
        raise ValueError(f"unknown disturbance {disturbance!r}; valid: {', '.join(DISTURBANCES)}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    backend = gl_backend()  # fail before any compilation when no OpenGL works here
    cfg, policy = load_for_render(run_dir, policy_seed)
    task_cfg = flight_task(cfg, task)
    env = flight_env(task_cfg, policy.history_len, nominal)
    adversary = None
    t0 = time.perf_counter()
    if disturbance == "learned":
        log(f"training a fresh adversary at α = {alpha:g}: {budget.iterations} PPO iterations × {budget.envs} envs "
            f"× {budget.unroll} steps = {budget.env_steps:,} env steps …")
        adversary = train_adversary(env, policy, alpha, budget, adv_seed)
    flight = fly(env, policy, disturbance=disturbance, adversary=adversary, alpha=alpha, episode_seed=episode_seed,
                 steps=steps)
    t1 = time.perf_counter()
    frames = render_flight(flight, width, height, camera, trail=trail, backend=backend)
    t2 = time.perf_counter()
    path = write_video(frames, out, fps or flight.ctrl_hz)
    summary = {"out": str(path), "task": task_cfg.name, "disturbance": disturbance,
               "alpha": alpha if disturbance == "learned" else None, "policy_seed": policy_seed,
               "episode_seed": episode_seed, "steps": flight.steps, "frames": len(frames),
               "terminated": flight.terminated, "normalized_return": flight.normalized_return,
               "backend": backend, "fly_s": t1 - t0, "render_s": t2 - t1}
    log(f"{path}: {task_cfg.name}, {flight.label}, {flight.steps} steps "
        f"({'failed' if flight.terminated else 'no failure'}), normalized return {flight.normalized_return:.3f}; "
        f"{len(frames)} frames {width}x{height} via {backend} in {t2 - t1:.1f} s (flight {t1 - t0:.1f} s)")
    return {**summary, "frames_array": frames}


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m reforma_jax.render", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", metavar="RUN_DIR",
                    help="a finished run directory (train --out): its exported policy flies")
    ap.add_argument("--import", dest="imports", action="append", default=[], metavar="MODULE",
                    help=methods.IMPORT_HELP + " (the method of RUN_DIR)")
    ap.add_argument("--task", default=None, help="fly another task than the run's (hover, gate, hover-takeoff)")
    ap.add_argument("--disturbance", default="none", help=f"one of {', '.join(DISTURBANCES)}")
    ap.add_argument("--alpha", type=float, default=ALPHA_TRAIN, help="the learned adversary's α (default α_train)")
    ap.add_argument("--out", default="flight.mp4", help=".mp4, .gif, or a folder for PNG frames (no suffix)")
    ap.add_argument("--policy-seed", type=int, default=0, help="which seed's exported policy flies")
    ap.add_argument("--episode-seed", type=int, default=0, help="the episode's drone, start and noise")
    ap.add_argument("--steps", type=int, default=None, help="policy steps at most (default: the whole episode)")
    ap.add_argument("--nominal", action="store_true", help="fly the nominal CF2X instead of a randomized drone")
    ap.add_argument("--width", type=int, default=640, help="frame width in pixels (>= 16)")
    ap.add_argument("--height", type=int, default=480, help="frame height in pixels (>= 16)")
    ap.add_argument("--fps", type=float, default=None,
                    help="frames per second of the video (default: the policy rate, real time)")
    ap.add_argument("--camera", default="track", choices=("track", "fixed"),
                    help="track: look at the drone, blended with the task's centre; fixed: a still view of the task's "
                         "centre")
    ap.add_argument("--distance", type=float, default=CameraSpec.distance, help="camera distance (m)")
    ap.add_argument("--azimuth", type=float, default=CameraSpec.azimuth, help="camera azimuth (degrees)")
    ap.add_argument("--elevation", type=float, default=CameraSpec.elevation, help="camera elevation (degrees)")
    ap.add_argument("--no-trail", action="store_true", help="do not draw the flown path")
    ap.add_argument("--adv-iters", type=int, default=VIDEO_BUDGET.iterations, help="learned: PPO iterations")
    ap.add_argument("--adv-envs", type=int, default=VIDEO_BUDGET.envs, help="learned: envs per iteration")
    ap.add_argument("--adv-unroll", type=int, default=VIDEO_BUDGET.unroll, help="learned: steps per iteration")
    ap.add_argument("--adv-seed", type=int, default=0, help="learned: the adversary's seed")
    return ap


def _settings(args: argparse.Namespace) -> tuple[AttackBudget, CameraSpec]:
    """The learned adversary's budget and the camera from `args`, every option checked: ValueError names the bad one."""
    if args.disturbance not in DISTURBANCES:
        raise ValueError(f"unknown disturbance {args.disturbance!r}; valid: {', '.join(DISTURBANCES)}")
    if args.task is not None:
        tasks.task_config(args.task)
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    if not 0.0 <= args.alpha <= 1.0:
        raise ValueError(f"--alpha must be in [0, 1], got {args.alpha}")
    if args.fps is not None and not args.fps > 0:
        raise ValueError(f"--fps must be > 0, got {args.fps}")
    if Path(args.out).suffix.lower() not in ("", ".mp4", ".gif"):
        raise ValueError(f"--out {args.out!r}: use .mp4, .gif or a folder (no suffix)")
    minibatches = VIDEO_BUDGET.minibatches if (args.adv_envs * args.adv_unroll) % VIDEO_BUDGET.minibatches == 0 \
        else 1
    budget = AttackBudget(seeds=1, iterations=args.adv_iters, envs=args.adv_envs, unroll=args.adv_unroll,
                          minibatches=minibatches)
    camera = CameraSpec(args.camera, args.distance, args.azimuth, args.elevation)
    if args.width < 16 or args.height < 16:
        raise ValueError(f"--width and --height must be >= 16, got {args.width} x {args.height}")
    return budget, camera


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    try:
        methods.import_modules(args.imports)  # before the run's config is read: the method it names
        budget, camera = _settings(args)
    except ValueError as e:
        ap.error(str(e))
    try:
        render_run(args.run_dir, args.out, task=args.task, disturbance=args.disturbance, alpha=args.alpha,
                   policy_seed=args.policy_seed, episode_seed=args.episode_seed, steps=args.steps,
                   nominal=args.nominal, width=args.width, height=args.height, fps=args.fps, camera=camera,
                   trail=not args.no_trail, budget=budget, adv_seed=args.adv_seed)
    except (checkpoint.CheckpointError, RenderError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
