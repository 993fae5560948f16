"""The operator commands of ``trifinger-cluster`` (robots list/drain/resume/..., alerts):
calls of the API with the same HTTP client, login configuration (``--url``/``--token``,
``TRIFINGER_URL``/``TRIFINGER_TOKEN``, ``trifinger-submit login``'s file) and exit codes
as ``trifinger-submit``; the answers are parsed with the contract's models
(``policy_interface/protocol/operator_api.py``). They need no server settings and no
database here."""

from __future__ import annotations

import time
from datetime import datetime
from typing import Annotated, Any, TypeVar

import typer
from pydantic import BaseModel
from rich.console import Console
from rich.table import Table

from trifinger_cluster.client.cli_common import (
    Cli,
    JsonOption,
    TokenOption,
    UrlOption,
    print_json,
    session,
)
from trifinger_cluster.client.exit_codes import ExitCode
from trifinger_cluster.policy_interface.protocol.operator_api import (
    AlertPublic,
    AlertsPublic,
    CommandPublic,
    CommandsPublic,
    FaultRequest,
    FleetPublic,
    FleetRobot,
    RobotAction,
    RobotActionDone,
    SelfTestPublic,
    SelfTestsPublic,
)

Answer = TypeVar("Answer", bound=BaseModel)

EXAMPLES = {
    "list": ["robots list", "robots list --json --url http://api-host:8000"],
    "drain": ['robots drain robot-1 --reason "camera swap"'],
    "deactivate": ['robots deactivate robot-1 --reason "finger 2 loose"'],
    "resume": ["robots resume robot-1", "robots resume robot-1 --no-wait"],
    "selftest": ["robots selftest robot-1 --timeout 300"],
    "inject-fault": [
        "robots inject-fault sim-1 weak_joint:3:0.5",
        "robots inject-fault sim-1 --clear",
    ],
    "self-tests": ["robots self-tests robot-1 --limit 5"],
    "alerts list": ["alerts list", "alerts list --all --json"],
    "ack": ["alerts ack 12"],
}


def _call(
    cli: Cli,
    answer: type[Answer],
    method: str,
    path: str,
    body: BaseModel | None = None,
    **kwargs: Any,
) -> Answer:
    """One request of the operator API, its answer parsed with the contract's model."""
    if body is not None:
        kwargs["json"] = body.model_dump(mode="json", exclude_unset=True)
    response = cli.client.http.request(method, path, **kwargs)
    return answer.model_validate_json(response.content)


def _print_table(title: str, columns: list[str], rows: list[list[str]]) -> None:
    table = Table(title=title)
    for column in columns:
        table.add_column(column)
    for row in rows:
        table.add_row(*row)
    Console().print(table)


def _short_time(value: datetime | None) -> str:
    return "-" if value is None else value.isoformat(sep=" ", timespec="seconds")[:19]


def robots_list(
    url: UrlOption = None, token: TokenOption = None, as_json: JsonOption = False
) -> None:
    """The fleet: state, reason, current job, last self-test, open alerts."""
    with session(url, token, as_json) as cli:
        fleet = _call(cli, FleetPublic, "GET", "/operators/robots")
    if as_json:
        print_json(fleet)
        return
    _print_table(
        f"{fleet.count} robots",
        ["robot", "backend", "state", "reason", "job", "self-test", "alerts", "heartbeat"],
        [_fleet_row(robot) for robot in fleet.data],
    )


def _fleet_row(robot: FleetRobot) -> list[str]:
    job, test = robot.current_job, robot.last_self_test
    return [
        robot.name,
        robot.backend,
        robot.state,
        (robot.state_reason or "")[:60],
        "-" if job is None else f"{job.id} {job.state} ep {job.episode}/{job.n_episodes}",
        "-" if test is None else ("passed" if test.passed else "FAILED"),
        str(robot.open_alerts),
        _short_time(robot.last_heartbeat_at),
    ]


def _say_done(cli: Cli, done: RobotActionDone) -> None:
    if cli.as_json:
        print_json(done)
    else:
        cli.err.print(f"{done.robot}: {done.state}; {done.message}", markup=False)


def _robot_action(cli: Cli, name: str, action: str, body: BaseModel | None = None) -> None:
    _say_done(cli, _call(cli, RobotActionDone, "POST", f"/robots/{name}/{action}", body))


NameArgument = Annotated[str, typer.Argument(help="The robot's name.")]
ReasonOption = Annotated[str | None, typer.Option(help="Why (recorded with the state).")]


def robots_drain(
    name: NameArgument,
    reason: ReasonOption = None,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Let the robot finish its current job and take no new one."""
    with session(url, token, as_json) as cli:
        _robot_action(cli, name, "drain", RobotAction(reason=reason))


def robots_deactivate(
    name: NameArgument,
    reason: ReasonOption = None,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Take the robot out of service (resume runs its self-test first)."""
    with session(url, token, as_json) as cli:
        _robot_action(cli, name, "deactivate", RobotAction(reason=reason))


WaitOption = Annotated[
    bool, typer.Option("--wait/--no-wait", help="Wait for the self-test's outcome.")
]
TimeoutOption = Annotated[float, typer.Option(help="Seconds to wait (then exit 4).")]


def _wait_command(cli: Cli, name: str, command_id: int, timeout_s: float) -> CommandPublic:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for command in _call(cli, CommandsPublic, "GET", f"/robots/{name}/commands").data:
            if command.id == command_id and command.acked_at is not None:
                return command
        time.sleep(1.0)
    cli.err.print(
        f"[yellow]timeout:[/yellow] robot {name}'s worker has not run command {command_id} "
        f"within {timeout_s:g} s (is it online and idle?)"
    )
    raise typer.Exit(ExitCode.STOPPED)


def _self_test_command(cli: Cli, name: str, action: str, wait: bool, timeout: float) -> None:
    """Ask for a self-test (``resume`` of a deactivated robot, or ``selftest``); with
    ``wait``, report its outcome and exit 1 when it failed."""
    done = _call(cli, RobotActionDone, "POST", f"/robots/{name}/{action}")
    if not wait or done.command_id is None:
        _say_done(cli, done)
        return
    if not cli.as_json:
        cli.err.print(f"{name}: {done.message}; waiting for the self-test ...", markup=False)
    command = _wait_command(cli, name, done.command_id, timeout)
    result = command.result or {}
    fleet = _call(cli, FleetPublic, "GET", "/operators/robots").data
    state = next(r.state for r in fleet if r.name == name)
    if cli.as_json:
        print_json({"command": command, "state": state})
    elif result.get("passed"):
        cli.err.print(f"[green]{name}: self-test passed[/green]; robot is {state}")
    else:
        why = result.get("summary") or result.get("error") or "self-test failed"
        cli.err.print(f"[red]{name}: {why}[/red]; robot is {state}")
    if not result.get("passed"):
        raise typer.Exit(ExitCode.FAILED)


def robots_resume(
    name: NameArgument,
    wait: WaitOption = True,
    timeout: TimeoutOption = 600.0,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Back into service: a drained robot at once, a deactivated one only after its
    self-test passes (exit 1 when it fails)."""
    with session(url, token, as_json) as cli:
        _self_test_command(cli, name, "resume", wait, timeout)


def robots_selftest(
    name: NameArgument,
    wait: WaitOption = True,
    timeout: TimeoutOption = 600.0,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Run the robot's self-test when it is idle (a failure deactivates it; exit 1)."""
    with session(url, token, as_json) as cli:
        _self_test_command(cli, name, "selftest", wait, timeout)


def robots_inject_fault(
    name: NameArgument,
    fault: Annotated[
        str | None,
        typer.Argument(help="weak_joint:J[:SCALE], stuck_joint:J, camera_dropout, lost_tracking"),
    ] = None,
    clear: Annotated[bool, typer.Option("--clear", help="Remove every injected fault.")] = False,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Simulated robots only (drills, tests): a fault for every following job and
    self-test, until --clear."""
    if (fault is None) == (not clear):
        raise typer.BadParameter("give a FAULT or --clear")
    body = FaultRequest(clear=True) if clear else FaultRequest(fault=fault)
    with session(url, token, as_json) as cli:
        _robot_action(cli, name, "inject-fault", body)


def robots_self_tests(
    name: NameArgument,
    limit: Annotated[int, typer.Option(help="Newest N.")] = 20,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """The robot's self-test history with every check's value and threshold."""
    with session(url, token, as_json) as cli:
        history = _call(
            cli, SelfTestsPublic, "GET", f"/robots/{name}/self-tests", params={"limit": limit}
        )
    if as_json:
        print_json(history)
        return
    _print_table(
        f"self-tests of {name}",
        ["id", "at", "result", "job", "failed checks"],
        [_self_test_row(record) for record in history.data],
    )


def _self_test_row(record: SelfTestPublic) -> list[str]:
    failed = [c for c in record.checks if c.get("passed") is False]
    checks = "; ".join(
        f"{c['name']} {c.get('value', 0):.3g} vs {c.get('threshold')}" for c in failed
    )
    return [
        str(record.id),
        _short_time(record.created_at),
        "passed" if record.passed else "FAILED",
        str(record.job_id or "-"),
        checks[:80],
    ]


def alerts_list(
    all_alerts: Annotated[bool, typer.Option("--all", help="Acknowledged ones too.")] = False,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Open alerts (--all: acknowledged too), with each channel's delivery status."""
    params = {} if all_alerts else {"open": "true"}
    with session(url, token, as_json) as cli:
        found = _call(cli, AlertsPublic, "GET", "/alerts", params=params)
    if as_json:
        print_json(found)
        return
    _print_table(
        f"{found.count} alerts",
        ["id", "robot", "kind", "title", "count", "last seen", "delivery", "acked by"],
        [_alert_row(alert) for alert in found.data],
    )


def _alert_row(alert: AlertPublic) -> list[str]:
    deliveries = ", ".join(
        f"{d.channel} {d.status}" + (f" ({d.attempts})" if d.attempts > 1 else "")
        for d in alert.deliveries
    )
    return [
        str(alert.id),
        alert.robot,
        alert.kind,
        alert.title[:60],
        str(alert.count),
        _short_time(alert.last_seen_at),
        deliveries or "-",
        alert.acknowledged_by or "-",
    ]


def alerts_ack(
    alert_id: Annotated[int, typer.Argument(help="The alert's id (alerts list).")],
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Acknowledge an alert (the next repeat opens a new one)."""
    with session(url, token, as_json) as cli:
        alert = _call(cli, AlertPublic, "POST", f"/alerts/{alert_id}/ack")
        if as_json:
            print_json(alert)
        else:
            cli.err.print(f"alert {alert.id} acknowledged by {alert.acknowledged_by}", markup=False)
