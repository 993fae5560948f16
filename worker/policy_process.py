"""The worker's side of the policy process: start it, talk to it, stop it.

The policy runs in its own process (later inside a sandbox) and is reached only
through :mod:`trifinger_cluster.policy_interface.wire`. Nothing it sends is trusted:
frames are size-checked, actions are checked by the control loop.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

from trifinger_cluster.policy_interface.policy_host import STAGE_INVALID_ACTION
from trifinger_cluster.policy_interface.tasks import N_JOINTS, Task
from trifinger_cluster.policy_interface.wire import (
    FLAG_IMAGES,
    Channel,
    ChannelClosed,
    ChannelTimeout,
    Frame,
    FrameKind,
    ProtocolError,
)

from .cpu_affinity import pin_in_child

#: Time for import and constructor of the user's policy (may load a model).
DEFAULT_STARTUP_TIMEOUT_S = 120.0
#: How long a single get_action may take before the policy counts as hung.
DEFAULT_STEP_TIMEOUT_S = 10.0
_SHUTDOWN_GRACE_S = 2.0


class PolicyFailure(RuntimeError):
    """The policy (user code) failed; ``stage`` says where, ``message`` what to fix."""

    def __init__(self, stage: str, message: str, kind: str) -> None:
        super().__init__(message)
        self.stage = stage
        self.message = message
        #: "error" (raised), "invalid_action" (returned something that is not 9 torques),
        #: "died" (process gone), "timeout"
        self.kind = kind


@dataclass
class PolicyInfo:
    flatten_obs: bool
    image_obs: bool


def policy_host_command(python: str = sys.executable) -> list[str]:
    return [python, "-m", "trifinger_cluster.policy_interface.policy_host"]


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def _describe_exit(returncode: int | None, sandboxed: bool = False) -> str:
    if returncode is None:
        return "still running"
    if returncode < 0:
        return f"killed by {_signal_name(-returncode)}"
    if sandboxed and 128 < returncode < 128 + signal.NSIG:
        # bubblewrap reports a child killed by signal N as exit code 128 + N
        return f"killed by {_signal_name(returncode - 128)} (sandbox exit code {returncode})"
    return f"exited with code {returncode}"


class PolicyProcess:
    """A running policy process and its channel."""

    def __init__(
        self,
        process: subprocess.Popen[bytes],
        channel: Channel,
        startup_timeout_s: float,
        step_timeout_s: float,
    ) -> None:
        self.process = process
        self.channel = channel
        self.startup_timeout_s = startup_timeout_s
        self.step_timeout_s = step_timeout_s
        self.info: PolicyInfo | None = None
        #: started through a sandbox wrapper, whose exit code encodes a signal as 128 + N
        self.sandboxed = False

    @classmethod
    def start(
        cls,
        task: Task,
        class_path: str,
        episode_length: int,
        *,
        python_path: Sequence[Path] = (),
        stdout: IO[bytes] | int | None = None,
        stderr: IO[bytes] | int | None = None,
        python: str = sys.executable,
        env: dict[str, str] | None = None,
        cwd: Path | None = None,
        wrap_command: Callable[[list[str]], tuple[list[str], Callable[[], None] | None]]
        | None = None,
        cpu: int | None = None,
        startup_timeout_s: float = DEFAULT_STARTUP_TIMEOUT_S,
        step_timeout_s: float = DEFAULT_STEP_TIMEOUT_S,
    ) -> PolicyProcess:
        """Spawn the policy process and wait until the policy is constructed."""
        to_policy_r, to_policy_w = os.pipe()
        from_policy_r, from_policy_w = os.pipe()
        child_env = dict(os.environ if env is None else env)
        if python_path:
            existing = child_env.get("PYTHONPATH")
            parts = [str(p) for p in python_path] + ([existing] if existing else [])
            child_env["PYTHONPATH"] = os.pathsep.join(parts)
        # One thread is what the policy gets on a robot PC; it also keeps timing honest.
        child_env.setdefault("OMP_NUM_THREADS", "1")
        command = [
            *policy_host_command(python),
            "--read-fd",
            str(to_policy_r),
            "--write-fd",
            str(from_policy_w),
        ]
        preexec_fn: Callable[[], None] | None = None
        if wrap_command is not None:
            command, preexec_fn = wrap_command(command)
        if cpu is not None:
            preexec_fn = pin_in_child(cpu, preexec_fn)
        try:
            process = subprocess.Popen(
                command,
                pass_fds=(to_policy_r, from_policy_w),
                stdin=subprocess.DEVNULL,
                stdout=stdout,
                stderr=stderr,
                env=child_env,
                preexec_fn=preexec_fn,
                cwd=cwd,
                start_new_session=True,
            )
        finally:
            os.close(to_policy_r)
            os.close(from_policy_w)
        channel = Channel(from_policy_r, to_policy_w)
        policy = cls(process, channel, startup_timeout_s, step_timeout_s)
        policy.sandboxed = wrap_command is not None
        try:
            policy._handshake(task, class_path, episode_length)
        except BaseException:
            policy.kill()
            raise
        return policy

    def _handshake(self, task: Task, class_path: str, episode_length: int) -> None:
        hello = {
            "task": task.name.value,
            "class_path": class_path,
            "episode_length": episode_length,
        }
        self._send_json(FrameKind.HELLO, hello)
        frame = self._recv(self.startup_timeout_s, "startup (import and constructor)")
        if frame.kind is FrameKind.READY:
            document = self._control_json(frame.payload)
            self.info = PolicyInfo(bool(document["flatten_obs"]), bool(document["image_obs"]))
            return
        self._raise_unexpected(frame.kind, frame.payload, "startup")

    def _control_json(self, payload: bytes) -> dict[str, object]:
        try:
            document = json.loads(payload.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise PolicyFailure(
                "protocol", "the policy process sent a malformed frame", "error"
            ) from None
        if not isinstance(document, dict):
            raise PolicyFailure("protocol", "the policy process sent a malformed frame", "error")
        return document

    def _raise_unexpected(self, kind: FrameKind, payload: bytes, stage: str) -> None:
        if kind is FrameKind.ERROR:
            document = self._control_json(payload)
            failed_stage = str(document.get("stage", stage))
            failure_kind = "invalid_action" if failed_stage == STAGE_INVALID_ACTION else "error"
            raise PolicyFailure(failed_stage, str(document.get("message", "")), failure_kind)
        raise PolicyFailure(
            "protocol", f"the policy process sent {kind.name} during {stage}", "error"
        )

    def _send_json(self, kind: FrameKind, document: object) -> None:
        try:
            self.channel.send_json(kind, document)
        except ChannelClosed:
            raise self._died("startup") from None

    def _died(self, stage: str) -> PolicyFailure:
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=1.0)
        return PolicyFailure(
            stage,
            f"the policy process {self.describe_exit()} during {stage} (see user_stderr.txt)",
            "died",
        )

    def _recv(self, timeout_s: float, stage: str) -> Frame:
        try:
            return self.channel.recv(timeout_s)
        except ChannelTimeout:
            raise PolicyFailure(
                stage, f"the policy did not answer within {timeout_s:g} s during {stage}", "timeout"
            ) from None
        except ChannelClosed:
            raise self._died(stage) from None
        except ProtocolError as error:
            raise PolicyFailure(
                stage, f"the policy process broke the protocol: {error}", "error"
            ) from None

    # -- per episode / per step ---------------------------------------------------
    def reset(self, episode_index: int) -> None:
        try:
            self.channel.send(FrameKind.RESET, episode_index)
        except ChannelClosed:
            raise self._died("reset") from None
        frame = self._recv(self.startup_timeout_s, "reset")
        if frame.kind is not FrameKind.ACK:
            self._raise_unexpected(frame.kind, frame.payload, "reset")

    def send_observation(self, step: int, flat: np.ndarray, images: np.ndarray | None) -> None:
        try:
            if images is None:
                self.channel.send_arrays(FrameKind.OBSERVATION, step, flat)
            else:
                self.channel.send_arrays(
                    FrameKind.OBSERVATION, step, flat, images, flags=FLAG_IMAGES
                )
        except ChannelClosed:
            raise self._died(f"step {step}") from None

    def action_ready(self, timeout_s: float) -> bool:
        return bool(self.channel.poll(timeout_s))

    def receive_action(self, step: int, timeout_s: float | None = None) -> np.ndarray:
        """The action for ``step`` as 9 float64 values (not yet range-checked)."""
        frame = self._recv(self.step_timeout_s if timeout_s is None else timeout_s, f"step {step}")
        if frame.kind is not FrameKind.ACTION:
            self._raise_unexpected(frame.kind, frame.payload, f"get_action at step {step}")
        if frame.step != step or len(frame.payload) != N_JOINTS * 8:
            raise PolicyFailure(
                "protocol",
                f"the policy process answered step {step} with a malformed action",
                "error",
            )
        return np.frombuffer(frame.payload, dtype=np.float64).copy()

    # -- stopping ----------------------------------------------------------------
    def shutdown(self) -> int | None:
        """Ask the policy to exit; kill it if it does not."""
        if self.process.poll() is None:
            with contextlib.suppress(ChannelClosed, OSError):
                self.channel.send(FrameKind.SHUTDOWN)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(timeout=_SHUTDOWN_GRACE_S)
        return self.kill()

    def kill(self) -> int | None:
        if self.process.poll() is None:
            try:
                # The whole session: a policy may have started children of its own.
                os.killpg(self.process.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                self.process.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(timeout=5.0)
        self.channel.close()
        return self.process.returncode

    def describe_exit(self) -> str:
        return _describe_exit(self.process.poll(), self.sandboxed)
