"""Episodes of a stored policy as animations: coin rooms side by side, or the LBF field.

Frames are drawn with matplotlib on the Agg canvas and written by Pillow (GIF),
or by imageio with its ffmpeg plugin (MP4, the `video` extra). Each frame shows
the step and every agent's return so far, so a GIF reads at a glance.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from envs import VecEnv
from envs.draw import Picture
from ppdac_core.config import ConfigError
from ppdac_core.running.policy import StoredPolicy, play

FORMATS = (".gif", ".mp4")
FRAME_MS = 200


@dataclass(frozen=True)
class Frame:
    """One copy's state before step `t` of its episode, and each agent's return so far."""

    episode: int
    t: int
    state: dict[str, np.ndarray]
    returns: np.ndarray


def check_format(out: Path) -> None:
    """Refuse an animation file name whose ending is not a format ppdac writes."""
    if out.suffix not in FORMATS:
        raise ConfigError(f"--out {str(out)!r}; allowed: a file ending in {' or '.join(FORMATS)}")


def record(policy: StoredPolicy, episodes: int, seed: int) -> list[Frame]:
    """Play `episodes` episodes in parallel copies and keep every copy's frames, episode after episode."""
    frames: list[list[Frame]] = [[] for _ in range(episodes)]

    def snapshot(env: VecEnv, t: int, running: np.ndarray, totals: np.ndarray) -> None:
        state = getattr(env, "state", None)
        if state is None:
            raise ConfigError(f"{policy.config.env_name} cannot be drawn: its backend keeps no array state; "
                              f"allowed: coin settings and LBF with backend = \"native\"")
        for k in np.flatnonzero(running):
            frame = Frame(int(k), t, {f.name: np.array(getattr(state, f.name)[k]) for f in dataclasses.fields(state)},
                          totals[k].copy())
            frames[k].append(frame)

    returns = play(policy, episodes, seed, before_step=snapshot)
    out: list[Frame] = []
    for k, episode in enumerate(frames):
        if episode:  # the episode, then its end with the last step's reward counted
            out += [*episode, dataclasses.replace(episode[-1], t=episode[-1].t + 1, returns=returns[k])]
    return out


def write_animation(frames: Sequence[Frame], policy: StoredPolicy, out: Path) -> Path:
    """Draw the frames and write them to `out` (.gif, or .mp4 with imageio-ffmpeg installed)."""
    check_format(out)
    writer = None
    if out.suffix == ".mp4":
        try:
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401  (the plugin imageio writes MP4 with)
        except ImportError:
            raise ConfigError("MP4 needs imageio and imageio-ffmpeg: pip install -e \".[video]\"; "
                              "or give --out a .gif") from None
        writer = imageio
    picture = Picture(policy.config.env, len(frames[0].returns))
    images = [picture.draw(frame.state, frame.returns, _title(frame, policy)) for frame in frames]
    out.parent.mkdir(parents=True, exist_ok=True)
    if writer is not None:
        writer.mimwrite(out, images, fps=1000 // FRAME_MS, macro_block_size=1)
        return out
    from PIL import Image

    first, *rest = [Image.fromarray(image) for image in images]
    first.save(out, save_all=True, append_images=rest, duration=FRAME_MS, loop=0)
    return out


def _title(frame: Frame, policy: StoredPolicy) -> str:
    return f"{policy.config.env_name} · run {policy.run_id} · episode {frame.episode + 1} · step {frame.t}"
