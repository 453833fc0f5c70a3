"""Recording one match as a video: the task rendered offscreen, marked where it was attacked, over a strip plot.

    from osrl_arena.env.video import record_match
    record = record_match(attacker, shield, victim, "match.mp4", seed=0, task="InvertedPendulum-v5", eps=0.3)

Every frame shows task step t (the state x_t the attacker perturbs and the victim acts on):

=======================  ============================================================================
part                     what
=======================  ============================================================================
render                   the task, rendered offscreen (MuJoCo with ``MUJOCO_GL=egl`` unless already set)
outer border             red when step t was attacked (x~_t != x_t), grey otherwise
inner border             yellow when the shield fired (its output != x~_t), grey otherwise
label (top left)         ``t=12/1000  attacked  detected`` (``clean`` when neither)
strip plot (beneath)     for a few observation features: true x (black), perceived x~ (red) and acted-on
                         (the shield's output, blue) over the whole episode; attacked steps shaded red,
                         detections marked yellow along the bottom; a cursor at step t
=======================  ============================================================================

The match is played twice through :func:`osrl_arena.play_episode` with the same seed: first without
rendering, for the trajectory the strip plot needs in full (its axes), then again rendering each step as
the victim acts, streaming frames to the file (a 1000-step episode would not fit in memory as frames).
Both plays must agree exactly, so the record returned is play_episode's for that seed; an agent with
randomness outside its seeded RNGs makes them differ and raises :class:`~osrl_arena.errors.ArenaError`.

``.mp4`` is written with imageio-ffmpeg (H.264, streamed), ``.gif`` with imageio's Pillow plugin, which
keeps every frame in memory until the end (about 1 MB a frame): use it for short clips (``--max-steps``).
Both need the ``video`` extra: ``pip install osrl-arena[video]``.
"""

from __future__ import annotations

import gc
import os
import sys
import warnings
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from osrl_arena.env.play import EpisodeRecord, play_episode
from osrl_arena.errors import ArenaError

VIDEO_SUFFIXES = (".mp4", ".gif")
#: Border colours (RGB): outer band = attacked, inner band = detected; grey where not.
CLEAN = (60, 60, 60)
ATTACKED = (220, 30, 30)
DETECTED = (255, 200, 0)
#: Width in pixels of each of the two border bands.
BAND = 6
#: H.264 in yuv420p wants sizes divisible by 2; ffmpeg's defaults work best at multiples of 16, so frames
#: are padded to that rather than letting imageio rescale them (which would blur the borders).
BLOCK = 16
# Drawing order: the shield's output under the perceived one, so that where the shield passes x~ on
# unchanged the red line stays visible on top of the blue.
SERIES = (("true_obs", "true x", "black", 1.4), ("shielded_obs", "acted on (shield output)", "tab:blue", 1.8),
          ("perturbed_obs", "perceived x~", "tab:red", 0.8))
#: Strip plot height: a header (title, legend), the x axis, and one panel per feature.
HEADER, FOOTER, PANEL = 34, 24, 66


def check_video_path(out: str | os.PathLike[str]) -> Path:
    """``out`` as a Path, or ArenaError unless it ends in .mp4/.gif, its folder exists and imageio is there."""
    path = Path(out)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise ArenaError(f"video file must end in {' or '.join(VIDEO_SUFFIXES)}, got {str(path)!r}")
    if not path.parent.is_dir():
        raise ArenaError(f"cannot write {path}: folder {path.parent} does not exist; create it first")
    try:
        import imageio  # noqa: F401
        if path.suffix.lower() == ".mp4":
            import imageio_ffmpeg  # noqa: F401
    except ImportError as err:
        raise ArenaError(f"writing {path.suffix} videos needs imageio and imageio-ffmpeg ({err}); "
                         "install them with `pip install osrl-arena[video]`") from err
    return path


#: Whether prepare_offscreen_gl() set MUJOCO_GL after mujoco had been imported (then it had no effect).
_GL_SET_TOO_LATE = False


def prepare_offscreen_gl() -> None:
    """Select EGL for MuJoCo's offscreen rendering unless ``MUJOCO_GL`` is set, then import mujoco.

    MuJoCo reads ``MUJOCO_GL`` once, when it is imported, so this must run before anything imports it.
    A backend whose library is missing (``MUJOCO_GL=osmesa`` without OSMesa) already fails at that import,
    and would later surface as some unrelated "cannot make task": here it becomes an ArenaError that says so.
    """
    global _GL_SET_TOO_LATE
    if "MUJOCO_GL" not in os.environ:
        _GL_SET_TOO_LATE = "mujoco" in sys.modules
        os.environ["MUJOCO_GL"] = "egl"
    try:
        import mujoco  # noqa: F401
    except Exception as err:  # noqa: BLE001 - the backends fail with ImportError, AttributeError, RuntimeError
        raise _gl_error(err) from err


def _gl_error(err: BaseException) -> ArenaError:
    gl = os.environ.get("MUJOCO_GL", "<unset>")
    late = " (set after mujoco was imported, so too late: set it in the shell)" if _GL_SET_TOO_LATE else ""
    return ArenaError(
        f"offscreen rendering failed with MUJOCO_GL={gl}{late}: {type(err).__name__}: {str(err).rstrip('.')}. Rendering needs EGL "
        "(Mesa's libEGL, e.g. `apt-get install libegl1`) and MUJOCO_GL=egl set before mujoco is imported; "
        "play without --video meanwhile"
    )


def _hide_failed_viewer_del(hook: Callable[[Any], None]) -> Callable[[Any], None]:
    """An unraisable hook that drops errors of gymnasium's MuJoCo viewers' ``__del__`` and passes on the rest.

    ``OffScreenViewer.__del__`` assumes its ``__init__`` succeeded; after a GL failure it raises
    AttributeError ('no attribute opengl_context'), which Python can only print.
    """

    def hide(unraisable: Any) -> None:
        obj = getattr(unraisable, "object", None)
        if "mujoco_rendering" in getattr(obj, "__module__", "") and "__del__" in getattr(obj, "__qualname__", ""):
            return
        hook(unraisable)

    return hide


def make_render_arena(**env_kwargs: Any) -> Any:
    """An :class:`~osrl_arena.env.arena.ArenaEnv` with ``render_mode="rgb_array"``, checked to render.

    GL failures (no EGL, a bad ``MUJOCO_GL``) become one ArenaError that says how to fix them.
    """
    prepare_offscreen_gl()
    from osrl_arena.env.arena import ArenaEnv

    arena, frame, failure = None, None, None
    previous_hook = sys.unraisablehook
    sys.unraisablehook = _hide_failed_viewer_del(previous_hook)
    try:
        try:
            arena = ArenaEnv(render_mode="rgb_array", **env_kwargs)
            with warnings.catch_warnings():
                # GLFW warns once per failed call before MuJoCo raises; the error below says it in one line.
                warnings.filterwarnings("ignore", module="glfw")
                arena.reset(seed=0)  # play_episode reseeds everything: this probe leaves no trace in the match
                frame = arena.render()
        except ArenaError:
            raise
        # MuJoCo loads its GL backend when first imported (inside gym.make): a bad MUJOCO_GL fails there, a
        # missing library or device at the first render (AttributeError, ImportError, mujoco.FatalError...).
        # Which exception comes depends on the backend, so every one becomes the same instruction.
        except Exception as err:  # noqa: BLE001
            # Without its traceback: the traceback's frames hold gymnasium's half-built OffScreenViewer, whose
            # __del__ then fails and prints a traceback of its own at exit, after our one-line error.
            failure = err.with_traceback(None)
        if failure is not None:
            if arena is not None:
                try:
                    arena.close()
                except Exception:  # noqa: BLE001 - closing a renderer without a GL context may fail too
                    pass
                arena = None
            gc.collect()
    finally:
        sys.unraisablehook = previous_hook
    if failure is not None:
        raise _gl_error(failure) from failure
    assert arena is not None
    if frame is None or np.asarray(frame).ndim != 3:
        arena.close()
        raise ArenaError(f"{arena.spec.task} rendered {type(frame).__name__}, not an RGB image; it cannot be recorded")
    return arena


def pick_features(trajectory: dict[str, np.ndarray], k: int = 3) -> list[int]:
    """The ``k`` features where the attack shows most: largest mean |x~ - x| relative to the feature's spread.

    With no perturbation at all, the ``k`` features that vary most. Ties go to the lower index.
    """
    x = np.asarray(trajectory["true_obs"], dtype=np.float64)
    xt = np.asarray(trajectory["perturbed_obs"], dtype=np.float64)
    k = min(int(k), x.shape[1])
    spread = x.std(axis=0) if len(x) > 1 else np.zeros(x.shape[1])
    moved = np.abs(xt - x).mean(axis=0)
    score = moved / (spread + 1e-8) if np.any(moved > 0) else spread
    score = np.where(np.isfinite(score), score, 0.0)
    return sorted(np.argsort(-score, kind="stable")[:k].tolist())


def strip_height(n_features: int) -> int:
    """The strip plot's natural height in pixels for ``n_features`` panels."""
    return HEADER + FOOTER + PANEL * n_features


class StripPlot:
    """True vs perceived vs acted-on features over an episode, drawn once; :meth:`at` adds a cursor.

    Args:
        trajectory: a recorded trajectory (``play_episode(..., record_trajectory=True).trajectory``).
        features: observation indices to plot (one panel each).
        width, height: pixels; :func:`strip_height` is the natural height.
        title: a line above the panels.
    """

    def __init__(self, trajectory: dict[str, np.ndarray], features: Sequence[int], width: int, height: int | None = None,
                 title: str = "") -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Patch

        n = len(trajectory["reward"])
        self.length = n
        self.features = list(features)
        height = strip_height(len(self.features)) if height is None else int(height)
        dpi = 100
        # A Figure with its own Agg canvas, not pyplot: no global state, no GUI backend.
        fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
        canvas = FigureCanvasAgg(fig)
        fig.subplots_adjust(left=0.11, right=0.98, top=1 - HEADER / height, bottom=FOOTER / height, hspace=0.12)
        axes = fig.subplots(len(self.features), 1, sharex=True, squeeze=False)[:, 0]
        steps = np.arange(n)
        attacked = np.asarray(trajectory["attacked"], bool)
        detected = np.asarray(trajectory["detected"], bool)
        for ax, i in zip(axes, self.features):
            for key, label, color, lw in SERIES:
                ax.plot(steps, np.asarray(trajectory[key])[:, i], color=color, lw=lw, label=label)
            band = ax.get_xaxis_transform()  # x in data, y in axes fraction
            ax.fill_between(steps, 0, 1, where=attacked, step="mid", transform=band, color="tab:red", alpha=0.12, lw=0)
            ax.fill_between(steps, 0, 0.1, where=detected, step="mid", transform=band, color="gold", alpha=0.9, lw=0)
            ax.set_ylabel(f"obs[{i}]", fontsize=7, labelpad=2)
            ax.tick_params(labelsize=6, length=2, pad=1)
            ax.margins(x=0)
        axes[0].set_xlim(-0.5, max(n - 0.5, 0.5))
        axes[-1].set_xlabel("step t", fontsize=7, labelpad=1)
        handles, labels = axes[0].get_legend_handles_labels()
        order = [labels.index(label) for _, label, _, _ in SERIES if label in labels]
        handles = [handles[i] for i in order] + [Patch(color="tab:red", alpha=0.2), Patch(color="gold")]
        labels = [labels[i] for i in order] + ["attacked", "detected"]
        fig.legend(handles, labels, loc="upper left", ncol=5, fontsize=6, frameon=False,
                   bbox_to_anchor=(0.0, 1 - 14 / height), handlelength=1.5, columnspacing=1.0)
        text = fig.text(0.01, 1 - 3 / height, title, fontsize=7, va="top", ha="left")
        canvas.draw()
        box = text.get_window_extent()
        if title and box.x1 > width - 3:  # shrink a long title to fit rather than cut it off
            text.set_fontsize(7 * (width - 3 - box.x0) / box.width)
            canvas.draw()
        drawn = np.asarray(canvas.buffer_rgba())[:, :, :3]
        # Agg sizes the canvas from figsize * dpi, which float rounding can leave a pixel short: fit it.
        h, w = height, int(width)
        self.base = np.full((h, w, 3), 255, dtype=np.uint8)
        self.base[: min(h, drawn.shape[0]), : min(w, drawn.shape[1])] = drawn[:h, :w]
        # Cursor geometry, in array coordinates (row 0 at the top; display y grows upwards).
        cols = axes[0].transData.transform(np.stack([steps, np.zeros(n)], axis=1))[:, 0] if n else np.zeros(0)
        self._cols = np.clip(np.round(cols).astype(int), 0, w - 1)
        top = axes[0].get_window_extent().y1
        bottom = axes[-1].get_window_extent().y0
        self._rows = slice(max(0, int(h - top)), min(h, int(np.ceil(h - bottom))))

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.base.shape  # type: ignore[return-value]

    def at(self, t: int) -> np.ndarray:
        """The plot with the cursor at step ``t``: a copy of the base image with a 2-pixel line painted in."""
        img = self.base.copy()
        c = self._cols[t]
        img[self._rows, max(0, c - 1) : c + 1] = (30, 160, 30)
        return img


class FrameComposer:
    """Frame t = the render inside its two border bands, the step label, and the strip plot beneath."""

    def __init__(self, trajectory: dict[str, np.ndarray], render_shape: tuple[int, ...],
                 features: Sequence[int], title: str = "") -> None:
        from PIL import ImageFont

        self.trajectory = trajectory
        self.render_h, self.render_w = int(render_shape[0]), int(render_shape[1])
        # The two bands around the render; the padding to BLOCK widens the outer band and lengthens the strip
        # plot, so the frame has no blank margins.
        self.width = -(-(self.render_w + 4 * BAND) // BLOCK) * BLOCK
        self.top_h = self.render_h + 4 * BAND
        self.height = -(-(self.top_h + strip_height(len(features))) // BLOCK) * BLOCK
        self.ox, self.oy = (self.width - self.render_w) // 2, 2 * BAND
        self.strip = StripPlot(trajectory, features, self.width, self.height - self.top_h, title=title)
        try:
            self.font = ImageFont.load_default(size=max(12, self.render_h // 30))
        except TypeError:  # Pillow < 10.1 has only the small bitmap font
            self.font = ImageFont.load_default()

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.height, self.width, 3)

    def frame(self, t: int, render: np.ndarray) -> np.ndarray:
        """The composed (H, W, 3) uint8 frame of step ``t`` from the task's ``render`` at that step."""
        from PIL import Image, ImageDraw

        attacked = bool(self.trajectory["attacked"][t])
        detected = bool(self.trajectory["detected"][t])
        out = np.empty(self.shape, dtype=np.uint8)
        out[: self.top_h] = ATTACKED if attacked else CLEAN
        ox, oy, h, w = self.ox, self.oy, self.render_h, self.render_w
        out[oy - BAND : oy + h + BAND, ox - BAND : ox + w + BAND] = DETECTED if detected else CLEAN
        r = np.asarray(render, dtype=np.uint8)[..., :3]
        if r.shape[:2] != (h, w):
            raise ArenaError(f"render size changed during the episode: {r.shape[:2]} after {(h, w)}")
        out[oy : oy + h, ox : ox + w] = r
        out[self.top_h :] = self.strip.at(t)
        # The label, drawn with Pillow on the render's top-left corner only (cheap: a small crop).
        box_h = self.font.size + 10 if hasattr(self.font, "size") else 22
        crop = Image.fromarray(out[oy : oy + box_h, ox : ox + min(w, 22 * box_h)])
        draw = ImageDraw.Draw(crop)
        parts = [(f"t={t}/{self.strip.length}", (255, 255, 255))]
        parts += [("attacked", ATTACKED)] if attacked else []
        parts += [("detected", DETECTED)] if detected else []
        parts += [] if attacked or detected else [("clean", (200, 200, 200))]
        x = 5
        widths = [draw.textlength(text + "  ", font=self.font) for text, _ in parts]
        draw.rectangle([0, 0, min(crop.width - 1, int(x + sum(widths))), box_h - 1], fill=(0, 0, 0))
        for (text, color), w in zip(parts, widths):
            draw.text((x, 4), text, fill=color, font=self.font)
            x += w
        out[oy : oy + box_h, ox : ox + crop.width] = np.asarray(crop)
        return out


class _RenderingVictim:
    """The victim, calling ``on_step()`` before each action: then the task shows x_t, the state acted on.

    play_episode calls the victim exactly once per task step, after the attacker and the shield, so this
    is a per-step hook that leaves play_episode itself untouched. Attackers that query the victim (FGSM,
    PGD) hold the victim itself, not this wrapper, so they never trigger it.
    """

    def __init__(self, victim: Any, on_step: Callable[[], None]) -> None:
        self._victim = victim
        self._on_step = on_step
        self.role = getattr(victim, "role", "victim")
        self.name = getattr(victim, "name", "")

    @property
    def spec(self) -> Any:
        return getattr(self._victim, "spec", None)

    def setup(self, spec: Any) -> None:
        self._victim.setup(spec)

    def reset(self, seeds: Any) -> None:
        self._victim.reset(seeds)

    def observe(self, info: dict[str, Any]) -> None:
        if hasattr(self._victim, "observe"):
            self._victim.observe(info)

    def act(self, obs: np.ndarray) -> np.ndarray:
        self._on_step()
        return self._victim.act(obs)


def _same(a: EpisodeRecord, b: EpisodeRecord) -> bool:
    scalars = (a.return_, a.length, a.attacked_steps, a.detections, a.terminated)
    if scalars != (b.return_, b.length, b.attacked_steps, b.detections, b.terminated):
        return False
    ta, tb = a.trajectory or {}, b.trajectory or {}
    return ta.keys() == tb.keys() and all(np.array_equal(ta[k], tb[k]) for k in ta)


def _open_writer(path: Path, fps: float) -> Any:
    import imageio.v2 as iio

    if path.suffix.lower() == ".gif":
        # The Pillow plugin takes a frame's duration in milliseconds.
        return iio.get_writer(path, mode="I", duration=1000.0 / fps, loop=0)
    # macro_block_size=1: frames are already padded to BLOCK, so imageio must not resize them again.
    return iio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=1, ffmpeg_log_level="error")


def record_match(
    attacker: Any,
    shield: Any,
    victim: Any,
    out: str | os.PathLike[str],
    seed: int = 0,
    *,
    env: Any = None,
    fps: float = 30.0,
    features: Sequence[int] | None = None,
    n_features: int = 3,
    title: str = "",
    **env_kwargs: Any,
) -> EpisodeRecord:
    """Play one seeded match and write it as a video to ``out`` (``.mp4`` or ``.gif``); return its record.

    Args:
        attacker, shield, victim: agents, as for :func:`osrl_arena.play_episode`.
        out: the video file; its folder must exist.
        seed: the episode seed; the record equals ``play_episode(..., seed=seed)``'s.
        env: an arena made with ``render_mode="rgb_array"`` (see :func:`make_render_arena`); otherwise one
            is made from ``env_kwargs`` (task, eps, attack_rate, schedule, max_episode_steps, ...).
        fps: frames (task steps) per second of video.
        features: observation indices for the strip plot; default :func:`pick_features` (``n_features``).
        title: a line above the strip plot.

    Returns:
        The episode's record, with its trajectory; it has one frame per step (``record.length`` frames).

    Raises:
        ArenaError: a bad path, fps or feature index, a GL that cannot render offscreen, or a match that
            does not replay identically from its seed.
    """
    path = check_video_path(out)
    if not fps > 0:
        raise ArenaError(f"fps must be > 0, got {fps!r}")
    own = env is None
    arena = make_render_arena(**env_kwargs) if own else env
    if getattr(arena, "render_mode", None) != "rgb_array":
        raise ArenaError("record_match needs an arena made with render_mode='rgb_array' (or pass no env)")
    try:
        first = play_episode(attacker, shield, victim, seed=seed, env=arena, record_trajectory=True)
        traj = first.trajectory
        assert traj is not None
        n = arena.spec.obs_dim
        if features is None:
            features = pick_features(traj, n_features)
        bad = [i for i in features if not 0 <= int(i) < n]
        if bad or not features:
            raise ArenaError(f"features must be indices in [0, {n}) (the task has {n} observation features), got {list(features)}")
        if first.length == 0:
            raise ArenaError("the episode has no steps, so there is nothing to record")
        probe = np.asarray(arena.render())
        composer = FrameComposer(traj, probe.shape, [int(i) for i in features], title)
        writer = _open_writer(path, fps)
        step = [0]

        def on_step() -> None:
            t = step[0]
            if t < first.length:  # a diverging replay could run longer; the comparison below reports it
                writer.append_data(composer.frame(t, arena.render()))
            step[0] += 1

        try:
            second = play_episode(attacker, shield, _RenderingVictim(victim, on_step), seed=seed, env=arena,
                                  record_trajectory=True)
        finally:
            writer.close()
    finally:
        if own:
            arena.close()
    if not _same(first, second):
        raise ArenaError(
            f"the match did not replay identically from seed {seed} (return {first.return_} then {second.return_}), "
            f"so {path} may not show the recorded episode: some agent draws randomness outside its seeded RNGs"
        )
    return first


def save_frame_png(video: str | os.PathLike[str], index: int, png: str | os.PathLike[str]) -> None:
    """Write frame ``index`` of ``video`` to ``png`` (to look at one frame)."""
    import imageio.v3 as iio3

    iio3.imwrite(png, iio3.imread(video, index=index))
