"""``trifinger-submit submit``: a job (or an evaluation on K robots) from a local git
checkout or a repository URL, optionally watched to its end."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from trifinger_cluster.policy_interface.protocol.job_options import VIDEO_DEFAULT_MAX_EPISODES
from trifinger_cluster.policy_interface.protocol.names import ClockMode, TaskName

from .api import Evaluation, Job, JobSubmitted, WaitTimeout
from .cli_collect import ImagesOption, NoiseOption, parse_noise
from .cli_common import (
    Cli,
    JsonOption,
    TimeoutOption,
    TokenOption,
    UrlOption,
    command_timeout,
    deadline_of,
    print_json,
    remaining,
    session,
)
from .cli_format import evaluation_table
from .cli_watch import exit_for, show_job_results, watch_job
from .exit_codes import ExitCode
from .git_checkout import (
    Checkout,
    commit_on_remote,
    committed_experiment_config,
    inspect_checkout,
    push_command,
    resolve_commit,
)
from .terminal_text import escape

EXAMPLES = """\b
Examples:
  trifinger-submit submit                      # this checkout's commit, trifinger.toml's task
  trifinger-submit submit --wait --task lift   # and watch it to the end
  trifinger-submit submit --robots 4 --wait    # an evaluation on 4 robots
  trifinger-submit submit --repo https://github.com/me/policy --ref main --task push
  trifinger-submit submit --episodes 1 --episode-length 500 --clock fast   # a quick try
  trifinger-submit submit --no-video           # no episode videos for this job"""


@dataclass(frozen=True)
class Target:
    """What the cluster is asked to run."""

    repository: str
    ref: str
    #: the ref resolved in the local checkout (None: a --repo, or a ref not checked out)
    commit: str | None
    task: str


def submit(
    path: Annotated[
        Path | None,
        typer.Argument(
            help="The policy's git checkout (default: the current folder).", show_default=False
        ),
    ] = None,
    repo: Annotated[
        str | None,
        typer.Option(
            "--repo",
            help="Repository URL, instead of a local checkout's remote.",
            show_default=False,
        ),
    ] = None,
    ref: Annotated[
        str | None,
        typer.Option(
            "--ref",
            help="Branch, tag or commit (default: the checkout's commit).",
            show_default=False,
        ),
    ] = None,
    task: Annotated[
        TaskName | None,
        typer.Option("--task", help="The task (default: trifinger.toml's).", show_default=False),
    ] = None,
    episodes: Annotated[
        int | None,
        typer.Option(
            "--episodes",
            min=1,
            max=100,
            show_default=False,
            help="Not with --robots (an evaluation runs each robot's fixed goals, one "
            "episode per goal). Episodes, default: the task's.",
        ),
    ] = None,
    episode_length: Annotated[
        int | None,
        typer.Option(
            "--episode-length", min=1, max=1500, show_default=False, help="Steps per episode."
        ),
    ] = None,
    clock: Annotated[
        ClockMode, typer.Option("--clock", help="fast: simulated robots only.")
    ] = ClockMode.REALTIME,
    robots: Annotated[
        int | None,
        typer.Option(
            "--robots",
            min=1,
            max=32,
            show_default=False,
            help="Run as an evaluation on K robots, each with its fixed goals (so --episodes "
            "and --robot are refused); mean ± std across the robots whose trial succeeded.",
        ),
    ] = None,
    robot: Annotated[
        str | None, typer.Option("--robot", help="Run on this robot.", show_default=False)
    ] = None,
    noise: NoiseOption = None,
    images: ImagesOption = False,
    video: Annotated[
        bool | None,
        typer.Option(
            "--video/--no-video",
            show_default=False,
            help="Episode videos, rendered after the job (default: the server's choice, "
            f"videos for jobs of at most {VIDEO_DEFAULT_MAX_EPISODES} episodes). Not with "
            "--robots.",
        ),
    ] = None,
    remote: Annotated[str, typer.Option("--remote", help="The checkout's git remote.")] = "origin",
    allow_dirty: Annotated[
        bool,
        typer.Option(
            "--allow-dirty",
            help="Submit the checkout's commit although its working tree has uncommitted "
            "changes (the cluster runs the commit), without the warning.",
        ),
    ] = False,
    wait: Annotated[
        bool, typer.Option("--wait", help="Watch it to the end; exit by its state.")
    ] = False,
    timeout: TimeoutOption = None,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Submit a job (or an evaluation, --robots K) from a local checkout or a URL.

    An evaluation runs each robot's fixed goals, so it refuses --episodes and --robot."""
    deadline = deadline_of(timeout)
    if robots is not None and (episodes is not None or robot is not None):
        raise typer.BadParameter(
            "an evaluation runs each robot's fixed goals (one episode per goal, on the robots "
            "the cluster picks); drop --episodes/--robot, or drop --robots"
        )
    if robots is not None and (noise is not None or images):
        raise typer.BadParameter(
            "an evaluation measures the policy as it is: --noise and --images are for jobs "
            "(and data collections: trifinger-submit collect create)"
        )
    if robots is not None and video is not None:
        raise typer.BadParameter(
            "--video/--no-video are for jobs: an evaluation's jobs get the server's choice"
        )
    action_noise = parse_noise(noise)
    with session(url, token, as_json) as cli:
        if repo is not None:
            target = _target_of_url(cli, repo, ref, task)
        else:
            target = _target_of_checkout(cli, path or Path("."), ref, task, remote, allow_dirty)
        # api.py types the task and clock as its literals, the contract as enums: the same strings
        task_name: Any = target.task
        clock_name: Any = clock.value
        if robots is not None:
            evaluation = cli.client.submit_evaluation(
                target.repository,
                target.ref,
                task_name,
                n_robots=robots,
                episode_length=episode_length,
                clock=clock_name,
            )
            final_jobs = _after_evaluation(cli, evaluation, wait, deadline, timeout)
        else:
            submitted = cli.client.submit_job(
                target.repository,
                target.ref,
                task_name,
                n_episodes=episodes,
                robot=robot,
                episode_length=episode_length,
                clock=clock_name,
                action_noise=action_noise,
                record_images=images,
                video=video,
            )
            final = _after_job(cli, target, submitted, wait, deadline, timeout)
            final_jobs = None if final is None else [final]
    if final_jobs is not None:
        raise typer.Exit(max((exit_for(j) for j in final_jobs), default=ExitCode.OK))


def _target_of_url(cli: Cli, repo: str, ref: str | None, task: TaskName | None) -> Target:
    if ref is None:
        cli.fail(ExitCode.USAGE, "--repo needs --ref (a branch, tag or commit)")
    if task is None:
        cli.fail(ExitCode.USAGE, "--repo needs --task push|lift (there is no local checkout)")
    return Target(repo, ref, None, task.value)


def _target_of_checkout(
    cli: Cli, path: Path, ref: str | None, task: TaskName | None, remote: str, allow_dirty: bool
) -> Target:
    """The checkout's remote at its commit (or at ``ref``), checked before it is sent:
    the commit is on the remote and its committed trifinger.toml names a policy."""
    checkout = inspect_checkout(path, remote)
    commit = checkout.commit if ref is None else resolve_commit(checkout.root, ref)
    submit_ref = checkout.commit if ref is None else ref
    if checkout.submit_url != checkout.remote_url:
        cli.info(
            f"repository: {escape(checkout.submit_url)} (the cluster fetches over https; "
            f"remote {remote} is {escape(checkout.remote_url)})"
        )
    if checkout.dirty and not allow_dirty:
        _warn_dirty(cli, checkout, commit or submit_ref)
    if commit is None:
        cli.warn(f"{ref!r} is not a commit in this checkout; sending it unchecked")
        if task is None:
            cli.fail(ExitCode.USAGE, f"pass --task push|lift ({ref!r} is not checked out)")
        return Target(checkout.submit_url, submit_ref, None, task.value)
    if not commit_on_remote(checkout, commit):
        command = push_command(checkout)
        cli.fail(
            ExitCode.USAGE,
            f"commit {commit[:8]} is not on {remote} ({checkout.remote_url}); the "
            "cluster cannot fetch it",
            f"push it first:\n  {command}",
            push_command=command,
        )
    config = committed_experiment_config(checkout.root, commit)
    chosen = config.resolve_task(None if task is None else task.value).name.value
    return Target(checkout.submit_url, submit_ref, commit, chosen)


def _warn_dirty(cli: Cli, checkout: Checkout, commit: str) -> None:
    shown = ", ".join(checkout.dirty[:5]) + (" ..." if len(checkout.dirty) > 5 else "")
    cli.warn(
        f"the working tree has uncommitted changes ({shown}); the cluster runs "
        f"commit {commit[:8]}, not your working tree. To run the changes, commit and push "
        "them and submit again; to run the commit as it is, pass --allow-dirty"
    )


def _after_job(
    cli: Cli,
    target: Target,
    submitted: JobSubmitted,
    wait: bool,
    deadline: float | None,
    timeout: float | None,
) -> Job | None:
    """Say what was submitted and where its page is; with ``--wait``, watch it and
    return how it ended."""
    page_url = cli.client.job_page_url(submitted.id)
    document: dict[str, Any] = {
        **submitted.model_dump(mode="json"),
        "repository": target.repository,
        "ref": target.ref,
        "commit": target.commit,
        "task": target.task,
        "page_url": page_url,
    }
    if not cli.as_json:
        cli.out.print(
            f"Submitted job [bold]{submitted.id}[/bold] ({target.task}, "
            f"{escape(target.repository)} @ {escape(target.ref[:12])}): {submitted.state}, "
            f"position {submitted.queue_position} in the queue"
        )
        cli.out.print(f"  job page: {escape(page_url)}", soft_wrap=True)
    if not wait:
        if cli.as_json:
            print_json(document)
        else:
            cli.out.print(f"  follow it: trifinger-submit watch {submitted.id}")
        return None
    with command_timeout(timeout):
        if cli.as_json:
            final = cli.client.wait(submitted.id, timeout=remaining(deadline))
            print_json({**document, "job": final})
        else:
            final = watch_job(cli, submitted.id, remaining(deadline), announce_page=False)
            show_job_results(cli, final)
    return final


def _after_evaluation(
    cli: Cli, evaluation: Evaluation, wait: bool, deadline: float | None, timeout: float | None
) -> list[Job] | None:
    """After submitting an evaluation: its jobs, or (``--wait``) each job watched in turn
    until the one ``deadline`` of the command, then every robot's trial."""
    if not cli.as_json:
        jobs = ", ".join(str(j.id) for j in evaluation.jobs)
        cli.out.print(
            f"Submitted evaluation [bold]e{evaluation.id}[/bold] on {evaluation.n_robots} "
            f"robot(s): jobs {jobs}"
        )
    if not wait:
        if cli.as_json:
            print_json({"evaluation": evaluation})
        else:
            cli.out.print(f"  results: trifinger-submit results e{evaluation.id}")
        return None
    with command_timeout(timeout):
        if cli.as_json:
            final = cli.client.wait_evaluation(evaluation.id, timeout=remaining(deadline))
            print_json({"evaluation": final})
        else:
            try:
                for job in evaluation.jobs:
                    watch_job(cli, job.id, remaining(deadline))
            except WaitTimeout:
                # where each trial stands, before the message that the time ran out
                cli.out.print(evaluation_table(cli.client.get_evaluation(evaluation.id)))
                raise
            final = cli.client.get_evaluation(evaluation.id)
            cli.out.print(evaluation_table(final))
    return list(final.jobs)
