"""The worker's side of the policy process: start it, talk to it, stop it.

The policy runs in its own process (later inside a sandbox) and is reached only
through :mod:`trifinger_cluster.policy_interface.wire`. Nothing it sends is trusted:
frames are size-checked, actions are checked by the control loop.

Nothing it does with its pipes holds the worker either. Every write to it and every
read from it has a deadline: startup and reset have ``startup_timeout_s``, a step has
``step_timeout_s`` from the moment its observation is sent, for handing over the
observation and getting the action back together. A policy that misses one fails
(``PolicyFailure``, kind "timeout"). Every wait also looks at a stop predicate (cancel,
the job's wall time) at least every ``STOP_CHECK_INTERVAL_S`` and raises
:class:`PolicyStopped` once it is true. After either, or after garbage, the stream is
out of step and the process is killed at once. Only a policy that answered everything
gets SHUTDOWN and a grace to exit; one that reported its own error, the grace alone.

Why one file of about 550 lines: every read and write on the policy's pipes, with its
deadline and stop check, is in this one class, so the rule above can be checked here alone.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Literal

import numpy as np

from trifinger_cluster.policy_interface.policy_host import STAGE_INVALID_ACTION
from trifinger_cluster.policy_interface.tasks import N_JOINTS, Task
from trifinger_cluster.policy_interface.untrusted_text import safe_text
from trifinger_cluster.policy_interface.wire import (
    FLAG_IMAGES,
    FLAG_WARM_UP,
    STOP_CHECK_INTERVAL_S,
    Channel,
    ChannelClosed,
    ChannelStopped,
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
#: How long the robot holds still for an episode's first action (robot_interfaces'
#: first-action timeout; the RRC runner allowed 120 s). A model may compile on it.
DEFAULT_FIRST_ACTION_TIMEOUT_S = 120.0
_SHUTDOWN_GRACE_S = 2.0
#: How much of a policy's error message a job keeps (a traceback's last lines fit; the
#: whole of it is in user_stderr.txt), and of the stage it names.
MAX_POLICY_MESSAGE_CHARS = 4_000
MAX_STAGE_CHARS = 100
#: The SHUTDOWN frame goes to a policy that read everything sent so far: it fits at once.
_SHUTDOWN_SEND_S = 0.5
#: How long a vanished pipe end waits for the process's exit status (to name a signal).
_EXIT_STATUS_WAIT_S = 1.0

StopPredicate = Callable[[], bool]
#: "idle": answered everything sent to it; "busy": a request is unanswered, or the stream
#: is out of step (timeout, stop, garbage); "exiting": it reported an error and ends
PeerState = Literal["idle", "busy", "exiting"]


class PolicyFailure(RuntimeError):
    """The policy (user code) failed; ``stage`` says where, ``message`` what to fix."""

    def __init__(self, stage: str, message: str, kind: str) -> None:
        super().__init__(message)
        self.stage = stage
        self.message = message
        #: "error" (raised), "invalid_action" (returned something that is not 9 torques),
        #: "died" (process gone), "timeout"
        self.kind = kind


class PolicyStopped(Exception):
    """The job was told to stop (cancel, wall time) while it waited on the policy.

    Not the policy's fault; the caller ends the episode or job as cancelled."""

    def __init__(self, stage: str) -> None:
        super().__init__(f"stopped during {stage}")
        self.stage = stage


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
        should_stop: StopPredicate | None = None,
        first_action_timeout_s: float = DEFAULT_FIRST_ACTION_TIMEOUT_S,
    ) -> None:
        self.process = process
        self.channel = channel
        self.startup_timeout_s = startup_timeout_s
        self.step_timeout_s = step_timeout_s
        self.first_action_timeout_s = first_action_timeout_s
        #: looked at while waiting on the policy, unless a call brings its own
        self.should_stop = should_stop
        self.info: PolicyInfo | None = None
        #: started through a sandbox wrapper, whose exit code encodes a signal as 128 + N
        self.sandboxed = False
        self._peer: PeerState = "idle"
        #: when the current step's observation and action must have crossed the pipes
        self._step_deadline = 0.0
        #: the timeout that set it, and what a timeout message calls the wait
        self._step_timeout_s = step_timeout_s
        self._waiting_for = "step 0"
        #: the realtime clock's waits look at the stop predicate no more often than this
        self._next_stop_look = 0.0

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
        start_on: set[int] | None = None,
        startup_timeout_s: float = DEFAULT_STARTUP_TIMEOUT_S,
        step_timeout_s: float = DEFAULT_STEP_TIMEOUT_S,
        first_action_timeout_s: float = DEFAULT_FIRST_ACTION_TIMEOUT_S,
        should_stop: StopPredicate | None = None,
    ) -> PolicyProcess:
        """Spawn the policy process and wait until the policy is constructed.

        ``should_stop`` (cancel, wall time) is looked at during every wait on the policy,
        here and later; once true the wait raises :class:`PolicyStopped`.

        ``cpu`` pins the process to the CPU the loop shares with it (the fast clock);
        see :meth:`host_options`. ``start_on``: the CPUs it starts on instead (a job
        claimed ahead, off the CPU of the episode still running; moved to ``cpu`` by
        :func:`~.cpu_affinity.pin_process_tree` once the robot is its)."""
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
        command += cls.host_options(cpu)
        preexec_fn: Callable[[], None] | None = None
        if wrap_command is not None:
            command, preexec_fn = wrap_command(command)
        placement = start_on if start_on is not None else cpu
        if placement is not None:
            preexec_fn = pin_in_child(placement, preexec_fn)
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
        policy = cls(
            process, channel, startup_timeout_s, step_timeout_s, should_stop, first_action_timeout_s
        )
        policy.sandboxed = wrap_command is not None
        try:
            policy._handshake(task, class_path, episode_length)
        except BaseException:
            policy.kill()
            raise
        return policy

    @staticmethod
    def host_options(cpu: int | None) -> list[str]:
        """Options of the policy host. Unpinned, it looks for each observation without
        pause around its expected arrival (policy_host.ObservationPace: no wake-up from
        idle); pinned to the loop's CPU it waits blocked, leaving that CPU to the loop."""
        return [] if cpu is None else ["--no-anticipation"]

    def _handshake(self, task: Task, class_path: str, episode_length: int) -> None:
        hello = {
            "task": task.name.value,
            "class_path": class_path,
            "episode_length": episode_length,
        }
        stage = "startup (import and constructor)"
        deadline = time.monotonic() + self.startup_timeout_s
        self._send(
            FrameKind.HELLO,
            0,
            json.dumps(hello).encode("utf-8"),
            deadline,
            self.startup_timeout_s,
            stage,
            "the HELLO frame",
            None,
        )
        frame = self._recv(deadline, self.startup_timeout_s, stage, None)
        if frame.kind is FrameKind.READY:
            document = self._control_json(frame.payload, "startup")
            # .get: a READY without the keys is the policy's problem, not a KeyError of ours
            flatten, images = document.get("flatten_obs", True), document.get("image_obs", False)
            self.info = PolicyInfo(bool(flatten), bool(images))
            self._peer = "idle"
            return
        self._raise_unexpected(frame.kind, frame.payload, "startup")

    def _control_json(self, payload: bytes, stage: str) -> dict[str, object]:
        try:
            document = json.loads(payload.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            document = None
        if not isinstance(document, dict):
            raise PolicyFailure(
                "protocol", f"the policy process sent a malformed frame during {stage}", "error"
            )
        return document

    def _raise_unexpected(self, kind: FrameKind, payload: bytes, stage: str) -> None:
        if kind is FrameKind.ERROR:
            document = self._control_json(payload, stage)
            # the policy host sends ERROR on its way out: let it flush and exit
            self._peer = "exiting"
            # the policy's own words: made safe here, once, for every report they reach
            failed_stage = safe_text(str(document.get("stage", stage)), MAX_STAGE_CHARS)
            message = safe_text(str(document.get("message", "")), MAX_POLICY_MESSAGE_CHARS)
            failure_kind = "invalid_action" if failed_stage == STAGE_INVALID_ACTION else "error"
            raise PolicyFailure(failed_stage, message, failure_kind)
        raise PolicyFailure(
            "protocol", f"the policy process sent {kind.name} during {stage}", "error"
        )

    def _stop_predicate(self, should_stop: StopPredicate | None) -> StopPredicate | None:
        return self.should_stop if should_stop is None else should_stop

    def _send(
        self,
        kind: FrameKind,
        step: int,
        payload: bytes,
        deadline: float,
        timeout_s: float,
        stage: str,
        what: str,
        should_stop: StopPredicate | None,
    ) -> None:
        # From here until its answer is accepted, the policy owes us one: if anything
        # goes wrong before, the stream is out of step.
        self._peer = "busy"
        try:
            self.channel.send(
                kind,
                step,
                payload,
                deadline=deadline,
                should_stop=self._stop_predicate(should_stop),
            )
        except ChannelTimeout:
            raise self._not_reading(what, timeout_s, stage) from None
        except ChannelClosed:
            raise self._gone(stage) from None
        except ChannelStopped:
            raise PolicyStopped(stage) from None

    def _not_reading(self, what: str, timeout_s: float, stage: str) -> PolicyFailure:
        return PolicyFailure(
            stage,
            f"the policy process stopped reading its input: {what} could not be written "
            f"within {timeout_s:g} s during {stage}",
            "timeout",
        )

    def _gone(self, stage: str) -> PolicyFailure:
        """A pipe end of the policy's is closed: it died, or it closed the pipe itself."""
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=_EXIT_STATUS_WAIT_S)
        if self.process.poll() is None:
            return PolicyFailure(
                stage,
                f"the policy process closed its end of a pipe to the worker during {stage} "
                f"(the process was still running)",
                "error",
            )
        return self._died(stage)

    def _died(self, stage: str) -> PolicyFailure:
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=_EXIT_STATUS_WAIT_S)
        return PolicyFailure(
            stage,
            f"the policy process {self.describe_exit()} during {stage} (see user_stderr.txt)",
            "died",
        )

    def _recv(
        self, deadline: float, timeout_s: float, stage: str, should_stop: StopPredicate | None
    ) -> Frame:
        try:
            return self.channel.recv(
                deadline=deadline, should_stop=self._stop_predicate(should_stop)
            )
        except ChannelTimeout:
            raise PolicyFailure(
                stage, f"the policy did not answer within {timeout_s:g} s during {stage}", "timeout"
            ) from None
        except ChannelStopped:
            raise PolicyStopped(stage) from None
        except ChannelClosed:
            raise self._gone(stage) from None
        except ProtocolError as error:
            raise PolicyFailure(
                stage, f"the policy process broke the protocol during {stage}: {error}", "error"
            ) from None

    # -- per episode / per step ---------------------------------------------------
    def reset(self, episode_index: int, should_stop: StopPredicate | None = None) -> None:
        """Have the policy reset for episode ``episode_index`` (within ``startup_timeout_s``)."""
        try:
            self._reset(episode_index, should_stop)
        except (PolicyFailure, PolicyStopped):
            self._abandon_if_out_of_step()
            raise

    def _reset(self, episode_index: int, should_stop: StopPredicate | None) -> None:
        stage = f"reset of episode {episode_index}"
        deadline = time.monotonic() + self.startup_timeout_s
        self._send(
            FrameKind.RESET,
            episode_index,
            b"",
            deadline,
            self.startup_timeout_s,
            stage,
            "the RESET frame",
            should_stop,
        )
        frame = self._recv(deadline, self.startup_timeout_s, stage, should_stop)
        if frame.kind is not FrameKind.ACK:
            self._raise_unexpected(frame.kind, frame.payload, "reset")
        if frame.step != episode_index:
            raise PolicyFailure(
                "protocol",
                f"the policy process acknowledged the reset of episode {frame.step} during "
                f"the {stage}",
                "error",
            )
        self._peer = "idle"

    def send_observation(
        self,
        step: int,
        flat: np.ndarray,
        images: np.ndarray | None,
        should_stop: StopPredicate | None = None,
        first_action: bool = False,
        warm_up: bool = False,
    ) -> None:
        """Hand over the observation of ``step``; this starts the step's deadline: the
        step timeout, or for a ``first_action`` or a ``warm_up`` call (nothing is
        ticking against the policy) the first-action timeout. A warm-up's ``step`` is
        the call's index."""
        if warm_up:
            self._step_timeout_s = self.first_action_timeout_s
            self._waiting_for = f"warm-up call {step + 1} (before the first episode)"
        elif first_action:
            self._step_timeout_s = self.first_action_timeout_s
            self._waiting_for = f"step {step}, the episode's first action"
        else:
            self._step_timeout_s = self.step_timeout_s
            self._waiting_for = f"step {step}"
        self._step_deadline = time.monotonic() + self._step_timeout_s
        self._peer = "busy"
        arrays = (flat,) if images is None else (flat, images)
        flags = (FLAG_IMAGES if images is not None else 0) | (FLAG_WARM_UP if warm_up else 0)
        try:
            self._send_observation(step, arrays, flags, should_stop)
        except (PolicyFailure, PolicyStopped):
            self._abandon_if_out_of_step()
            raise

    def _send_observation(
        self,
        step: int,
        arrays: tuple[np.ndarray, ...],
        flags: int,
        should_stop: StopPredicate | None,
    ) -> None:
        try:
            self.channel.send_arrays(
                FrameKind.OBSERVATION,
                step,
                *arrays,
                flags=flags,
                deadline=self._step_deadline,
                should_stop=self._stop_predicate(should_stop),
            )
        except ChannelTimeout:
            raise PolicyFailure(
                f"step {step}",
                f"the policy process stopped reading its observations: the observation of "
                f"step {step} could not be written within {self._step_timeout_s:g} s",
                "timeout",
            ) from None
        except ChannelClosed:
            raise self._gone(f"step {step}") from None
        except ChannelStopped:
            raise PolicyStopped(f"step {step}") from None

    def action_ready(self, timeout_s: float) -> bool:
        """Whether the answer (or end of stream) is there within ``timeout_s``: blocks on
        the pipe, to the microsecond, and returns as soon as the policy writes."""
        return bool(self.channel.poll(timeout_s))

    def check_waiting(self, step: int, should_stop: StopPredicate | None = None) -> None:
        """For a clock that waits for the action in its own loop (realtime): raise the
        step timeout once the step is past its deadline, PolicyStopped once the stop
        predicate (looked at every STOP_CHECK_INTERVAL_S) is true."""
        now = time.monotonic()
        if now >= self._step_deadline:
            self._abandon_if_out_of_step()
            raise PolicyFailure(
                f"step {step}",
                f"the policy did not answer within {self._step_timeout_s:g} s during "
                f"{self._waiting_for}",
                "timeout",
            )
        if now >= self._next_stop_look:
            self._next_stop_look = now + STOP_CHECK_INTERVAL_S
            predicate = self._stop_predicate(should_stop)
            if predicate is not None and predicate():
                self._abandon_if_out_of_step()
                raise PolicyStopped(f"step {step}")

    def receive_action(self, step: int, should_stop: StopPredicate | None = None) -> np.ndarray:
        """The action for ``step`` as 9 float64 values (not yet range-checked), by the
        deadline :meth:`send_observation` set."""
        try:
            return self._receive_action(step, should_stop)
        except (PolicyFailure, PolicyStopped):
            self._abandon_if_out_of_step()
            raise

    def _receive_action(self, step: int, should_stop: StopPredicate | None) -> np.ndarray:
        frame = self._recv(
            self._step_deadline, self._step_timeout_s, self._waiting_for, should_stop
        )
        if frame.kind is not FrameKind.ACTION:
            self._raise_unexpected(frame.kind, frame.payload, f"get_action at step {step}")
        if frame.step != step:
            if frame.step < step:
                problem = f"sent a second answer to step {frame.step}"
            else:
                problem = f"answered step {frame.step} before it got that step's observation"
            raise PolicyFailure(
                "protocol",
                f"the policy process {problem} (step {step} was awaited)",
                "error",
            )
        if len(frame.payload) != N_JOINTS * 8:
            raise PolicyFailure(
                "protocol",
                f"the policy process answered step {step} with a malformed action of "
                f"{len(frame.payload)} bytes (expected {N_JOINTS} float64)",
                "error",
            )
        self._peer = "idle"
        return np.frombuffer(frame.payload, dtype=np.float64).copy()

    def _abandon_if_out_of_step(self) -> None:
        """After a failure or stop mid-exchange the stream is out of step and the process
        of no more use: kill it now, so a hung or spinning policy neither outlives the
        deadline nor takes the CPU it shares with the loop from the robot's reset and
        self-test. A policy that reported an error ("exiting") may still exit by itself."""
        if self._peer == "busy":
            self.kill()

    # -- stopping ----------------------------------------------------------------
    def shutdown(self) -> int | None:
        """Ask the policy to exit; kill it if it does not. A policy out of step (it timed
        out, broke the protocol, or the job stopped while it computed) was killed then.
        Safe to call more than once."""
        if self.process.poll() is None:
            if self._peer == "idle":
                with contextlib.suppress(ProtocolError, ChannelTimeout, OSError):
                    self.channel.send(
                        FrameKind.SHUTDOWN, deadline=time.monotonic() + _SHUTDOWN_SEND_S
                    )
                self._peer = "exiting"
            if self._peer == "exiting":
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.process.wait(timeout=_SHUTDOWN_GRACE_S)
        return self.kill()

    def kill(self) -> int | None:
        """Kill the process (group) and close the channel; safe to call more than once."""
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
