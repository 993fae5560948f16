"""Run untrusted user code (the build and the policy) inside bubblewrap.

What the sandboxed process gets (and nothing else):

* its own mount, PID, IPC, UTS (hostname ``sandbox``) and cgroup namespaces, and its own
  network namespace with only a loopback device (unless ``network=True``);
* read-only: ``/usr`` (with the merged-usr symlinks ``/bin``, ``/lib``, ...),
  ``/etc/ld.so.cache``, ``/etc/alternatives`` (Debian's tool symlinks), the Python
  installation the worker runs on (``sys.base_prefix``, bound at exactly that directory:
  here it lies under ``/root``, the rest of ``/root`` stays invisible) and the paths the
  caller lists (the job venv, the policy runtime, the source of
  ``trifinger_cluster.policy_interface``); with ``network=True`` also the resolver and
  TLS files of ``/etc``. No ``/home``, no other ``/root``, no worker config, no other
  job's folder, no ``/work``, ``/var``, ``/run``, ``/sys``;
* read-write: the job folder (same path as on the host) and ``/tmp``: for a job, the
  ``tmp`` folder of its capped workspace (:attr:`SandboxSpec.tmp_dir`), otherwise a
  private, size-capped tmpfs; a fresh ``/proc`` and a minimal ``/dev``;
* a cleared environment (only :attr:`SandboxSpec.env` plus PATH, HOME, LANG, ... defaults),
  no capabilities, ``no_new_privs``, a new session (no TTY injection), SIGKILL when the
  worker dies (``--die-with-parent``; when bwrap dies, the PID namespace's init dies and
  the kernel kills every process in it);
* for a job, membership of the job's cgroup (:attr:`SandboxSpec.cgroup`), joined in the
  child before ``exec``, then rlimits (inherited by bwrap and the sandboxed code):
  address space, CPU time, processes, file size, open files, no core dumps.

Limits per job, not per process
-------------------------------
Rlimits bound one process (``RLIMIT_AS``: three children of 2.5 GiB each pass a 4 GiB
limit) or one uid, and a size-capped tmpfs does not count the kernel memory of its inodes
(300,000 empty files: ~300 MB). So a job (its build and its policy, every process they
start, every file they write) is bounded as a whole by three mechanisms, set up per job
by :mod:`.job_limits` and handed to :meth:`Sandbox.wrap` through the spec:

* **cgroups** (:mod:`.cgroups`) for memory (page cache, tmpfs pages and the kernel
  memory of inodes included; no swap), process count (``pids.max``, threads included)
  and CPU (CFS bandwidth, ``sandbox_cpus``). Chosen because they are the kernel's own
  per-group accounting: the OOM killer acts inside the group only and its counters say
  afterwards which limit was hit. cgroup v2 is used for every controller it has; this
  host (and many container setups) has memory, pids and cpu on v1 only, where the
  worker may create child groups inside its own group. The group is joined in the child
  between fork and exec, so nothing of the job starts outside it; the sandbox cannot
  write cgroupfs, so nothing leaves it.
* **a capped tmpfs workspace** (:mod:`.workspace`): the job folder is a tmpfs the
  worker mounts with ``size=`` and ``nr_inodes=`` before fetching, and the sandbox's
  ``/tmp`` is a folder of that same mount, so all writable places share one byte and
  one inode budget and never reach the host's disk. Chosen over ``bwrap --size
  --tmpfs`` (bubblewrap cannot cap inodes, and it would only cover ``/tmp``) and over
  a loop-mounted image (needs loop devices, which containers rarely get, and mkfs per
  job, and leaves an image behind after a crash). Cost: the job's files are RAM; pages
  the job writes are charged to its memory cgroup, so files and processes share the
  memory budget. The worker's output folder ``JOB/output`` stays outside the
  workspace and is never bound into the sandbox.
* **a uid of its own** (:mod:`.sandbox_identity`): see below.

Measured here: creating a job's three groups with limits and removing them costs
~0.2 ms, mounting and unmounting the workspace ~0.1 ms, clearing a uid's keyrings
(one short helper process) a few ms.

Where one of these is missing (no root, a read-only cgroupfs, no mount permission) the
worker refuses jobs (:func:`.job_limits.startup_check`) unless the development setting
``allow_without_job_limits`` is given, which logs loudly; it never silently runs without.

One identity per sandbox
------------------------
``RLIMIT_NPROC`` and the kernel's user keyrings (``@u``, ``@us``, the persistent keyring)
belong to a host uid, and survive the processes that use them: with one uid for every
sandbox, one job's fork bomb starved a concurrent job, and a key one job added was
readable by another job 70 minutes later. So each concurrent sandbox runs as a uid of its
own, leased from a configured range (``sandbox_uid_first``, ``sandbox_uid_count``) with
an exclusive ``flock`` on a lock file per uid in a host-wide directory: concurrent
workers, other clusters and test sessions on one host never share a uid, and the kernel
drops the lock of a worker that dies. On lease and on release the uid's leftover
processes are killed and its keyrings cleared. A user namespace per sandbox was the
alternative (keyrings are per user namespace), but as root bwrap maps the inside uid onto
host root, which voids ``RLIMIT_NPROC`` and makes the job's files host-root's; a host
uid per slot keeps both the rlimit and the keyrings per job.

The process limit
-----------------
``RLIMIT_NPROC`` is counted per *real* user id of the host (kuid) and the kernel skips the
check entirely for uid 0 of the initial user namespace, whatever its capabilities. The
worker runs as root, so a limit on a root process is void, and bwrap's own
``--unshare-user --uid 65534`` does not help: it maps the inside uid onto the caller's
uid, i.e. still host root. What works (measured, see ``tests/test_sandbox.py``): bwrap
runs as root (so it can bind paths root can reach, e.g. ``/root/.pyenv/...``), keeps only
``CAP_SETUID``, ``CAP_SETGID``, ``CAP_SETPCAP`` and ``CAP_DAC_READ_SEARCH`` for the
command, and the command is
``setpriv --reuid=UID --regid=UID --clear-groups --bounding-set=-all --inh-caps=-all
--no-new-privs -- COMMAND``: the user code then runs as host uid ``UID`` (a job's leased
uid; 65534, *nobody*, for a bare :class:`Sandbox`) with empty capability sets, and
``RLIMIT_NPROC`` holds. For a job the cgroup's ``pids.max`` is the binding limit (it
counts bwrap's processes too, so it is reached first); ``RLIMIT_NPROC`` stays as a
backstop. Tried and rejected:

* ``setuid`` to 65534 before exec'ing bwrap (unprivileged user namespaces are allowed
  here): bwrap then resolves bind sources as 65534 and cannot reach the Python
  installation under ``/root`` (mode 0700);
* ``setresuid(65534, 0, 0)`` (bwrap's setuid mode): same path problem, and with a user
  namespace it fails with "setting up uid map: Invalid argument" and hangs;
* cgroup ``pids.max`` *instead of* ``RLIMIT_NPROC``: a bare :class:`Sandbox` (no job)
  has no cgroup; jobs use both (see above).

Consequences: the job folder must be writable by ``UID``; :meth:`Sandbox.wrap` chowns it
(recursively, never following symlinks, skipping hard-linked files) to ``UID:GID``. Keep
the worker's ``work_dir`` root-owned and mode 0700 so other host processes running as
``UID`` cannot reach job folders from outside. ``RLIMIT_NPROC`` counts *all* host
processes of ``UID``: concurrent sandboxes run under distinct uids (see above). Because
there is no user namespace in this mode, the sandboxed code could create one of its own
where the kernel allows unprivileged user namespaces: a seccomp filter loaded before bwrap
starts refuses that to everything in the sandbox (:mod:`.no_user_namespaces`).
``user.max_user_namespaces=0`` on robot hosts closes it a second time (bwrap as root does
not need them).

When the worker does not run as root, bwrap uses an unprivileged user namespace
(``--unshare-user --disable-userns``), no ``setpriv`` step and no chown; the process limit
then counts the worker user's own processes too.

If bubblewrap is missing or cannot create namespaces, :func:`probe` raises
:class:`SandboxUnavailable` with what to do. Running without a sandbox happens only through
``Sandbox(unsandboxed=True)`` or ``Sandbox.create(allow_unsandboxed=True)``, which log a
loud warning; never by default.

Note: the returned ``preexec_fn`` only writes the child's pid to ``cgroup.procs`` and calls
``setrlimit`` (plain syscalls), but Python documents ``preexec_fn`` as unsafe with threads
in general; it is what ``subprocess`` offers for work between fork and exec.

Why one file of about 600 lines: a third of it is this statement of what the sandbox
shuts out and why; the rest builds one bubblewrap command line, which a reviewer checks
against that statement in one read.
"""

from __future__ import annotations

import functools
import logging
import os
import resource
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .cgroups import JobCgroup
from .no_user_namespaces import FilterUnavailable, UserNamespaceFilter

log = logging.getLogger(__name__)

DEFAULT_BWRAP = "/usr/bin/bwrap"
DEFAULT_SETPRIV = "/usr/bin/setpriv"
#: host uid/gid the sandboxed code runs as when the worker is root (``nobody``)
DEFAULT_UID = 65534
DEFAULT_GID = 65534
SANDBOX_HOSTNAME = "sandbox"
_PROBE_TIMEOUT_S = 15.0

#: merged-usr top-level names; symlinks on the host become symlinks inside, real
#: directories are bound read-only
_TOP_LEVEL = ("/bin", "/sbin", "/lib", "/lib32", "/lib64", "/libx32")
#: read-only system files every sandbox gets (missing ones are skipped)
_SYSTEM_FILES = ("/etc/ld.so.cache", "/etc/alternatives")
#: only with network=True
_NETWORK_FILES = (
    "/etc/resolv.conf",
    "/etc/hosts",
    "/etc/nsswitch.conf",
    "/etc/host.conf",
    "/etc/gai.conf",
    "/etc/ssl",
    "/etc/ca-certificates",
    "/etc/pki",
)
#: mounts the sandbox creates itself; never re-created as directories
_SPECIAL = ("/", "/tmp", "/proc", "/dev", "/usr", *_TOP_LEVEL)


class SandboxUnavailable(RuntimeError):
    """bubblewrap cannot sandbox here; the worker refuses jobs. ``reason`` says what to do."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class SandboxLimits:
    address_space_bytes: int = 4 * 1024**3
    cpu_time_s: int = 3600
    max_processes: int = 256
    file_size_bytes: int = 2 * 1024**3
    open_files: int = 1024
    #: size cap of the private /tmp (tmpfs lives in RAM, outside RLIMIT_AS)
    tmpfs_bytes: int = 512 * 1024**2

    def __post_init__(self) -> None:
        for name in (
            "address_space_bytes",
            "cpu_time_s",
            "max_processes",
            "file_size_bytes",
            "open_files",
            "tmpfs_bytes",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"SandboxLimits.{name} must be > 0")


@dataclass(frozen=True)
class SandboxSpec:
    #: bound read-write at the same path; also the default HOME and working directory
    job_dir: Path
    #: extra paths bound read-only at the same path (job venv, runtime prefix, sources)
    read_only: Sequence[Path] = ()
    #: the only environment inside, on top of PATH/HOME/LANG/... defaults (which it overrides)
    env: Mapping[str, str] = field(default_factory=dict)
    limits: SandboxLimits = field(default_factory=SandboxLimits)
    network: bool = False
    #: working directory inside; default ``job_dir``
    cwd: Path | None = None
    #: bound read-write at ``/tmp`` (the job's capped workspace); None: a private tmpfs
    #: of ``limits.tmpfs_bytes``
    tmp_dir: Path | None = None
    #: the job's cgroup; the child joins it before exec, so bwrap and all below are in it
    cgroup: JobCgroup | None = None


def default_env(spec: SandboxSpec) -> dict[str, str]:
    """The environment inside: a few safe defaults, then ``spec.env``."""
    env = {
        "PATH": "/usr/local/bin:/usr/bin:/bin",
        "HOME": str(spec.job_dir),
        "TMPDIR": "/tmp",
        "LANG": "C.UTF-8",
        "LC_ALL": "C.UTF-8",
        "PYTHONDONTWRITEBYTECODE": "1",
        "USER": "sandbox",
        "LOGNAME": "sandbox",
    }
    env.update(spec.env)
    for key, value in env.items():
        if not key or "=" in key or "\0" in key or "\0" in value:
            raise ValueError(f"invalid environment variable for the sandbox: {key!r}")
    return env


def _rlimits(limits: SandboxLimits) -> list[tuple[int, int]]:
    wanted = [
        (resource.RLIMIT_AS, limits.address_space_bytes),
        (resource.RLIMIT_CPU, limits.cpu_time_s),
        (resource.RLIMIT_NPROC, limits.max_processes),
        (resource.RLIMIT_FSIZE, limits.file_size_bytes),
        (resource.RLIMIT_NOFILE, limits.open_files),
        (resource.RLIMIT_CORE, 0),
    ]
    if os.geteuid() == 0:
        return wanted
    # without CAP_SYS_RESOURCE a limit cannot go above the current hard limit
    out = []
    for which, value in wanted:
        hard = resource.getrlimit(which)[1]
        out.append((which, value if hard == resource.RLIM_INFINITY else min(value, hard)))
    return out


def rlimit_preexec(limits: SandboxLimits, cgroup: JobCgroup | None = None) -> Callable[[], None]:
    """A ``preexec_fn`` that moves the child into ``cgroup`` (if any), then sets soft =
    hard = the limit for the child and its descendants."""
    pairs = _rlimits(limits)
    join = cgroup.preexec() if cgroup is not None else None

    def apply() -> None:
        if join is not None:
            join()
        for which, value in pairs:
            resource.setrlimit(which, (value, value))

    return apply


@functools.cache
def _user_namespace_filter() -> Callable[[], None]:
    """Loads :mod:`.no_user_namespaces`' filter (built once); a no-op, said once, on an
    architecture it does not know."""
    try:
        return UserNamespaceFilter.build().load
    except FilterUnavailable as error:
        log.warning("event=sandbox_userns_filter_unavailable %s", error)
        return lambda: None


def _and_then(first: Callable[[], None], then: Callable[[], None]) -> Callable[[], None]:
    def both() -> None:
        first()
        then()

    return both


def _abs(path: Path | str, what: str) -> Path:
    p = Path(path)
    if not p.is_absolute():
        raise ValueError(f"sandbox {what} must be an absolute path: {p}")
    return Path(os.path.normpath(p))


def _under(path: Path, root: str) -> bool:
    return path == Path(root) or Path(root) in path.parents


class Sandbox:
    """Builds bubblewrap command lines; one instance per worker.

    ``uid``/``gid``: host ids the user code runs as when the worker is root.
    ``runtime_paths``: bound read-only into every sandbox; default the Python installation
    the worker runs on (``sys.base_prefix``). ``unsandboxed=True`` (development only) turns
    :meth:`wrap` into "rlimits and a cleared environment, no isolation".
    """

    def __init__(
        self,
        *,
        bwrap: str | Path = DEFAULT_BWRAP,
        setpriv: str | Path = DEFAULT_SETPRIV,
        uid: int = DEFAULT_UID,
        gid: int = DEFAULT_GID,
        runtime_paths: Sequence[Path] | None = None,
        unsandboxed: bool = False,
    ) -> None:
        if uid == 0 or gid == 0:
            raise ValueError("the sandbox uid/gid must not be 0 (root ignores RLIMIT_NPROC)")
        self.bwrap = str(bwrap)
        self.setpriv = str(setpriv)
        self.uid = uid
        self.gid = gid
        if runtime_paths is None:
            runtime_paths = [Path(sys.base_prefix)]
        self.runtime_paths = tuple(_abs(p, "runtime path") for p in runtime_paths)
        self.unsandboxed = unsandboxed
        if unsandboxed:
            log.warning(
                "event=sandbox_disabled SANDBOX DISABLED (development setting "
                "allow_unsandboxed): user code runs WITHOUT isolation, with host network, "
                "files and environment of this user; never use this on a robot"
            )

    @classmethod
    def create(cls, *, allow_unsandboxed: bool = False, **kwargs: object) -> Sandbox:
        """A probed sandbox; if bwrap cannot work here, raise :class:`SandboxUnavailable`,
        or, only with ``allow_unsandboxed``, warn loudly and return an unsandboxed one."""
        sandbox = cls(**kwargs)  # type: ignore[arg-type]
        try:
            sandbox.probe()
        except SandboxUnavailable as exc:
            if not allow_unsandboxed:
                raise
            log.warning("event=sandbox_unavailable reason=%r", exc.reason)
            kwargs["unsandboxed"] = True
            return cls(**kwargs)  # type: ignore[arg-type]
        return sandbox

    @property
    def drops_uid(self) -> bool:
        """True when bwrap runs as root and the code is switched to ``uid`` by setpriv."""
        return os.geteuid() == 0

    # -- probing ---------------------------------------------------------------------

    def probe(self) -> None:
        """Raise :class:`SandboxUnavailable` unless bwrap can run ``true`` with the flags
        :meth:`wrap` uses. The result is cached per process (and configuration)."""
        if self.unsandboxed:
            return
        key = (self.bwrap, self.setpriv, self.uid, self.gid, os.geteuid(), self.runtime_paths)
        if key not in _PROBE_CACHE:
            _PROBE_CACHE[key] = self._probe_uncached()
        reason = _PROBE_CACHE[key]
        if reason is not None:
            raise SandboxUnavailable(reason)

    def _probe_uncached(self) -> str | None:
        bwrap = shutil.which(self.bwrap)
        if bwrap is None:
            return (
                f"bubblewrap (bwrap) not found at {self.bwrap}: apt-get install bubblewrap; "
                "the worker refuses to run jobs without a sandbox"
            )
        if self.drops_uid and shutil.which(self.setpriv) is None:
            return (
                f"setpriv not found at {self.setpriv}: apt-get install util-linux; "
                "it switches sandboxed code to an unprivileged uid"
            )
        for p in self.runtime_paths:
            if not p.exists():
                return f"sandbox runtime path {p} does not exist"
        with tempfile.TemporaryDirectory(prefix="trifinger-sandbox-probe-") as tmp:
            spec = SandboxSpec(job_dir=Path(tmp))
            argv, preexec = self.wrap(spec, ["/usr/bin/true"])
            try:
                proc = subprocess.run(
                    argv,
                    preexec_fn=preexec,
                    stdin=subprocess.DEVNULL,
                    capture_output=True,
                    timeout=_PROBE_TIMEOUT_S,
                    check=False,
                )
            except subprocess.TimeoutExpired:
                return f"bwrap did not finish a trivial sandbox in {_PROBE_TIMEOUT_S:.0f} s"
            except OSError as exc:
                return f"bubblewrap (bwrap) cannot be executed ({exc}): apt-get install bubblewrap"
        if proc.returncode != 0:
            stderr = proc.stderr.decode(errors="replace").strip() or f"exit {proc.returncode}"
            return (
                f"bwrap cannot create namespaces: {stderr}; run the worker as root in a "
                "container that permits namespaces (e.g. docker --security-opt "
                "seccomp=unconfined --security-opt apparmor=unconfined, or --privileged), "
                "or allow unprivileged user namespaces (sysctl user.max_user_namespaces>0, "
                "kernel.unprivileged_userns_clone=1)"
            )
        return None

    # -- command lines -----------------------------------------------------------------

    def wrap(
        self, spec: SandboxSpec, command: Sequence[str]
    ) -> tuple[list[str], Callable[[], None]]:
        """``(argv, preexec_fn)`` for ``subprocess.Popen(argv, preexec_fn=preexec_fn)``.

        As root this also chowns ``spec.job_dir`` to the sandbox uid (see module doc).
        """
        if not command:
            raise ValueError("empty sandbox command")
        env = default_env(spec)
        job_dir = _abs(spec.job_dir, "job_dir")
        cwd = _abs(spec.cwd, "cwd") if spec.cwd is not None else job_dir
        preexec = rlimit_preexec(spec.limits, spec.cgroup)
        if self.drops_uid and not self.unsandboxed:
            preexec = _and_then(preexec, _user_namespace_filter())
        if self.unsandboxed:
            log.warning(
                "event=sandbox_disabled running %r WITHOUT sandbox (allow_unsandboxed)",
                command[0],
            )
            return self._unsandboxed_argv(env, cwd, command), preexec
        if not job_dir.is_dir():
            raise FileNotFoundError(f"sandbox job_dir does not exist: {job_dir}")
        if self.drops_uid:
            self.prepare_job_dir(job_dir, opaque=spec.tmp_dir)
        return self._bwrap_argv(spec, job_dir, cwd, env, command), preexec

    def _unsandboxed_argv(
        self, env: Mapping[str, str], cwd: Path, command: Sequence[str]
    ) -> list[str]:
        env_bin = shutil.which("env") or "/usr/bin/env"
        if "=" in command[0]:
            raise ValueError(f"command name must not contain '=': {command[0]!r}")
        return [
            env_bin,
            "-i",
            f"--chdir={cwd}",
            *(f"{k}={v}" for k, v in env.items()),
            *command,
        ]

    def _namespace_args(self, network: bool) -> list[str]:
        if self.drops_uid:
            # no user namespace: as root it would map the inside uid onto host root and
            # setpriv could not switch to an unprivileged host uid
            args = [
                "--unshare-pid",
                "--unshare-ipc",
                "--unshare-uts",
                "--unshare-cgroup-try",
            ]
            if not network:
                args.append("--unshare-net")
            return args
        args = ["--unshare-all", "--unshare-user", "--disable-userns"]
        if network:
            args.append("--share-net")
        return args

    def _bwrap_argv(
        self,
        spec: SandboxSpec,
        job_dir: Path,
        cwd: Path,
        env: Mapping[str, str],
        command: Sequence[str],
    ) -> list[str]:
        argv = [self.bwrap, *self._namespace_args(spec.network)]
        argv += ["--hostname", SANDBOX_HOSTNAME, "--die-with-parent", "--new-session"]
        if self.drops_uid:
            # kept only until setpriv switches the uid, which clears every set: SETUID/SETGID
            # for the switch, SETPCAP to empty the bounding set, DAC_READ_SEARCH for bwrap's
            # own --chdir into the job folder (owned by the sandbox uid, maybe mode 0700)
            argv += ["--cap-drop", "ALL"]
            for cap in ("CAP_SETUID", "CAP_SETGID", "CAP_SETPCAP", "CAP_DAC_READ_SEARCH"):
                argv += ["--cap-add", cap]
        else:
            argv += ["--cap-drop", "ALL"]
        argv.append("--clearenv")
        for key, value in env.items():
            argv += ["--setenv", key, value]

        # system: /usr and the merged-usr links, a few /etc files
        argv += ["--ro-bind", "/usr", "/usr"]
        for top in _TOP_LEVEL:
            if os.path.islink(top):
                argv += ["--symlink", os.readlink(top), top]
            elif os.path.isdir(top):
                argv += ["--ro-bind", top, top]
        # /etc would otherwise appear as root's 0700 parent of the files below, and tools
        # (pip's distro) treat "permission denied" differently from "not there"
        argv += ["--perms", "0755", "--dir", "/etc"]
        system_files = list(_SYSTEM_FILES)
        if spec.network:
            system_files += _NETWORK_FILES
        for path in system_files:
            argv += ["--ro-bind-try", path, path]
        argv += ["--proc", "/proc", "--dev", "/dev"]
        if spec.tmp_dir is not None:
            # bound by path by bwrap as root: it must lie where the job cannot swap it for
            # a symlink (the workspace binds it at a root-owned path)
            tmp_dir = _abs(spec.tmp_dir, "tmp_dir")
            if tmp_dir.is_symlink() or not tmp_dir.is_dir():
                raise FileNotFoundError(f"sandbox tmp_dir is not a directory: {tmp_dir}")
            argv += ["--bind", str(tmp_dir), "/tmp"]
        else:
            argv += ["--perms", "1777", "--size", str(spec.limits.tmpfs_bytes)]
            argv += ["--tmpfs", "/tmp"]

        # the runtime, the caller's read-only paths and the job folder
        binds: list[tuple[Path, bool]] = []
        for p in (*self.runtime_paths, *(_abs(p, "read_only path") for p in spec.read_only)):
            if any(_under(p, s) for s in ("/usr", *_TOP_LEVEL)):
                continue  # already visible read-only
            if p == Path("/"):
                raise ValueError("refusing to bind / into the sandbox")
            if not p.exists():
                raise FileNotFoundError(f"sandbox read_only path does not exist: {p}")
            binds.append((p, False))
        if any(_under(job_dir, s) for s in _SPECIAL if s not in ("/", "/tmp")):
            raise ValueError(f"sandbox job_dir must not lie under a system path: {job_dir}")
        binds.append((job_dir, True))
        # bwrap creates missing parents with the host's modes (e.g. /root 0700), which the
        # unprivileged uid could not traverse: create them first as 0755 on the tmpfs root
        for parent in _parents_to_create(p for p, _ in binds):
            argv += ["--perms", "0755", "--dir", str(parent)]
        # parents before children, so a read-write job folder inside a read-only bind works
        for p, writable in sorted(binds, key=lambda b: (len(b[0].parts), str(b[0]))):
            argv += ["--bind" if writable else "--ro-bind", str(p), str(p)]
        argv += ["--chdir", str(cwd)]
        argv.append("--")
        if self.drops_uid:
            argv += [
                self.setpriv,
                f"--reuid={self.uid}",
                f"--regid={self.gid}",
                "--clear-groups",
                "--inh-caps=-all",
                "--bounding-set=-all",
                "--no-new-privs",
                "--",
            ]
        argv += list(command)
        return argv

    # -- the job folder ----------------------------------------------------------------

    def prepare_job_dir(self, job_dir: Path, opaque: Path | None = None) -> None:
        """Make ``job_dir`` writable by the sandbox uid: chown the tree to ``uid:gid``.

        Symlinks are not followed (``lchown``), and files with more than one hard link are
        left alone (a hard link could point at a file outside the job folder). ``opaque``
        (the sandbox's /tmp) is chowned itself but not walked: all the job put there is its
        own already, and what bwrap created there (parents of a job folder that lies under
        /tmp) must stay root's, or the job could write into what looks like host paths.
        """
        if not self.drops_uid:
            return
        root = Path(job_dir)
        os.chown(root, self.uid, self.gid, follow_symlinks=False)
        skip: tuple[int, int] | None = None
        if opaque is not None:
            st = os.lstat(opaque)
            os.chown(opaque, self.uid, self.gid, follow_symlinks=False)
            skip = (st.st_dev, st.st_ino)  # also when it is reachable inside job_dir

        def walked(parent: str, name: str) -> bool:
            st = os.lstat(os.path.join(parent, name))
            return (st.st_dev, st.st_ino) != skip

        for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
            if skip is not None:
                dirnames[:] = [d for d in dirnames if walked(dirpath, d)]
            for name in (*dirnames, *filenames):
                path = os.path.join(dirpath, name)
                st = os.lstat(path)
                if st.st_uid == self.uid and st.st_gid == self.gid:
                    continue
                if not os.path.isdir(path) and not os.path.islink(path) and st.st_nlink > 1:
                    log.warning("event=sandbox_chown_skipped path=%s reason=hardlinked", path)
                    continue
                os.chown(path, self.uid, self.gid, follow_symlinks=False)


def _parents_to_create(paths: Iterable[Path]) -> list[Path]:
    parents: set[Path] = set()
    for p in paths:
        for parent in p.parents:
            if str(parent) not in _SPECIAL:
                parents.add(parent)
    return sorted(parents, key=lambda p: (len(p.parts), str(p)))


_PROBE_CACHE: dict[tuple[object, ...], str | None] = {}


def probe(bwrap: str | Path = DEFAULT_BWRAP) -> None:
    """Raise :class:`SandboxUnavailable` unless the default sandbox works here (cached)."""
    Sandbox(bwrap=bwrap).probe()


def wrap(
    spec: SandboxSpec, command: Sequence[str], sandbox: Sandbox | None = None
) -> tuple[list[str], Callable[[], None]]:
    """:meth:`Sandbox.wrap` with a default :class:`Sandbox`."""
    return (sandbox or Sandbox()).wrap(spec, command)
