"""The policy process: loads the user's policy class and answers observations.

Run as ``python -m trifinger_cluster.policy_interface.policy_host --read-fd R
--write-fd W``. It is the only code that touches the user's policy object; the control
loop talks to it through :mod:`.wire` and never imports user code itself. Everything
the user prints goes to this process's stdout/stderr, which the worker captures.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
import time
import traceback
from typing import Any

import numpy as np

from . import quiet_imports
from .policy_base import ObservationType
from .spaces import (
    IMAGE_SHAPE,
    ObservationCodec,
    action_space,
    in_reference_key_order,
    policy_observation_space,
)
from .tasks import N_JOINTS, get_task
from .wire import FLAG_IMAGES, FLAG_WARM_UP, Channel, ChannelClosed, FrameKind

# Stages named in ERROR frames, so the worker can tell the user where it broke.
STAGE_IMPORT = "import"
STAGE_CONFIG = "get_policy_config"
STAGE_CONSTRUCTOR = "constructor"
STAGE_RESET = "reset"
STAGE_GET_ACTION = "get_action"
#: get_action returned something that is not 9 torques (the worker calls it invalid_action)
STAGE_INVALID_ACTION = "invalid_action"


#: The host looks for the next observation without pause from this long before it is
#: expected until this long after (then it blocks): woken by the loop's write instead,
#: the policy's CPU would first have to wake from idle, which cost the observation's
#: way ~0.07 ms more on a VM (bench/realtime_episode.py). At most ~1 ms of spinning
#: per step.
_ANTICIPATE_LEAD_S = 0.0005
_ANTICIPATE_LAG_S = 0.0005
#: Observations this far apart come at a steady pace worth anticipating (the realtime
#: clock: one per 20 ms); others are waited for blocked.
_STEADY_INTERVAL_S = (0.005, 0.2)


class ObservationPace:
    """When the next observation is due, from the last two arrivals.

    Off where the policy may share the loop's CPU (``--no-anticipation``: the fast
    clock pins both to one; or a single CPU allowed at all), as spinning there would
    take that CPU from the simulator."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and len(os.sched_getaffinity(0)) > 1
        self._last_s: float | None = None
        self.expected_s: float | None = None

    def arrived(self, when_s: float) -> None:
        if self._last_s is not None:
            interval = when_s - self._last_s
            steady = _STEADY_INTERVAL_S[0] <= interval <= _STEADY_INTERVAL_S[1]
            self.expected_s = when_s + interval if steady and self.enabled else None
        self._last_s = when_s

    def forget(self) -> None:
        """After a reset: the next episode's first observation keeps no pace."""
        self._last_s = self.expected_s = None

    def await_frame(self, channel: Channel) -> None:
        """Return around the expected arrival, having looked without pause near it."""
        if self.expected_s is None:
            return
        wait = self.expected_s - _ANTICIPATE_LEAD_S - time.perf_counter()
        if wait > 0 and channel.poll(wait):
            return
        until = self.expected_s + _ANTICIPATE_LAG_S
        while time.perf_counter() < until:
            if channel.poll(0.0):
                return


class PolicyStageError(Exception):
    def __init__(self, stage: str, message: str) -> None:
        super().__init__(message)
        self.stage = stage
        self.message = message


def load_policy_class(class_path: str) -> Any:
    module_name, _, class_name = class_path.rpartition(".")
    try:
        module = importlib.import_module(module_name)
    except Exception as error:
        traceback.print_exc()
        raise PolicyStageError(
            STAGE_IMPORT,
            f"cannot import module {module_name!r} of policy {class_path!r}: "
            f"{type(error).__name__}: {error}",
        ) from None
    policy_class = getattr(module, class_name, None)
    if not isinstance(policy_class, type):
        raise PolicyStageError(
            STAGE_IMPORT,
            f"module {module_name!r} has no class {class_name!r}; check the class path "
            f"{class_path!r} in trifinger.toml",
        )
    return policy_class


def action_to_wire(action: Any) -> np.ndarray:
    """Check the type and shape of what get_action returned; range is the loop's job."""
    if action is None:
        raise PolicyStageError(
            STAGE_INVALID_ACTION, f"get_action returned None; expected ({N_JOINTS},) joint torques"
        )
    try:
        array = np.asarray(action)
    except Exception as error:
        raise PolicyStageError(
            STAGE_INVALID_ACTION,
            f"get_action returned {type(action).__name__}, not an array: {error}",
        ) from None
    if array.dtype.kind not in "fiu":
        raise PolicyStageError(
            STAGE_INVALID_ACTION,
            f"get_action returned an array of dtype {array.dtype}; expected floating point "
            f"torques (float32 or float64)",
        )
    if array.shape != (N_JOINTS,):
        raise PolicyStageError(
            STAGE_INVALID_ACTION,
            f"get_action returned shape {array.shape}; expected ({N_JOINTS},) joint torques",
        )
    return array.astype(np.float64)


class PolicyHost:
    def __init__(self, channel: Channel, anticipate: bool = False) -> None:
        self.channel = channel
        self.policy: Any = None
        self.flatten_obs = True
        self.image_obs = False
        self.codec: ObservationCodec | None = None
        self.images: np.ndarray | None = None
        self.pace = ObservationPace(anticipate)

    def start(self, hello: dict[str, Any]) -> None:
        task = get_task(hello["task"])
        self.codec = ObservationCodec(task)
        policy_class = load_policy_class(hello["class_path"])
        try:
            config = policy_class.get_policy_config()
            self.flatten_obs = bool(config.flatten_obs)
            self.image_obs = bool(config.image_obs)
        except Exception as error:
            traceback.print_exc()
            raise PolicyStageError(
                STAGE_CONFIG, f"{hello['class_path']}.get_policy_config() raised {error!r}"
            ) from None
        space = policy_observation_space(task, self.flatten_obs, self.image_obs)
        try:
            self.policy = policy_class(action_space(), space, int(hello["episode_length"]))
        except Exception as error:
            traceback.print_exc()
            raise PolicyStageError(
                STAGE_CONSTRUCTOR,
                f"constructing {hello['class_path']} raised {type(error).__name__}: {error} "
                f"(see user_stderr.txt for the traceback)",
            ) from None

    def observation_from(self, flags: int, payload: bytes) -> ObservationType:
        assert self.codec is not None
        n_flat = self.codec.size * 8
        flat = np.frombuffer(payload, dtype=np.float64, count=self.codec.size).copy()
        if flags & FLAG_IMAGES:
            self.images = np.frombuffer(payload, dtype=np.uint8, offset=n_flat).reshape(IMAGE_SHAPE)
        if self.image_obs and self.images is None:
            # the loop sends a frame with every episode's first observation
            raise PolicyStageError(
                "protocol", "no camera images arrived with the first observation"
            )
        if self.flatten_obs:
            if self.image_obs:
                assert self.images is not None
                return flat, self.images.copy()
            return flat
        observation = self.codec.unflatten(flat)
        if self.image_obs:
            assert self.images is not None
            observation["camera_observation"]["images"] = self.images.copy()
        # A dict policy may iterate the dict: give it the reference's key order.
        return in_reference_key_order(observation)

    def serve(self) -> None:
        while True:
            self.pace.await_frame(self.channel)
            frame = self.channel.recv()
            if frame.kind is FrameKind.OBSERVATION and not frame.flags & FLAG_WARM_UP:
                self.pace.arrived(time.perf_counter())
            else:
                self.pace.forget()
            if frame.kind is FrameKind.SHUTDOWN:
                return
            if frame.kind is FrameKind.RESET:
                try:
                    self.policy.reset()
                except Exception as error:
                    traceback.print_exc()
                    raise PolicyStageError(
                        STAGE_RESET, f"policy.reset() raised {error!r}"
                    ) from None
                self.channel.send(FrameKind.ACK, frame.step)
            elif frame.kind is FrameKind.OBSERVATION:
                observation = self.observation_from(frame.flags, frame.payload)
                where = (
                    f"warm-up call {frame.step + 1} (before the first episode)"
                    if frame.flags & FLAG_WARM_UP
                    else f"step {frame.step}"
                )
                try:
                    action = self.policy.get_action(observation)
                except Exception as error:
                    traceback.print_exc()
                    raise PolicyStageError(
                        STAGE_GET_ACTION,
                        f"get_action raised {type(error).__name__}: {error} at {where} "
                        f"(see user_stderr.txt for the traceback)",
                    ) from None
                try:
                    wire_action = action_to_wire(action)
                except PolicyStageError as error:
                    # Name the step, as the loop's own action checks do.
                    raise PolicyStageError(error.stage, f"{where}: {error.message}") from None
                self.channel.send_arrays(FrameKind.ACTION, frame.step, wire_action)
            else:
                raise PolicyStageError("protocol", f"unexpected {frame.kind.name} frame")


def main(argv: list[str] | None = None) -> int:
    # before the user's module imports them: the robot's noise stays out of user_stderr.txt
    quiet_imports.install()
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--read-fd", type=int, required=True)
    parser.add_argument("--write-fd", type=int, required=True)
    parser.add_argument(
        "--no-anticipation",
        action="store_true",
        help="wait for observations blocked only (where the control loop shares this CPU)",
    )
    args = parser.parse_args(argv)
    channel = Channel(args.read_fd, args.write_fd)
    host = PolicyHost(channel, anticipate=not args.no_anticipation)
    step = 0
    try:
        hello = channel.recv().json()
        host.start(hello)
        channel.send_json(
            FrameKind.READY, {"flatten_obs": host.flatten_obs, "image_obs": host.image_obs}
        )
        host.serve()
    except PolicyStageError as error:
        with contextlib.suppress(ChannelClosed):
            channel.send_json(
                FrameKind.ERROR, {"stage": error.stage, "message": error.message}, step
            )
        return 1
    except ChannelClosed:
        return 0
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
