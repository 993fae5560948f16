"""An episode log from a stolen robot token: every way HDF5 has to make a read of the
uploaded file a read of another file is refused where the log arrives (the robot API's
upload answers 422 and keeps nothing), and again where the server reads it (the dataset
merge, the robot's download for videos).

The hostile files are real logs, written by the worker's own log writer, with one thing
changed by h5py as an attacker would: ``observations`` kept in the server's
``secrets.env`` (external storage), taken from another user's job (an external link or a
virtual dataset), behind a soft link, written with a filter the log never uses; plus
objects and rows the layout does not have.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
from _collection_logs import OBS_SIZE, write_job_log
from server_fixtures import API, Cluster

from trifinger_cluster.datasets.episode_log import EPISODE_LOG_FILE, check_log_file, read_episodes
from trifinger_cluster.datasets.merge import EpisodeSource, merge
from trifinger_cluster.datasets.records import EpisodeEnd

STEPS = 10
SECRET = "TRIFINGER_TOKEN_PEPPER=" + "k" * 43
#: the upload check is the same on both databases
sqlite_only = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)


def _external_storage(f: h5py.File, secret: Path, other: Path) -> None:
    rows = f["observations"].shape
    del f["observations"]
    f.create_dataset(
        "observations", shape=rows, dtype=np.float32, external=[(str(secret), 0, 1 << 20)]
    )


def _external_link(f: h5py.File, secret: Path, other: Path) -> None:
    del f["observations"]
    f["observations"] = h5py.ExternalLink(str(other), "observations")


def _virtual(f: h5py.File, secret: Path, other: Path) -> None:
    rows = f["observations"].shape
    layout = h5py.VirtualLayout(shape=rows, dtype=np.float32)
    layout[:] = h5py.VirtualSource(str(other), "observations", shape=rows)
    del f["observations"]
    f.create_virtual_dataset("observations", layout)


def _soft_link(f: h5py.File, secret: Path, other: Path) -> None:
    del f["rewards"]
    f["rewards"] = h5py.SoftLink("/episodes/duration_s")


def _lzf_filter(f: h5py.File, secret: Path, other: Path) -> None:
    data = f["observations"][:]
    del f["observations"]
    f.create_dataset("observations", data=data, compression="lzf", maxshape=(None, OBS_SIZE))


def _extra_dataset(f: h5py.File, secret: Path, other: Path) -> None:
    f.create_dataset("timing/notes", data=np.arange(3))


def _named_type(f: h5py.File, secret: Path, other: Path) -> None:
    f["kind"] = np.dtype(np.float32)


def _wrong_dtype(f: h5py.File, secret: Path, other: Path) -> None:
    data = f["observations"][:]
    del f["observations"]
    f.create_dataset("observations", data=data.astype(np.float64), maxshape=(None, OBS_SIZE))


def _claims_more_steps(f: h5py.File, secret: Path, other: Path) -> None:
    # a sparse dataset costs nothing on disk, and its reader would allocate what it claims
    f["episodes/n_steps"][-1] = 10**9


#: how each hostile log is changed, and what the refusal says
HOSTILE: dict[str, tuple[Callable[[h5py.File, Path, Path], None], str]] = {
    "external storage": (_external_storage, "observations keeps its data in external files"),
    "external link": (_external_link, "observations is an external link"),
    "virtual dataset": (_virtual, "observations is a virtual dataset"),
    "soft link": (_soft_link, "rewards is a soft link"),
    "unknown filter": (_lzf_filter, "observations is written with filter 32000"),
    "extra dataset": (_extra_dataset, "timing/notes is a dataset the layout does not have"),
    "named datatype": (_named_type, "kind is a Datatype, not a group or dataset"),
    "wrong dtype": (_wrong_dtype, "observations is float64"),
    "inflated rows": (_claims_more_steps, "are not consecutive episodes"),
}


def other_log(data_folder: Path) -> Path:
    """Another user's job's log in the folder's artifact store."""
    return data_folder / "artifacts" / "42" / "1" / EPISODE_LOG_FILE


@pytest.fixture
def data_folder(tmp_path: Path) -> Path:
    """A data folder as ``trifinger-cluster up`` lays it out: the secrets beside the
    artifacts, and another user's job's log in the store."""
    folder = tmp_path / "srv"
    other = other_log(folder)
    other.parent.mkdir(parents=True)
    (folder / "secrets.env").write_text(SECRET + "\n")
    write_job_log(other, 7, [EpisodeEnd.COMPLETED], STEPS)
    return folder


def hostile_log(tmp_path: Path, data_folder: Path, kind: str) -> Path:
    path = tmp_path / f"{kind.replace(' ', '-')}.hdf5"
    write_job_log(path, 1, [EpisodeEnd.COMPLETED, EpisodeEnd.COMPLETED], STEPS)
    change, _ = HOSTILE[kind]
    with h5py.File(path, "r+") as f:
        change(f, data_folder / "secrets.env", other_log(data_folder))
    return path


@sqlite_only
@pytest.mark.parametrize("kind", list(HOSTILE))
def test_the_robot_api_refuses_a_log_that_reads_elsewhere_and_keeps_nothing(
    cluster: Cluster, tmp_path: Path, data_folder: Path, kind: str
) -> None:
    alice = cluster.user("alice")
    robot = cluster.robot("r1")
    job_id = cluster.submit_ok(alice, n_episodes=2, robot="r1")
    assert cluster.dispatch()[0].job_id == job_id
    assert robot.claim(job_id).status_code == 200
    assert robot.report(job_id, "running").status_code == 204

    hostile = hostile_log(tmp_path, data_folder, kind).read_bytes()
    refused = robot.upload(job_id, EPISODE_LOG_FILE, hostile)
    assert refused.status_code == 422, refused.text
    detail = refused.json()["detail"]
    assert detail.startswith(f"artifact {EPISODE_LOG_FILE} refused: ")
    assert HOSTILE[kind][1] in detail, detail
    assert "k" * 43 not in detail
    folder = Path(cluster.settings.artifact_dir) / str(job_id) / "1"
    assert not folder.exists() or list(folder.iterdir()) == []
    listing = cluster.client.get(f"{API}/jobs/{job_id}/artifacts", headers=alice.headers)
    assert EPISODE_LOG_FILE not in {a["name"] for a in listing.json()["data"]}, listing.text

    honest = write_job_log(tmp_path / "honest.hdf5", 1, [EpisodeEnd.COMPLETED] * 2, STEPS)
    assert robot.upload(job_id, EPISODE_LOG_FILE, honest).is_success
    assert (folder / EPISODE_LOG_FILE).read_bytes() == honest


@sqlite_only
def test_what_is_not_hdf5_is_refused_with_why(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    robot = cluster.robot("r1")
    job_id = cluster.submit_ok(alice, n_episodes=1, robot="r1")
    cluster.dispatch()
    assert robot.claim(job_id).status_code == 200
    refused = robot.upload(job_id, EPISODE_LOG_FILE, b"\x89HDF\r\n\x1a\n not a real log")
    assert refused.status_code == 422
    assert "episodes.hdf5 is not an HDF5 file" in refused.json()["detail"]
    # what the server never reads is kept as sent
    assert robot.upload(job_id, "notes.txt", b"\x89HDF").is_success


@pytest.mark.parametrize("kind", ["external storage", "external link", "virtual dataset"])
def test_the_merge_refuses_a_hostile_log_already_on_disk(
    tmp_path: Path, data_folder: Path, kind: str
) -> None:
    """A log stored before uploads were checked (or by a path that skips the check) is
    refused again by the reader: the merge fails naming it, and nothing is written."""
    path = hostile_log(tmp_path, data_folder, kind)
    with pytest.raises(ValueError, match=HOSTILE[kind][1]):
        read_episodes(path)
    out = tmp_path / "out"
    source = EpisodeSource(path=path, job_id=1, robot="r1", commit="c" * 40)
    with pytest.raises(ValueError, match="not a readable episode log"):
        merge([source], out, "push-hostile", minari=False)
    written = b"".join(p.read_bytes() for p in out.rglob("*") if p.is_file())
    assert b"k" * 43 not in written


def test_a_job_longer_than_its_tasks_episodes_passes(tmp_path: Path) -> None:
    """A job may ask for longer episodes than its task's (a 1,450-step Push episode, as
    the broker-outage test's long job has): its log is the worker's own, and passes."""
    path = tmp_path / "long.hdf5"
    write_job_log(path, 1, [EpisodeEnd.COMPLETED], 1450)
    check_log_file(path)
    assert read_episodes(path).n_steps.tolist() == [1450]
