"""Options of a job that change what the robot records, shared by every side that names
them: the researcher's request, the robot's claim, the worker's order and a
data-collection campaign.

Action noise is the paper's way of making weak-policy datasets ("Benchmarking Offline
Reinforcement Learning on Real-Robot Hardware", appendix "Data Collection"): Gaussian
noise added by the robot's worker to the policy's torques, one draw per joint held for
``period_steps`` policy steps. The policy never sees it happen; the episode log keeps
both the applied and the policy's actions.
"""

from __future__ import annotations

import re

from pydantic import BaseModel, ConfigDict, Field

from ..tasks import MAX_EPISODE_STEPS, TORQUE_LIMIT_NM

#: the longest noise period: the longest episode
MAX_NOISE_PERIOD_STEPS = MAX_EPISODE_STEPS
#: a job of at most this many episodes gets episode videos unless it asks not to: a
#: debugging run, not a campaign's or a collection's bulk (rendering takes ~25 s of a
#: robot PC's idle time per Push episode, BENCHMARKS.md)
VIDEO_DEFAULT_MAX_EPISODES = 8


#: an episode video's artifact name, by the job's episode index: ``episode-000.mp4``
_VIDEO_NAME = "episode-{index:03d}.mp4"
_VIDEO_NAME_RE = re.compile(r"^episode-[0-9]{3,}\.mp4$")


def video_name(episode_index: int) -> str:
    """The artifact name of an episode's video (by the job's episode index)."""
    return _VIDEO_NAME.format(index=episode_index)


def is_video_name(name: str) -> bool:
    return bool(_VIDEO_NAME_RE.match(name))


def wants_videos(requested: bool | None, n_episodes: int) -> bool:
    """Whether a job renders episode videos: as asked, else by its size."""
    return n_episodes <= VIDEO_DEFAULT_MAX_EPISODES if requested is None else requested


class ActionNoise(BaseModel):
    """Gaussian action noise: standard deviation in Nm, resampled every
    ``period_steps`` policy steps (counted from each episode's first step)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    std_nm: float = Field(gt=0.0, le=TORQUE_LIMIT_NM, description="standard deviation, Nm")
    period_steps: int = Field(ge=1, le=MAX_NOISE_PERIOD_STEPS, description="policy steps")

    @classmethod
    def parse(cls, text: str) -> ActionNoise:
        """``"0.2:8"`` (Nm : steps), the command line's form; ValueError says what to fix."""
        std, sep, period = text.partition(":")
        if not sep:
            raise ValueError(
                f"noise {text!r} is not AMPLITUDE:PERIOD, e.g. 0.2:8 (0.2 Nm, every 8 steps)"
            )
        try:
            return cls(std_nm=float(std), period_steps=int(period))
        except ValueError as error:  # pydantic's ValidationError is a ValueError
            raise ValueError(
                f"noise {text!r}: the amplitude must be in (0, {TORQUE_LIMIT_NM}] Nm and the "
                f"period a whole number of steps in [1, {MAX_NOISE_PERIOD_STEPS}] ({error})"
            ) from None

    def __str__(self) -> str:
        return f"{self.std_nm:g}:{self.period_steps}"
