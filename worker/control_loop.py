"""The fixed observation-delay control loop: one episode of a policy on a robot.

Robot ticks at 1 kHz; one policy step is ``TICKS_PER_STEP`` = 20 ticks; the delay
``d`` is 10 ticks (Push) or 2 (Lift). Semantics are those of
``trifinger_rl_datasets.SimTriFingerCubeEnv.step``, plus honest lateness::

    tick       t_obs            t_obs+d                         t_obs+20
    on time    |-- a(k-1) ------|------------- a(k) -------------|  obs(k+1)
    late by x  |-- a(k-1) ---------------|-------- a(k) ---------|  x ticks recorded
    > 1 step   |-- a(k-1) held until a(k) arrives at t_a --------->|  a(k) at t_a+1,
                                                                      obs(k+1) at t_a+1

In ticks: a(k-1) is applied on t_obs+1 .. max(t_obs+d, t_a), a(k) from there until
max(t_obs+20, t_a+1), where observation k+1 is taken. ``t_a`` is the tick by which
the action had arrived: on the ``realtime`` clock the robot keeps ticking while the
policy thinks; on the ``fast`` clock the simulator waits, and the policy's measured
compute time, rounded up to whole ticks, is charged as ticks (``t_a = t_obs +
ceil(latency)``), so a slow policy is penalised as on hardware. With charging off the
loop is the reference's and bit-reproducible.

The first action of an episode is awaited as ``robot_interfaces`` does: the robot holds
its start pose until it arrives, within the first-action timeout (a model may compile
on its first call), and the episode's clock starts then::

    first      |-- hold ... (no step deadline, not charged) ...-->| a(0) arrives at t_a
               t_obs(0) := max(t_obs, t_a - d): a(0) from t_a+1 .. t_obs(0)+20, on time

so lateness counts from step 1. Before the first episode the loop can also warm the
policy up (:meth:`ControlLoop.warm_up`): a few calls on the first observation, whose
actions are thrown away before ``reset()``, so a JIT's first calls (TorchScript
profiles its first two) never land in an episode.

Each step runs in a fixed order: observe (and record the camera frame, when the job
records images) -> hand to the policy -> wait for the action (the robot repeats the
last one meanwhile) -> check the action -> add the job's action noise, if any -> check
the robot -> apply -> log. The episode always ends with the robot at zero torque on
failure, and its end is an :class:`~.records.EpisodeEnd`, never an exception escaping
the loop.

The stop predicate (cancel, wall time) is looked at before every step and, while the
loop waits on the policy (handing over an observation, waiting for its action), at
least every ``STOP_CHECK_INTERVAL_S``: a stop ends the episode ``CANCELLED`` within a
fraction of a second whatever the policy does with its pipes.

Two options of a job change what is applied and what is logged, never what the policy
is asked (``docs/design.md``, "Action noise and recorded images"):

* **action noise** (:mod:`.action_noise`): the policy's checked action plus the
  episode's noise, clipped to the torque limit, is applied, logged as ``actions`` and
  shown as the next observation's ``action`` (as a robot reports the applied action);
  the policy's own is logged as ``policy_actions``;
* **recorded images**: the camera frame each observation showed, encoded once per frame
  (:class:`CameraRecorder`), outside the time the policy is charged for.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from trifinger_cluster.datasets.camera_images import N_CAMERAS, encode_frame
from trifinger_cluster.datasets.records import CameraRecording, EpisodeEnd, EpisodeRecord, Goal
from trifinger_cluster.policy_interface.protocol.job_options import ActionNoise
from trifinger_cluster.policy_interface.protocol.names import ClockMode
from trifinger_cluster.policy_interface.spaces import ObservationCodec
from trifinger_cluster.policy_interface.tasks import (
    N_JOINTS,
    TICKS_PER_SECOND,
    TICKS_PER_STEP,
    TORQUE_LIMIT_NM,
    Task,
)

from .action_noise import EpisodeActionNoise, episode_noise_seed
from .backend import Action, CameraObservation, RobotBackend, RobotError, zero_torque
from .metrics import reward
from .observation import ObservationBuilder
from .pacing import PacedRobot
from .policy_process import PolicyFailure, PolicyProcess, PolicyStopped, StopPredicate

__all__ = ["ClockMode"]  # re-exported: the loop's callers name the clock through it

#: The reference refuses actions outside its float32 action space; so do we.
_TORQUE_LOW = np.float32(-TORQUE_LIMIT_NM)
_TORQUE_HIGH = np.float32(TORQUE_LIMIT_NM)


@dataclass
class ActionArrival:
    values: np.ndarray
    latency_s: float
    #: the last tick that still had to run with the previous action
    arrival_tick: int


class FastClock:
    """Ticks as fast as the simulator allows; charges the policy's compute time."""

    def __init__(self, charge_policy_time: bool = True) -> None:
        self.charge_policy_time = charge_policy_time

    def await_action(
        self,
        robot: RobotBackend,
        policy: PolicyProcess,
        step: int,
        t_obs: int,
        previous: Action,
        sent_s: float,
        should_stop: StopPredicate | None = None,
        first_action: bool = False,
    ) -> ActionArrival:
        values = policy.receive_action(step, should_stop)
        latency_s = time.perf_counter() - sent_s
        # the robot holds still for the first action: nothing to charge
        charged = self.charge_policy_time and not first_action
        ticks = math.ceil(latency_s * TICKS_PER_SECOND) if charged else 0
        return ActionArrival(values, latency_s, t_obs + ticks)


#: Policy calls before the first episode (TorchScript's profiling executor specialises
#: on its first two calls; the third is the first at full speed).
DEFAULT_WARM_UP_CALLS = 3

#: The realtime clock stops blocking on the pipe this long before a tick is due and
#: looks without pause (a timed wait overshoots; see bench/realtime_episode.py).
_SPIN_WINDOW_S = 0.0003


class RealtimeClock:
    """The robot keeps ticking on the wall clock while the policy computes."""

    def __init__(self, robot: PacedRobot) -> None:
        self.robot = robot

    def await_action(
        self,
        robot: RobotBackend,
        policy: PolicyProcess,
        step: int,
        t_obs: int,
        previous: Action,
        sent_s: float,
        should_stop: StopPredicate | None = None,
        first_action: bool = False,
    ) -> ActionArrival:
        # For the first action the robot holds too: the loop re-anchors the episode.
        while True:
            # the last tick's physics first, so that it is not in the next tick's slot
            self.robot.finish_tick()
            next_due = self.robot.due_time(self.robot.get_current_timeindex() + 1)
            if self._look_until(policy, next_due):
                values = policy.receive_action(step, should_stop)
                return ActionArrival(
                    values, time.perf_counter() - sent_s, robot.get_current_timeindex()
                )
            # raises past the step's deadline, or when the job must stop
            policy.check_waiting(step, should_stop)
            self.robot.append_desired_action(previous)

    def _look_until(self, policy: PolicyProcess, due_s: float) -> bool:
        """Whether the policy's answer is there before ``due_s`` (perf_counter)."""
        # Block on the pipe: the policy's write wakes the loop at once. Up to shortly
        # before the tick, as a timed wait may overshoot; then look without pause.
        remaining = due_s - time.perf_counter()
        if remaining > _SPIN_WINDOW_S and policy.action_ready(remaining - _SPIN_WINDOW_S):
            return True
        while time.perf_counter() < due_s:
            if policy.action_ready(0.0):
                return True
        return policy.action_ready(0.0)


Clock = FastClock | RealtimeClock


def check_action(values: np.ndarray, step: int) -> str | None:
    """Why the action cannot be applied, or None. The message names step and value."""
    if values.shape != (N_JOINTS,):
        return f"step {step}: action has shape {values.shape}; expected ({N_JOINTS},)"
    not_finite = np.flatnonzero(~np.isfinite(values))
    if not_finite.size:
        joint = int(not_finite[0])
        return f"step {step}: action[{joint}] is {values[joint]}; torques must be finite numbers"
    outside = np.flatnonzero((values < _TORQUE_LOW) | (values > _TORQUE_HIGH))
    if outside.size:
        joint = int(outside[0])
        return (
            f"step {step}: action[{joint}] = {values[joint]:.6g} Nm is outside "
            f"±{TORQUE_LIMIT_NM} Nm; clip your torques in the policy (the robot does not)"
        )
    return None


#: ``EpisodeRecord.extra`` key: seconds the loop spent encoding the recorded images
ENCODE_SECONDS_KEY = "image_encode_s"

_FAILURE_KINDS = {
    "error": EpisodeEnd.POLICY_ERROR,
    "invalid_action": EpisodeEnd.INVALID_ACTION,
    "died": EpisodeEnd.POLICY_DIED,
    "timeout": EpisodeEnd.POLICY_TIMEOUT,
}


class _ImageFrames:
    """Which camera images go over the wire: only a frame the policy has not had yet
    (the cameras run at 10 Hz, the loop at 50 Hz); the policy host keeps the last."""

    def __init__(self, send_images: bool) -> None:
        self.send_images = send_images
        self._last_timestamp_s: float | None = None

    def new_images(self, builder: ObservationBuilder) -> np.ndarray | None:
        """The (3, 3, 270, 270) channel-first images of a new frame, or None."""
        if not self.send_images:
            return None
        camera = builder.camera
        if camera is None or camera.images is None:
            if self._last_timestamp_s is None:
                # the policy would get no images at all: the robot's fault, not its
                raise RobotError("the cameras delivered no images for the policy")
            return None
        if camera.timestamp_s == self._last_timestamp_s:
            return None
        self._last_timestamp_s = camera.timestamp_s
        return np.ascontiguousarray(np.transpose(camera.images, (0, 3, 1, 2)))


class CameraRecorder:
    """An episode's camera images as the datasets store them: every new frame encoded
    once (the cameras run at 10 Hz, the loop at 50 Hz, so steps share frames), and for
    every step the index of its frame's first image."""

    def __init__(self, episode_length: int) -> None:
        self.images: list[bytes] = []
        self.obs_to_image = np.zeros(episode_length, dtype=np.int64)
        self._last_timestamp_s: float | None = None
        self._last_index = -1
        #: seconds spent encoding, for the episode's ``extra``
        self.encode_s = 0.0

    def record(self, step: int, camera: CameraObservation | None) -> None:
        """Note the frame observation ``step`` showed (the camera observation it was
        built from)."""
        if camera is None or camera.images is None:
            if self._last_index < 0:
                raise RobotError("the cameras delivered no images to record")
            # a frame without images (not on a healthy robot): the step keeps the last
        elif camera.timestamp_s != self._last_timestamp_s:
            started = time.perf_counter()
            encoded = encode_frame(camera.images)
            self.encode_s += time.perf_counter() - started
            assert len(encoded) == N_CAMERAS
            self._last_timestamp_s = camera.timestamp_s
            self._last_index = len(self.images)
            self.images.extend(encoded)
        self.obs_to_image[step] = self._last_index

    def recording(self, n_steps: int) -> CameraRecording:
        """The images of the first ``n_steps`` steps: an episode that broke off at a
        step keeps no frame only that step showed."""
        obs_to_image = self.obs_to_image[:n_steps].copy()
        kept = int(obs_to_image[-1]) + N_CAMERAS if n_steps else 0
        return CameraRecording(images=self.images[:kept], obs_to_image=obs_to_image)


@dataclass
class StepProgress:
    episode_index: int
    step: int
    episode_length: int
    episode_return: float


class ControlLoop:
    """Runs episodes of one policy on one robot."""

    def __init__(
        self,
        task: Task,
        robot: RobotBackend,
        policy: PolicyProcess,
        clock: Clock,
        episode_length: int | None = None,
        should_stop: Callable[[], bool] = lambda: False,
        on_progress: Callable[[StepProgress], None] | None = None,
        progress_every: int = 50,
        action_noise: ActionNoise | None = None,
        noise_seed: int = 0,
        record_images: bool = False,
    ) -> None:
        self.task = task
        self.robot = robot
        self.policy = policy
        self.clock = clock
        self.episode_length = task.episode_length if episode_length is None else episode_length
        self.delay = task.obs_action_delay
        self.codec = ObservationCodec(task)
        self.should_stop = should_stop
        self.on_progress = on_progress
        self.progress_every = progress_every
        assert policy.info is not None, "start the policy process before the loop"
        self.send_images = policy.info.image_obs
        #: added to the policy's actions; each episode's draws are seeded by
        #: ``episode_noise_seed(noise_seed, episode_index)``
        self.action_noise = action_noise
        self.noise_seed = noise_seed
        self.record_images = record_images

    @property
    def needs_camera_images(self) -> bool:
        """Whether the cameras must render during the episodes (and for their first
        observation): for the policy, or for the log."""
        return self.send_images or self.record_images

    def run_episode(self, episode_index: int, goal: Goal, previous: Action) -> EpisodeRecord:
        """One episode; ``previous`` is the action the robot holds when it starts."""
        n = self.episode_length
        observations = np.zeros((n, self.codec.size), dtype=np.float32)
        actions = np.zeros((n, N_JOINTS))
        noise = (
            None
            if self.action_noise is None
            else EpisodeActionNoise(
                self.action_noise, episode_noise_seed(self.noise_seed, episode_index)
            )
        )
        policy_actions = None if noise is None else np.zeros((n, N_JOINTS))
        recorder = CameraRecorder(n) if self.record_images else None
        rewards = np.zeros(n)
        achieved = np.zeros(n, dtype=bool)
        t_obs_log = np.zeros(n, dtype=np.int64)
        t_action_log = np.zeros(n, dtype=np.int64)
        latency_log = np.zeros(n)
        late_log = np.zeros(n, dtype=np.int32)
        started = time.perf_counter()
        end, message, done = EpisodeEnd.COMPLETED, "", 0
        k = 0
        builder = ObservationBuilder(self.task, self.robot, goal)
        frames = _ImageFrames(self.send_images)
        episode_return = 0.0
        try:
            t_obs = self.robot.get_current_timeindex()
            observation = builder.build(t_obs, np.zeros(N_JOINTS, dtype=np.float32))
            for k in range(n):
                if self.should_stop():
                    end, message = EpisodeEnd.CANCELLED, f"cancelled at step {k}"
                    break
                flat = self.codec.flatten(observation)
                images = frames.new_images(builder)
                if recorder is not None:
                    # before the policy's clock starts: encoding is not the policy's time
                    recorder.record(k, builder.camera)
                first_action = k == 0
                # The clock starts before the send: waking the policy may hand it this
                # CPU right away, and that time is the policy's too.
                sent_s = time.perf_counter()
                self.policy.send_observation(
                    k, flat, images, self.should_stop, first_action=first_action
                )
                arrival = self.clock.await_action(
                    self.robot,
                    self.policy,
                    k,
                    t_obs,
                    previous,
                    sent_s,
                    self.should_stop,
                    first_action=first_action,
                )
                if first_action:
                    # the episode's clock starts with its first action (see the diagram)
                    t_obs = max(t_obs, arrival.arrival_tick - self.delay)
                problem = check_action(arrival.values, k)
                if problem is not None:
                    end, message = EpisodeEnd.INVALID_ACTION, problem
                    break
                applied = arrival.values if noise is None else noise.apply(k, arrival.values)
                action = Action(torque=applied)
                t_first_new = max(t_obs + self.delay, arrival.arrival_tick) + 1
                while self.robot.get_current_timeindex() < t_first_new - 1:
                    self.robot.append_desired_action(previous)
                t = self.robot.append_desired_action(action)
                while t < t_obs + TICKS_PER_STEP:
                    t = self.robot.append_desired_action(action)
                error = self.robot.get_error()
                if error is not None:
                    raise RobotError(error)
                observations[k] = flat
                actions[k] = applied
                if policy_actions is not None:
                    policy_actions[k] = arrival.values
                t_obs_log[k] = t_obs
                t_action_log[k] = t_first_new
                latency_log[k] = arrival.latency_s
                late_log[k] = t_first_new - (t_obs + self.delay + 1)
                t_obs = t
                observation = builder.build(t_obs, applied)
                rewards[k] = reward(
                    self.task, observation["achieved_goal"], observation["desired_goal"]
                )
                achieved[k] = builder.achieved
                episode_return += rewards[k]
                previous = action
                done = k + 1
                if self.on_progress is not None and (done % self.progress_every == 0 or done == n):
                    self.on_progress(StepProgress(episode_index, done, n, episode_return))
        except PolicyStopped:
            # stopped while the policy had this step's observation: as at a step's start
            end, message = EpisodeEnd.CANCELLED, f"cancelled at step {k}"
        except PolicyFailure as failure:
            end, message = (
                _FAILURE_KINDS.get(failure.kind, EpisodeEnd.POLICY_ERROR),
                failure.message,
            )
        except RobotError as error:
            end, message = EpisodeEnd.ROBOT_ERROR, f"robot error: {error}"
        if end is not EpisodeEnd.COMPLETED:
            self._hold_zero_torque()
        extra = {} if noise is None else noise.extra()
        if recorder is not None:
            extra[ENCODE_SECONDS_KEY] = recorder.encode_s
        return EpisodeRecord(
            episode_index=episode_index,
            robot_id=self.robot.robot_id,
            goal=goal,
            observations=observations[:done],
            actions=actions[:done],
            rewards=rewards[:done],
            achieved=achieved[:done],
            t_obs=t_obs_log[:done],
            t_action=t_action_log[:done],
            policy_latency_s=latency_log[:done],
            late_ticks=late_log[:done],
            end=end,
            message=message,
            duration_s=time.perf_counter() - started,
            extra=extra,
            policy_actions=None if policy_actions is None else policy_actions[:done],
            camera_images=None if recorder is None else recorder.recording(done),
        )

    def warm_up(self, goal: Goal, calls: int) -> list[float]:
        """Call the policy ``calls`` times on the current observation; the robot does
        not move and the actions are discarded. Returns each call's seconds.

        Runs before the first episode's ``reset()``: what the policy does here is
        outside every episode, as its constructor is. Raises what the steps raise
        (:class:`PolicyFailure`, :class:`PolicyStopped`, :class:`RobotError`)."""
        builder = ObservationBuilder(self.task, self.robot, goal)
        observation = builder.build(
            self.robot.get_current_timeindex(), np.zeros(N_JOINTS, dtype=np.float32)
        )
        flat = self.codec.flatten(observation)
        frames = _ImageFrames(self.send_images)
        latencies = []
        for call in range(calls):
            images = frames.new_images(builder)
            sent_s = time.perf_counter()
            self.policy.send_observation(call, flat, images, self.should_stop, warm_up=True)
            self.policy.receive_action(call, self.should_stop)
            latencies.append(time.perf_counter() - sent_s)
        return latencies

    def _hold_zero_torque(self) -> None:
        # Best effort: a broken robot may refuse even this; the job runner reports it.
        try:
            for _ in range(TICKS_PER_STEP):
                self.robot.append_desired_action(zero_torque())
        except Exception:
            pass
