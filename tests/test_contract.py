"""The served API is the clients' contract: for every answer a client parses, the schema
the server's OpenAPI document gives for that route is the schema of the model the client
parses it with (the researcher's ``TrifingerClient`` and the worker's ``RobotClient``,
read from their methods' return types), and every request body the server reads is the
contract's model. Then a real server's answers, on a real database, parse with the
clients' models.

Schemas are compared by structure: the field names, which are required, and each
field's type with every ``$ref`` resolved (nested models, enums and their values);
titles and descriptions are left out, so that a docstring is no break of the contract.
"""

from __future__ import annotations

import json
import typing
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import server_fixtures as sf
from fastapi.testclient import TestClient
from pydantic import BaseModel, create_model
from server_fixtures import API, Cluster

from trifinger_cluster.client import api as client_api
from trifinger_cluster.client.api import TrifingerClient
from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.policy_interface.protocol import benchmark_api, collection_api, robot_api
from trifinger_cluster.policy_interface.protocol.names import (
    API_PREFIX,
    ClockMode,
    JobStatus,
    TaskName,
)
from trifinger_cluster.policy_interface.protocol.researcher_api import (
    EvaluationCreate,
    JobCreate,
    JobSubmitted,
)
from trifinger_cluster.server.app import create_app

Schema = dict[str, Any]

#: (method, route under the API prefix) -> the client method that parses its answer
ANSWERS: dict[tuple[str, str], Callable[..., Any]] = {
    ("post", "/jobs"): TrifingerClient.submit_job,
    ("get", "/jobs"): TrifingerClient.list_jobs,
    ("get", "/jobs/{job_id}"): TrifingerClient.get_job,
    ("get", "/jobs/{job_id}/timeline"): TrifingerClient.job_timeline,
    ("post", "/jobs/{job_id}/videos"): TrifingerClient.request_videos,
    ("post", "/jobs/{job_id}/cancel"): TrifingerClient.cancel_job,
    ("get", "/jobs/{job_id}/artifacts"): TrifingerClient.list_artifacts,
    ("post", "/evaluations"): TrifingerClient.submit_evaluation,
    ("get", "/evaluations/{evaluation_id}"): TrifingerClient.get_evaluation,
    ("get", "/robots"): TrifingerClient.list_robots,
    ("post", "/campaigns"): TrifingerClient.create_campaign,
    ("get", "/campaigns/{name}"): TrifingerClient.get_campaign,
    ("post", "/campaigns/{name}/cancel"): TrifingerClient.cancel_campaign,
    ("post", "/campaigns/{name}/resume"): TrifingerClient.resume_campaign,
    ("get", "/leaderboards/{task}"): TrifingerClient.task_table,
    ("get", "/leaderboards/{task}/{dataset}"): TrifingerClient.leaderboard,
    ("post", "/collections"): TrifingerClient.create_collection,
    ("get", "/collections/{name}"): TrifingerClient.get_collection,
    ("post", "/collections/{name}/cancel"): TrifingerClient.cancel_collection,
    ("post", "/collections/{name}/dataset"): TrifingerClient.build_dataset,
    ("get", "/collections/{name}/dataset"): TrifingerClient.get_dataset,
    ("post", "/internal/robots/register"): RobotClient.register,
    ("post", "/internal/robots/heartbeat"): RobotClient.heartbeat,
    ("post", "/internal/jobs/{job_id}/claim"): RobotClient.claim_job,
    ("put", "/internal/jobs/{job_id}/artifacts/{name}"): RobotClient.upload_artifact,
}

#: (method, route) -> the contract's model of the request body the server reads
REQUESTS: dict[tuple[str, str], type[BaseModel]] = {
    ("post", "/jobs"): JobCreate,
    ("post", "/evaluations"): EvaluationCreate,
    ("post", "/campaigns"): benchmark_api.CampaignCreate,
    ("post", "/collections"): collection_api.CollectionCreate,
    ("post", "/collections/{name}/dataset"): collection_api.DatasetBuildRequest,
    ("put", "/robot-sets/{name}"): benchmark_api.RobotSetDefine,
    ("put", "/datasets/{task}/{dataset}/reference"): benchmark_api.DatasetReferenceSet,
    ("post", "/internal/robots/register"): robot_api.RobotRegister,
    ("post", "/internal/robots/commands/{command_id}/ack"): robot_api.CommandAck,
    ("post", "/internal/jobs/{job_id}/state"): robot_api.StateReport,
    ("post", "/internal/jobs/{job_id}/progress"): robot_api.ProgressReport,
    ("post", "/internal/jobs/{job_id}/logs"): robot_api.LogReport,
    ("post", "/internal/robots/self-test"): robot_api.SelfTestReportIn,
    ("post", "/internal/jobs/{job_id}/video"): robot_api.VideoReport,
}

#: keys that document a schema without constraining what is on the wire
_PROSE = {"title", "description", "examples"}


@pytest.fixture(scope="module")
def openapi(tmp_path_factory: pytest.TempPathFactory) -> Schema:
    """The document the real app serves (no database is needed to serve it)."""
    folder = tmp_path_factory.mktemp("contract")
    settings = sf.test_settings(f"sqlite:///{folder / 'server.db'}", folder / "artifacts")
    document: Schema = TestClient(create_app(settings)).get("/openapi.json").json()
    return document


# -- comparing schemas ----------------------------------------------------------------


def _resolve(schema: Any, components: Schema, seen: tuple[str, ...] = ()) -> Any:
    """``schema`` with every ``$ref`` replaced by what it names, and no prose."""
    if isinstance(schema, list):
        return [_resolve(item, components, seen) for item in schema]
    if not isinstance(schema, dict):
        return schema
    if "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[-1]
        assert name not in seen, f"recursive schema {name}: compare it by name"
        return _resolve(components[name], components, (*seen, name))
    resolved = {
        key: _resolve(value, components, seen)
        for key, value in schema.items()
        if key not in _PROSE and key != "properties"
    }
    if "properties" in schema:  # field names, never prose (a field may be called "title")
        resolved["properties"] = {
            name: _resolve(field, components, seen) for name, field in schema["properties"].items()
        }
    return resolved


def model_schema(
    model: type[BaseModel], mode: typing.Literal["validation", "serialization"]
) -> Any:
    """``model``'s schema as FastAPI renders it, resolved like a served one."""
    document = model.model_json_schema(mode=mode, ref_template="#/components/schemas/{model}")
    return _resolve(document, document.pop("$defs", {}))


def differences(served: Any, expected: Any, where: str = "") -> list[str]:
    """What differs between two resolved schemas, field by field."""
    if isinstance(served, dict) and isinstance(expected, dict):
        found: list[str] = []
        if "properties" in served or "properties" in expected:
            ours, theirs = served.get("properties", {}), expected.get("properties", {})
            found += [f"{where}.{f}: only the server has it" for f in sorted(ours.keys() - theirs)]
            found += [f"{where}.{f}: only the client has it" for f in sorted(theirs.keys() - ours)]
            if set(served.get("required", [])) != set(expected.get("required", [])):
                found.append(
                    f"{where or '.'}: required {sorted(served.get('required', []))} served, "
                    f"{sorted(expected.get('required', []))} parsed"
                )
            for name in sorted(ours.keys() & theirs):
                found += differences(ours[name], theirs[name], f"{where}.{name}")
            rest = {"properties", "required"}
        else:
            rest = set()
        for key in sorted((served.keys() | expected.keys()) - rest):
            if served.get(key) != expected.get(key):
                found += differences(served.get(key), expected.get(key), f"{where}[{key}]")
        return found
    if isinstance(served, list) and isinstance(expected, list) and len(served) == len(expected):
        return [
            d
            for i, (a, b) in enumerate(zip(served, expected, strict=True))
            for d in differences(a, b, f"{where}[{i}]")
        ]
    return [] if served == expected else [f"{where}: served {served!r}, parsed {expected!r}"]


def served_answer(document: Schema, method: str, route: str) -> Any:
    """The resolved schema of the route's success answer."""
    operation = document["paths"][API_PREFIX + route][method]
    code = min(c for c in operation["responses"] if c.startswith("2"))
    schema = operation["responses"][code]["content"]["application/json"]["schema"]
    return _resolve(schema, document["components"]["schemas"])


def served_request(document: Schema, method: str, route: str) -> Any:
    operation = document["paths"][API_PREFIX + route][method]
    schema = operation["requestBody"]["content"]["application/json"]["schema"]
    return _resolve(schema, document["components"]["schemas"])


def parsed_model(method: Callable[..., Any]) -> type[BaseModel]:
    """The model a client method parses its answer into (``list[X]``: the page of
    ``X`` whose ``data`` it returns)."""
    answer = typing.get_type_hints(method)["return"]
    if typing.get_origin(answer) is list:
        (item,) = typing.get_args(answer)
        pages = {
            client_api.Artifact: client_api.ArtifactsPublic,
            client_api.Robot: client_api.RobotsPublic,
        }
        page: type[BaseModel] = pages[item]
        assert page.model_fields["data"].annotation == list[item]
        return page
    assert isinstance(answer, type) and issubclass(answer, BaseModel), answer
    return answer


# -- the served document ----------------------------------------------------------------


@pytest.mark.parametrize(("method", "route"), sorted(ANSWERS))
def test_every_answer_a_client_parses_is_the_served_schema(
    openapi: Schema, method: str, route: str
) -> None:
    model = parsed_model(ANSWERS[method, route])
    found = differences(served_answer(openapi, method, route), model_schema(model, "serialization"))
    assert not found, f"{method.upper()} {route} vs {model.__name__}: " + "; ".join(found)


@pytest.mark.parametrize(("method", "route"), sorted(REQUESTS))
def test_every_request_body_the_server_reads_is_the_contracts(
    openapi: Schema, method: str, route: str
) -> None:
    model = REQUESTS[method, route]
    found = differences(served_request(openapi, method, route), model_schema(model, "validation"))
    assert not found, f"{method.upper()} {route} vs {model.__name__}: " + "; ".join(found)


#: routes whose answer is a bare JSON array of the model (not a page): the client method
UNPAGED_LISTS: dict[tuple[str, str], Callable[..., Any]] = {
    ("get", "/campaigns"): TrifingerClient.list_campaigns,
    ("get", "/collections"): TrifingerClient.list_collections,
    ("get", "/collections/{name}/jobs"): TrifingerClient.collection_jobs,
    ("get", "/leaderboards"): TrifingerClient.list_leaderboards,
}


@pytest.mark.parametrize(("method", "route"), sorted(UNPAGED_LISTS))
def test_every_list_a_client_parses_is_the_served_schema(
    openapi: Schema, method: str, route: str
) -> None:
    answer = typing.get_type_hints(UNPAGED_LISTS[method, route])["return"]
    assert typing.get_origin(answer) is list
    (item,) = typing.get_args(answer)
    served = served_answer(openapi, method, route)
    assert served["type"] == "array"
    found = differences(served["items"], model_schema(item, "serialization"))
    assert not found, f"{method.upper()} {route} vs list[{item.__name__}]: " + "; ".join(found)


def test_every_client_route_is_served(openapi: Schema) -> None:
    served = {
        (method, path.removeprefix(API_PREFIX))
        for path, item in openapi["paths"].items()
        for method in item
    }
    assert set(ANSWERS) | set(REQUESTS) | set(UNPAGED_LISTS) <= served


def test_the_comparison_sees_a_field_on_one_side_only(openapi: Schema) -> None:
    """The check above can fail: a client model with a field more, a field less, or a
    field of another type than the server's is told apart from the served one."""
    served = served_answer(openapi, "post", "/jobs")
    assert differences(served, model_schema(JobSubmitted, "serialization")) == []

    one_more = create_model("JobSubmitted", __base__=JobSubmitted, priority=(int, ...))
    assert differences(served, model_schema(one_more, "serialization")) == [
        ".priority: only the client has it",
        ".: required ['id', 'queue_position', 'state'] served, "
        "['id', 'priority', 'queue_position', 'state'] parsed",
    ]
    one_less = create_model("JobSubmitted", id=(int, ...), state=(JobStatus, ...))
    assert differences(served, model_schema(one_less, "serialization")) == [
        ".queue_position: only the server has it",
        ".: required ['id', 'queue_position', 'state'] served, ['id', 'state'] parsed",
    ]
    state_as_text = create_model(
        "JobSubmitted", id=(int, ...), state=(str, ...), queue_position=(int, ...)
    )
    (difference,) = differences(served, model_schema(state_as_text, "serialization"))
    assert difference.startswith(".state[")


def test_the_served_enums_are_the_contracts(openapi: Schema) -> None:
    components = openapi["components"]["schemas"]
    for enum in (JobStatus, TaskName, ClockMode):
        assert set(components[enum.__name__]["enum"]) == {member.value for member in enum}
    job = components["JobPublic"]["properties"]
    assert job["state"] == {"$ref": "#/components/schemas/JobStatus"}
    listed = openapi["paths"][f"{API_PREFIX}/jobs"]["get"]["parameters"]
    (state_filter,) = [p for p in listed if p["name"] == "state"]
    assert {"$ref": "#/components/schemas/JobStatus"} in state_filter["schema"]["anyOf"]


# -- a real server's answers ------------------------------------------------------------


def _events(text: str) -> Iterator[tuple[str | None, str, str]]:
    # the client's own reader of the stream, on the server's own stream
    return client_api._parse_sse(iter(text.splitlines()))


def test_a_real_servers_answers_parse_with_the_client_models(
    cluster: Cluster, tmp_path: Path
) -> None:
    alice = cluster.user("alice")
    worker = cluster.robot("r1")
    first = cluster.submit(alice)
    assert first.status_code == 202, first.text
    submitted = client_api.JobSubmitted.model_validate(first.json())
    assert submitted.state is JobStatus.QUEUED
    cluster.submit_ok(alice, task="lift", clock="fast")
    assert cluster.dispatch()[0].job_id == submitted.id

    heartbeat = robot_api.HeartbeatAnswer.model_validate(worker.heartbeat())
    assert heartbeat.robot == "r1"
    claim = worker.claim(submitted.id)
    assert claim.status_code == 200, claim.text
    claimed = robot_api.JobClaimed.model_validate(claim.json())
    assert (claimed.id, claimed.task, claimed.clock) == (
        submitted.id,
        TaskName.PUSH,
        ClockMode.REALTIME,
    )
    upload = worker.upload(submitted.id, "results.json", b'{"aggregate": {}}')
    assert upload.status_code == 200, upload.text
    stored = robot_api.ArtifactStored.model_validate(upload.json())
    worker.finish(submitted.id)

    job = client_api.Job.model_validate(cluster.get_job(alice, submitted.id))
    assert job.state is JobStatus.SUCCEEDED and job.is_finished
    assert [a.state for a in job.attempts] == [JobStatus.SUCCEEDED]
    page = client_api.JobList.model_validate(
        cluster.client.get(f"{API}/jobs", headers=alice.headers).json()
    )
    assert [j.task for j in page.data] == [TaskName.LIFT, TaskName.PUSH]
    assert page.data[0].clock is ClockMode.FAST and not page.data[0].is_finished
    listed = client_api.ArtifactsPublic.model_validate(
        cluster.client.get(f"{API}/jobs/{job.id}/artifacts", headers=alice.headers).json()
    )
    assert [(a.name, a.sha256) for a in listed.data] == [(stored.name, stored.sha256)]
    robots = client_api.RobotsPublic.model_validate(
        cluster.client.get(f"{API}/robots", headers=alice.headers).json()
    )
    assert [r.name for r in robots.data] == ["r1"]

    stream = cluster.client.get(f"{API}/jobs/{job.id}/events", headers=alice.headers)
    events = list(_events(stream.text))
    assert events[-1] == (None, "end", json.dumps({"state": "succeeded"}))
    parsed = [client_api.JobEvent.model_validate(json.loads(data)) for _, _, data in events[:-1]]
    assert [str(e.id) for e in parsed] == [event_id for event_id, _, _ in events[:-1]]
    assert parsed[-1].data["to"] == JobStatus.SUCCEEDED
