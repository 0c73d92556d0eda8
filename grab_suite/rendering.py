"""Videos of episodes: frames from a named camera, contacts and slip drawn in.

    from grab_suite import suite, rendering
    env = suite.load('sphere_medium', 'stabilize_constant', task_kwargs={'random': 0})
    frames = rendering.render_episode(env, camera='close', episode_id=None)
    rendering.write_video(frames, 'grasp.mp4', fps=rendering.DEFAULT_FPS)

or ``grab-suite render --domain sphere_medium --task stabilize_constant --out grasp.mp4``.

What a frame shows, as far as MuJoCo's renderer allows:

* The arena's cameras (``front`` and ``close`` follow the grasp, ``overview``
  is fixed; see :mod:`grab_suite.entities.arena`).
* Contacts (``draw_contacts``): MuJoCo's own contact decorations, the
  ``mjVIS_CONTACTPOINT`` and ``mjVIS_CONTACTFORCE`` flags of ``mjvOption``:
  a disc at each contact point and an arrow for each contact force (sized by
  the arena: ``arena.FORCE_ARROW_M_PER_N``). The object is drawn
  half-transparent meanwhile (``OBJECT_ALPHA``), so that contacts on its far
  side show through.
* Slip predictions (``draw_slip``): each of the hand's 15 contact segments is
  tinted towards a glowing red (``SLIP_RGB``, ``SLIP_EMISSION``) in
  proportion to how soon slip is predicted for it,
  ``1 - slip_prediction`` (the task's observable: normalised time to
  predicted slip, 1 = none within the horizon), so an untinted segment has
  no slip coming and a fully red one is slipping now. The value is read from
  the timestep's observation when the task observes it (the ``slip`` tasks,
  as the policy sees it) and computed from the task's slip predictor
  otherwise (the ``_noslip`` tasks; one branch rollout per frame). The tint
  is applied to the scene's copy of each geom after MuJoCo has built the
  scene (``scene_callback``), so the model's colours are never changed.
* Text (``overlay``): the episode id, the episode time and the total
  hand-object normal force (as the task's ``hand_object_force``), written with
  Pillow (an imageio dependency) onto the frame.

Rendering reads the simulation and never changes it: an episode rendered
steps exactly as the same episode run without rendering.

Frames are taken at ``fps`` in episode time: frame ``k`` shows the first
control step at or after ``k / fps`` s, so ``fps`` can be at most the
control rate (100 Hz for the suite's 10 ms control step) and an episode of
``n`` control steps gives ``floor(n * control_timestep * fps) + 1`` frames
(the first one at the reset), played back in real time at ``fps``.
"""

from __future__ import annotations

import contextlib
import math
import os
import pathlib
import subprocess
import tempfile
from collections.abc import Callable, Mapping, Sequence
from fractions import Fraction

import dm_env
import imageio.v3 as iio
import imageio_ffmpeg
import mujoco
import numpy as np
from dm_control import composer
from dm_control.mujoco import engine, wrapper
from PIL import Image, ImageDraw, ImageFont

from grab_suite.fileio import atomic_path
from grab_suite.tasks import hand_object_normal_force, solve_constraint_forces

__all__ = [
    "DEFAULT_CAMERA",
    "DEFAULT_FPS",
    "DEFAULT_HEIGHT",
    "DEFAULT_WIDTH",
    "OBJECT_ALPHA",
    "POLICIES",
    "SLIP_EMISSION",
    "SLIP_RGB",
    "VIDEO_SUFFIXES",
    "Policy",
    "VideoWriteError",
    "baseline_policy",
    "check_video_path",
    "expected_frames",
    "render_episode",
    "resolve_policy",
    "slip_tint",
    "write_video",
]

Policy = Callable[[dm_env.TimeStep], np.ndarray]
"""Maps the latest timestep to the next action."""

DEFAULT_CAMERA = "close"
# 480 x 360 (4:3, like dm_control's default 320 x 240) keeps the fingers a
# few dozen pixels wide in the close view; both sides are even, as H.264's
# 4:2:0 chroma subsampling needs.
DEFAULT_WIDTH = 480
DEFAULT_HEIGHT = 360
# Playback rate (frames per second): the common video rate; 100 Hz, the
# control rate, is the highest a frame per control step allows.
DEFAULT_FPS = 30

# Named policies for ``render_episode(policy=...)`` and the CLI.
POLICIES = ("baseline",)

# The colour a contact segment takes when slip is predicted now (RGB, 0-1),
# and how much it then glows (MuJoCo emission, 0-1): a saturated, self-lit
# red, unlike the thumb's own matte brick red (0.85, 0.33, 0.31).
SLIP_RGB = (1.0, 0.0, 0.0)
SLIP_EMISSION = 0.6

# Opacity of the object while contacts are drawn: most contacts sit between
# a finger and the far side of the object, and show through it.
OBJECT_ALPHA = 0.5

# Container -> (writer, codec). H.264 (libx264, run through the ffmpeg binary
# of imageio-ffmpeg) plays everywhere; GIF goes through Pillow, which stores a
# frame's duration in whole centiseconds.
_WRITERS: Mapping[str, tuple[str, str | None]] = {
    ".mp4": ("ffmpeg", "libx264"),
    ".mkv": ("ffmpeg", "libx264"),
    ".mov": ("ffmpeg", "libx264"),
    ".gif": ("pillow", None),
}
VIDEO_SUFFIXES: tuple[str, ...] = tuple(_WRITERS)
# H.264 constant rate factor (0-51, lower is better): 25 is what imageio's
# default quality (5 of 10) gives, visually clean at a few hundred kB/min.
_H264_CRF = 25
# Characters of ffmpeg's error output quoted in an error message.
_STDERR_TAIL = 2000

# Overlay text: line height as a fraction of the frame height (13 px at
# 360), never below 10 px; the box behind it keeps 40% of the brightness.
_FONT_FRACTION = 1.0 / 28.0
_MIN_FONT_PX = 10
_TEXT_BOX_SHADE = 0.4

# Episode times are sums of control steps; this absorbs their rounding (s).
_TIME_TOLERANCE = 1e-9


def baseline_policy(env: composer.Environment) -> Policy:
    """The constant-force baseline (thesis Sec. 4.2) of the episode just reset.

    Returns the task's ``baseline_action`` (the action that holds the
    episode's initial joint forces, in the task's action mode) at every step.
    Call it after ``env.reset()``: the action belongs to that episode.
    """
    action = np.array(env.task.baseline_action, dtype=np.float64)

    def policy(timestep: dm_env.TimeStep) -> np.ndarray:
        del timestep  # the baseline does not look
        return action

    return policy


def resolve_policy(env: composer.Environment, policy: str | Policy) -> Policy:
    """A policy callable from a name in ``POLICIES`` or a callable (returned as is)."""
    if callable(policy):
        return policy
    if policy == "baseline":
        return baseline_policy(env)
    raise ValueError(f"unknown policy {policy!r}; valid: {', '.join(POLICIES)} or a callable")


def slip_tint(rgba: np.ndarray, slip_prediction: np.ndarray) -> np.ndarray:
    """Colours tinted towards ``SLIP_RGB`` by the imminence of predicted slip.

    Args:
      rgba: (N, 4) colours, one per contact segment.
      slip_prediction: (N,) normalised times to predicted slip (1 = none
        within the horizon, 0 = slipping now), as the task observes them.

    Returns:
      (N, 4) colours: ``rgb + (1 - slip_prediction) * (SLIP_RGB - rgb)``, the
      alpha unchanged; values outside [0, 1] are clipped.
    """
    rgba = np.asarray(rgba, dtype=np.float64)
    imminence = 1.0 - np.clip(np.asarray(slip_prediction, dtype=np.float64), 0.0, 1.0)
    if rgba.ndim != 2 or rgba.shape[1] != 4 or imminence.shape != (len(rgba),):
        raise ValueError(
            f"need (N, 4) colours and N predictions, got {rgba.shape} and {imminence.shape}"
        )
    tinted = rgba.copy()
    tinted[:, :3] += imminence[:, None] * (np.asarray(SLIP_RGB) - rgba[:, :3])
    return tinted


def _camera_id(physics: engine.Physics, camera: str | int) -> int:
    names = [physics.model.id2name(i, "camera") for i in range(physics.model.ncam)]
    if isinstance(camera, str):
        if camera not in names:
            raise ValueError(f"unknown camera {camera!r}; valid: {', '.join(names)}")
        return names.index(camera)
    if not -1 <= camera < len(names):
        raise ValueError(f"camera id {camera} out of range [-1, {len(names)})")
    return int(camera)


def _draw_text(frame: np.ndarray, lines: Sequence[str]) -> np.ndarray:
    """``lines`` written in the top-left corner on a darkened box (Pillow)."""
    height = frame.shape[0]
    size = max(_MIN_FONT_PX, round(height * _FONT_FRACTION))
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: one bitmap size only
        font = ImageFont.load_default()
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    text = "\n".join(lines)
    margin = max(2, size // 3)
    left, top, right, bottom = draw.multiline_textbbox((margin, margin), text, font=font)
    box = np.array(image)
    region = box[max(0, top - margin) : bottom + margin, max(0, left - margin) : right + margin]
    region[:] = (region * _TEXT_BOX_SHADE).astype(np.uint8)
    image = Image.fromarray(box)
    ImageDraw.Draw(image).multiline_text((margin, margin), text, font=font, fill=(255, 255, 255))
    return np.asarray(image)


class _FrameRenderer:
    """Renders the current state of a GraspStability environment, decorated."""

    def __init__(
        self,
        env: composer.Environment,
        camera: str | int,
        width: int,
        height: int,
        *,
        draw_contacts: bool,
        draw_slip: bool,
        overlay: bool,
    ) -> None:
        self._env = env
        task = env.task
        physics = env.physics
        self._scene_option = wrapper.MjvOption()  # dm_control wants its subclass
        self._scene_option.flags[mujoco.mjtVisFlag.mjVIS_CONTACTPOINT] = draw_contacts
        self._scene_option.flags[mujoco.mjtVisFlag.mjVIS_CONTACTFORCE] = draw_contacts
        self._draw_contacts = draw_contacts
        self._draw_slip = draw_slip
        self._overlay = overlay
        self._episode_id = task.episode.id
        self._predict = task.task_observables["slip_prediction"].observation_callable(
            physics, env.random_state
        )
        segments = physics.bind(task.hand.contact_geoms)
        self._segment_ids = np.array(segments.element_id)
        self._segment_rgba = np.array(segments.rgba)
        self._colours: dict[int, tuple[np.ndarray, float]] = {}
        self._object_ids = np.array(physics.bind(task.prop.collision_geoms).element_id)
        # Drawn see-through: the collision geoms and a decomposed mesh's visual one.
        self._object_drawn = np.array(
            physics.bind(task.prop.mjcf_model.find_all("geom")).element_id
        )
        self._hand_ids = np.array(
            physics.bind((task.hand.palm_geom, *task.hand.segment_geoms)).element_id
        )
        self._camera_id = _camera_id(physics, camera)
        self._width, self._height = width, height

    def _decorate(self, physics: engine.Physics, scene: mujoco.MjvScene) -> None:
        # scene_callback: runs after mjv_updateScene, before the scene is drawn.
        del physics  # the colours were worked out in render()
        for i in range(scene.ngeom):
            geom = scene.geoms[i]
            if geom.objtype != mujoco.mjtObj.mjOBJ_GEOM:
                continue
            if geom.objid in self._colours:
                geom.rgba[:], geom.emission = self._colours[geom.objid]
            elif geom.objid in self._object_drawn and self._draw_contacts:
                geom.rgba[3] = min(geom.rgba[3], OBJECT_ALPHA)

    def _slip_prediction(self, timestep: dm_env.TimeStep) -> np.ndarray:
        observation = timestep.observation or {}
        for key, value in observation.items():
            if key.endswith("slip_prediction"):
                return np.asarray(value, dtype=np.float64).reshape(-1)
        return np.asarray(self._predict(), dtype=np.float64).reshape(-1)

    def render(self, timestep: dm_env.TimeStep, time: float) -> np.ndarray:
        """The frame of the current state; ``time`` is the episode time (s)."""
        physics = self._env.physics
        if self._draw_contacts or self._overlay:
            # Contact forces are read from efc_force: make it match the
            # current contacts (a no-op for the next step, see the function).
            solve_constraint_forces(physics)
        if self._draw_slip:
            prediction = self._slip_prediction(timestep)
            colours = slip_tint(self._segment_rgba, prediction)
            glow = SLIP_EMISSION * (1.0 - np.clip(prediction, 0.0, 1.0))
            self._colours = {
                int(i): (c, float(e)) for i, c, e in zip(self._segment_ids, colours, glow)
            }
        frame = physics.render(
            self._height,
            self._width,
            camera_id=self._camera_id,
            scene_option=self._scene_option,
            scene_callback=self._decorate if self._draw_slip or self._draw_contacts else None,
        )
        if self._overlay:
            force = hand_object_normal_force(physics, self._hand_ids, self._object_ids)
            frame = _draw_text(
                frame, (self._episode_id, f"t = {time:.2f} s   grip force {force:.1f} N")
            )
        return frame


def render_episode(
    env: composer.Environment,
    *,
    policy: str | Policy = "baseline",
    camera: str | int = DEFAULT_CAMERA,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    fps: float = DEFAULT_FPS,
    episode_id: str | None = None,
    draw_contacts: bool = True,
    draw_slip: bool = True,
    overlay: bool = True,
    max_steps: int | None = None,
) -> list[np.ndarray]:
    """Resets ``env``, runs one episode with ``policy`` and returns its frames.

    Args:
      env: A grab_suite task environment (``suite.load``; a
        :class:`~grab_suite.tasks.GraspStability` task).
      policy: ``"baseline"`` (the constant initial joint forces, see
        :func:`baseline_policy`) or any callable from the latest
        ``dm_env.TimeStep`` to an action (e.g. a trained agent's actor).
      camera: A camera name of the arena (``front``, ``close``,
        ``overview``) or a camera id (-1: MuJoCo's free camera).
      width: Image width in pixels (at most ``arena.MAX_RENDER_SIZE``).
      height: Image height in pixels.
      fps: Frames per second of episode time, at most the control rate.
      episode_id: The episode to play (``Episode.id``); None draws one with
        the environment's random state. The choice applies to this reset
        only: later resets draw at random again.
      draw_contacts: Draw MuJoCo's contact points and contact forces.
      draw_slip: Tint the contact segments red by predicted slip imminence.
      overlay: Write the episode id, time and grip force on the frame.
      max_steps: Stop after this many control steps (None: run the episode
        to its end, a lost grasp or the end of the trajectory).

    Returns:
      The frames, (height, width, 3) uint8 arrays, the first at the reset.

    Raises:
      ValueError: an unknown episode id, camera or policy name, a bad size,
        ``fps`` or ``max_steps``.
    """
    if not (isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0):
        raise ValueError(f"width and height must be positive integers, got {width!r}, {height!r}")
    control_timestep = float(env.control_timestep())
    control_rate = 1.0 / control_timestep
    if not (fps > 0 and fps <= control_rate + _TIME_TOLERANCE):
        raise ValueError(
            f"fps must be in (0, {control_rate:g}] (at most a frame per control step), got {fps!r}"
        )
    if max_steps is not None and max_steps < 0:
        raise ValueError(f"max_steps must be >= 0 or None, got {max_steps!r}")
    if episode_id is not None:
        env.task.select_episode(episode_id)
    try:
        timestep = env.reset()
    finally:
        if episode_id is not None:
            env.task.select_episode(None)
    act = resolve_policy(env, policy)
    renderer = _FrameRenderer(
        env,
        camera,
        width,
        height,
        draw_contacts=draw_contacts,
        draw_slip=draw_slip,
        overlay=overlay,
    )
    frames = [renderer.render(timestep, 0.0)]
    steps = 0
    while not timestep.last() and (max_steps is None or steps < max_steps):
        timestep = env.step(act(timestep))
        steps += 1
        time = steps * control_timestep
        if time + _TIME_TOLERANCE >= len(frames) / fps:
            frames.append(renderer.render(timestep, time))
    return frames


def expected_frames(n_steps: int, control_timestep: float, fps: float) -> int:
    """How many frames ``render_episode`` returns for an episode of ``n_steps`` steps."""
    return math.floor(n_steps * control_timestep * fps + _TIME_TOLERANCE) + 1


def check_video_path(path: str | os.PathLike[str]) -> pathlib.Path:
    """``path`` as a Path if its suffix is a format ``write_video`` writes, else ValueError."""
    path = pathlib.Path(path)
    if path.suffix.lower() not in _WRITERS:
        raise ValueError(
            f"unknown video format {path.suffix!r} for {str(path)!r}; valid: "
            f"{', '.join(VIDEO_SUFFIXES)}"
        )
    return path


class VideoWriteError(OSError):
    """A video could not be written; the message names the target file."""


def _write_error(path: pathlib.Path, what: str, detail: bytes = b"") -> VideoWriteError:
    """The error for ``path``, with the encoder's output if any."""
    tail = detail.decode(errors="replace").strip()[-_STDERR_TAIL:]
    detail_text = f"\nThe encoder said:\n{tail}" if tail else ""
    return VideoWriteError(
        f"cannot write the video {path}: {what}; the previous file there, if any, is "
        f"unchanged. Check the free space and permissions of {path.parent}.{detail_text}"
    )


def _encode_ffmpeg(
    frames: Sequence[np.ndarray],
    temporary: pathlib.Path,
    fps: float,
    codec: str,
    path: pathlib.Path,
) -> None:
    """Pipes raw RGB frames through ffmpeg into ``temporary``; an error naming ``path`` if it fails.

    ffmpeg is run here rather than through imageio's writer, which ignores
    ffmpeg's exit status: a full disk would pass as a finished video.
    """
    height, width = np.shape(frames[0])[:2]
    rate = Fraction(fps).limit_denominator()  # 30000/1001 stays exact
    command = [
        imageio_ffmpeg.get_ffmpeg_exe(),
        "-y",
        "-loglevel",
        "error",
        "-f",
        "rawvideo",
        "-pix_fmt",
        "rgb24",
        "-s",
        f"{width}x{height}",
        "-r",
        str(rate),
        "-i",
        "-",
        "-an",
        "-vcodec",
        codec,
        "-pix_fmt",
        "yuv420p",  # 4:2:0, which every player decodes
        "-crf",
        str(_H264_CRF),
        # 4:2:0 needs even sides: pad an odd one by a black pixel.
        "-vf",
        "pad=ceil(iw/2)*2:ceil(ih/2)*2",
        str(temporary),
    ]
    # stderr goes to a file: a pipe left unread could fill and stall ffmpeg.
    with tempfile.TemporaryFile() as stderr:
        process = subprocess.Popen(
            command, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=stderr
        )
        assert process.stdin is not None
        try:
            try:
                for frame in frames:
                    process.stdin.write(np.ascontiguousarray(frame).tobytes())
            except BrokenPipeError:
                pass  # ffmpeg quit early; its exit status and output say why
            finally:
                with contextlib.suppress(BrokenPipeError):
                    process.stdin.close()
            status = process.wait()
        except BaseException:  # interrupted: leave no ffmpeg behind
            process.kill()
            process.wait()
            raise
        stderr.seek(0)
        output = stderr.read()
    if status != 0:
        raise _write_error(path, f"ffmpeg exited with status {status}", output)


def _check_written(temporary: pathlib.Path, n_frames: int, path: pathlib.Path, kind: str) -> None:
    """Reads the written file back: it must decode, with ``n_frames`` frames for ffmpeg."""
    if temporary.stat().st_size == 0:
        raise _write_error(path, "the encoder wrote an empty file")
    if kind == "ffmpeg":
        try:
            decoded, _ = imageio_ffmpeg.count_frames_and_secs(temporary)
        except (RuntimeError, ValueError, OSError) as e:
            raise _write_error(path, "the written file does not decode", str(e).encode()) from e
        if decoded != n_frames:
            raise _write_error(path, f"the written file holds {decoded} of {n_frames} frames")
        return
    # Pillow merges identical consecutive GIF frames, so only readability is checked.
    try:
        with Image.open(temporary) as image:
            for index in range(getattr(image, "n_frames", 1)):
                image.seek(index)
                image.load()
    except (OSError, ValueError, EOFError) as e:
        raise _write_error(path, "the written GIF does not read back", str(e).encode()) from e


def write_video(
    frames: Sequence[np.ndarray], path: str | os.PathLike[str], fps: float = DEFAULT_FPS
) -> pathlib.Path:
    """Writes frames to a video file, atomically, and returns its path.

    The video is written to a temporary file beside ``path``
    (:func:`grab_suite.fileio.atomic_path`), read back, and moved onto
    ``path`` only if the encoder succeeded and the file decodes (with every
    frame, for ffmpeg's formats). A reader never sees a half-written video,
    and a failed write (a full disk, a missing or unwritable folder) leaves
    an existing video as it was and no temporary file.

    Args:
      frames: (height, width, 3) uint8 images, all the same size. For H.264
        both sides should be even; an odd one is padded by a black pixel.
      path: Where to write; the suffix picks the format (``VIDEO_SUFFIXES``:
        H.264 in .mp4, .mkv or .mov, or an animated .gif). Missing parent
        folders are created.
      fps: Playback rate (frames per second).

    Raises:
      ValueError: no frames, frames of different shapes or not RGB uint8, an
        unknown suffix or a non-positive ``fps``.
      VideoWriteError: (an OSError) the video could not be written; the message
        names ``path``.
    """
    path = check_video_path(path)
    suffix = path.suffix.lower()
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    if len(frames) == 0:
        raise ValueError("no frames to write")
    shape = np.shape(frames[0])
    for i, frame in enumerate(frames):
        frame = np.asarray(frame)
        if frame.shape != shape or frame.dtype != np.uint8 or frame.ndim != 3 or shape[2] != 3:
            raise ValueError(
                f"frame {i}: need (height, width, 3) uint8 like frame 0 {shape}, got "
                f"{frame.shape} {frame.dtype}"
            )
    kind, codec = _WRITERS[suffix]
    try:
        with atomic_path(path) as temporary:
            if kind == "ffmpeg":
                _encode_ffmpeg(frames, temporary, fps, codec or "libx264", path)
            else:
                # Pillow takes each frame's duration in ms.
                iio.imwrite(
                    temporary,
                    np.stack([np.asarray(f) for f in frames]),
                    plugin="pillow",
                    duration=1000.0 / fps,
                    loop=0,
                )
            _check_written(temporary, len(frames), path, kind)
    except VideoWriteError:
        raise
    except OSError as e:
        # The folder could not be made or written to, or Pillow failed: the
        # message would name the folder or the temporary file, not the video.
        raise _write_error(path, str(e)) from e
    return path
