"""A merged dataset's card: ``card/README.md``, ``card/stats.json`` and its figures.

The statistics are the paper's dataset table row (duration, episodes, transitions,
success rate, mean return, transient success rate), the success rate per robot, the
episode-length check (every merged episode has the task's length), the provenance of
every episode (job, robot, commit, goal, whether the job's post-job self-test passed)
and the campaign's metadata (as the merge was given it). The README has the provenance
per job; ``stats.json`` per episode. The figures are the success rate per robot and
a histogram of the cube's distance from the arena centre after the resets (in the
episode's first observation). Definitions follow the cluster's results: success is the
goal achieved at the last step, transient success at any step, the return the sum of
rewards.

The card is filled one episode at a time during the merge, keeping a few numbers per
episode (3,840 Push episodes are a few hundred kB).
"""

from __future__ import annotations

import html
import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trifinger_cluster.policy_interface.spaces import ObservationCodec
from trifinger_cluster.policy_interface.tasks import TICKS_PER_SECOND, TICKS_PER_STEP, Task

from .camera_images import CAMERA_NAMES
from .episode_log import EpisodesLog

STEP_SECONDS = TICKS_PER_STEP / TICKS_PER_SECOND
#: bins of the cube-distance histogram
DISTANCE_BINS = 30


@dataclass
class EpisodeRow:
    job_id: int
    robot: str
    commit: str
    n_steps: int
    success: bool
    transient_success: bool
    return_: float
    cube_distance_m: float
    goal: list[float]
    self_test_passed: bool = True


@dataclass
class DatasetCard:
    name: str
    task: Task
    rows: list[EpisodeRow] = field(default_factory=list)
    #: episodes left out of the dataset, by how they ended
    left_out: dict[str, int] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    #: the campaign's metadata (campaign, policy, action noise, images, ...)
    metadata: dict[str, Any] = field(default_factory=dict)
    #: camera images in the dataset (0: none)
    n_images: int = 0
    #: the first merged camera frame, decoded: (n_cameras, 3, H, W) uint8 RGB
    first_frame: np.ndarray | None = None

    def __post_init__(self) -> None:
        self._codec = ObservationCodec(self.task)

    def add(
        self,
        log: EpisodesLog,
        i: int,
        job_id: int,
        robot: str,
        commit: str,
        self_test_passed: bool = True,
    ) -> None:
        rows = log.steps_of(i)
        achieved = log.achieved[rows]
        first = self._codec.unflatten(log.observations[rows.start])
        cube = np.asarray(first["camera_observation"]["object_position"], dtype=np.float64)
        self.rows.append(
            EpisodeRow(
                job_id=job_id,
                robot=robot,
                commit=commit,
                n_steps=rows.stop - rows.start,
                success=bool(achieved[-1]) if len(achieved) else False,
                transient_success=bool(achieved.any()),
                return_=float(np.asarray(log.rewards[rows], dtype=np.float64).sum()),
                # the arena centre is the origin; the distance is in the plane
                cube_distance_m=float(np.hypot(cube[0], cube[1])),
                goal=[float(v) for v in log.goal_position[i]],
                self_test_passed=self_test_passed,
            )
        )

    # -- the statistics ---------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        n = len(self.rows)
        transitions = sum(r.n_steps for r in self.rows)
        per_robot: dict[str, list[bool]] = defaultdict(list)
        for r in self.rows:
            per_robot[r.robot].append(r.success)
        lengths = sorted({r.n_steps for r in self.rows})
        return {
            "name": self.name,
            "task": self.task.name.value,
            "duration_h": transitions * STEP_SECONDS / 3600,
            "n_episodes": n,
            "n_transitions": transitions,
            "success_rate": _mean([r.success for r in self.rows]),
            "mean_return": _mean([r.return_ for r in self.rows]),
            "transient_success_rate": _mean([r.transient_success for r in self.rows]),
            "success_rate_per_robot": {
                robot: {"success_rate": _mean(values), "n_episodes": len(values)}
                for robot, values in sorted(per_robot.items())
            },
            "episode_length": {
                "expected": self.task.episode_length,
                "found": lengths,
                "ok": lengths == [self.task.episode_length] or not lengths,
            },
            "left_out": dict(self.left_out),
            "n_episodes_self_test_failed": sum(not r.self_test_passed for r in self.rows),
            "n_images": self.n_images,
            "metadata": dict(self.metadata),
            **self.extra,
        }

    def provenance(self) -> list[dict[str, Any]]:
        return [
            {
                "episode": index,
                "job_id": r.job_id,
                "robot": r.robot,
                "commit": r.commit,
                "goal_position": r.goal,
                "n_steps": r.n_steps,
                "self_test_passed": r.self_test_passed,
            }
            for index, r in enumerate(self.rows)
        ]

    def jobs(self) -> list[dict[str, Any]]:
        """The provenance per job, in merge order: its robot, commit, episodes, self-test."""
        jobs: dict[int, dict[str, Any]] = {}
        for r in self.rows:
            job = jobs.setdefault(
                r.job_id,
                {
                    "job_id": r.job_id,
                    "robot": r.robot,
                    "commit": r.commit,
                    "n_episodes": 0,
                    "self_test_passed": r.self_test_passed,
                },
            )
            job["n_episodes"] += 1
        return list(jobs.values())

    # -- the files --------------------------------------------------------------------

    def write(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        stats = self.stats()
        document = {**stats, "episodes": self.provenance()}
        (folder / "stats.json").write_text(json.dumps(document, indent=1) + "\n")
        self._plot_per_robot(folder / "success_per_robot.png", stats)
        self._plot_distances(folder / "cube_distance_after_reset.png")
        if self.first_frame is not None:
            self._plot_frame(folder / "camera_frame.png", self.first_frame)
        (folder / "README.md").write_text(self._readme(stats))

    def _readme(self, stats: dict[str, Any]) -> str:
        check = stats["episode_length"]
        verdict = "ok" if check["ok"] else f"NOT ok: found {check['found']}"
        lines = [
            f"# Dataset {self.name}",
            "",
            f"Task: {stats['task']}. Made by a trifinger-cluster data-collection campaign.",
            "",
            "| duration | episodes | transitions | success rate | mean return | "
            "transient success rate |",
            "|---|---|---|---|---|---|",
            f"| {stats['duration_h']:.2f} h | {stats['n_episodes']:,} | "
            f"{stats['n_transitions']:,} | {_fmt(stats['success_rate'])} | "
            f"{_fmt(stats['mean_return'], 1)} | {_fmt(stats['transient_success_rate'])} |",
            "",
            f"Episode length: every episode {check['expected']} steps: {verdict}.",
            "",
            "## Success rate per robot",
            "",
            "| robot | episodes | success rate |",
            "|---|---|---|",
            *(
                f"| {robot} | {v['n_episodes']} | {_fmt(v['success_rate'])} |"
                for robot, v in stats["success_rate_per_robot"].items()
            ),
            "",
            "![success per robot](success_per_robot.png)",
            "",
            "## Cube distance from the arena centre after the resets",
            "",
            "![cube distance](cube_distance_after_reset.png)",
            "",
        ]
        if stats["left_out"]:
            left = ", ".join(f"{n} {end}" for end, n in sorted(stats["left_out"].items()))
            lines += [f"Left out (did not complete): {left}.", ""]
        failed = stats["n_episodes_self_test_failed"]
        if failed:
            lines += [
                f"{failed} episodes come from jobs whose robot failed its post-job self-test.",
                "",
            ]
        if self.n_images:
            lines += [
                "## Camera images",
                "",
                f"{self.n_images:,} images. The first frame, as the loader decodes it:",
                "",
                "![first camera frame](camera_frame.png)",
                "",
            ]
        if self.metadata:
            lines += ["## Collection", "", "| key | value |", "|---|---|"]
            lines += [f"| {key} | {_cell(value)} |" for key, value in sorted(self.metadata.items())]
            lines.append("")
        lines += [
            "## Provenance",
            "",
            "| job | robot | commit | episodes | self-test |",
            "|---|---|---|---|---|",
            *(
                f"| {j['job_id']} | {j['robot']} | `{j['commit']}` | {j['n_episodes']} | "
                f"{'passed' if j['self_test_passed'] else 'FAILED'} |"
                for j in self.jobs()
            ),
            "",
            "Every episode's provenance (job, robot, commit, goal, self-test) is in `stats.json`.",
            "",
        ]
        return "\n".join(lines)

    def _plot_per_robot(self, path: Path, stats: dict[str, Any]) -> None:
        from matplotlib.figure import Figure

        robots = list(stats["success_rate_per_robot"])
        values = [stats["success_rate_per_robot"][r]["success_rate"] or 0.0 for r in robots]
        figure = Figure(figsize=(6, 3.5))
        axes = figure.subplots()
        axes.bar(robots, values)
        axes.set_ylim(0, 1)
        axes.set_ylabel("success rate")
        axes.set_title(f"{self.name}: success per robot")
        figure.tight_layout()
        figure.savefig(path, dpi=100)

    def _plot_frame(self, path: Path, frame: np.ndarray) -> None:
        from matplotlib.figure import Figure

        figure = Figure(figsize=(3 * len(frame), 3.3))
        for camera, axes in enumerate(figure.subplots(1, len(frame), squeeze=False)[0]):
            axes.imshow(np.transpose(frame[camera], (1, 2, 0)))
            axes.set_axis_off()
            axes.set_title(CAMERA_NAMES[camera])
        figure.suptitle(f"{self.name}: first camera frame")
        figure.tight_layout(rect=(0, 0, 1, 0.93))
        figure.savefig(path, dpi=80)

    def _plot_distances(self, path: Path) -> None:
        from matplotlib.figure import Figure

        figure = Figure(figsize=(6, 3.5))
        axes = figure.subplots()
        axes.hist([r.cube_distance_m * 100 for r in self.rows], bins=DISTANCE_BINS)
        axes.set_xlabel("cube distance from the arena centre after the reset (cm)")
        axes.set_ylabel("episodes")
        figure.tight_layout()
        figure.savefig(path, dpi=100)


def _cell(value: Any) -> str:
    """A metadata value in a table cell of the card, shown as text wherever Markdown is
    rendered: a git ref or a name is the user's, and may be HTML (``<img onerror=...>``)."""
    text = value if isinstance(value, str) else json.dumps(value)
    one_line = " ".join(text.splitlines())
    return html.escape(one_line, quote=False).replace("|", "\\|")


def _mean(values: list[bool] | list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def _fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"
