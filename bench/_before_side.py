"""Run a benchmark script of an older worktree on that worktree's code (not a benchmark).

The old code is imported through an import shim: a folder with a ``trifinger_cluster``
package whose subpackages are symlinks into the worktree, first on ``PYTHONPATH``. A
sandboxed policy process gets a cleared environment and a private ``/tmp``, so it would
import the installed (new) ``policy_interface`` instead, or nothing. This launcher makes
the sandbox see the shim (read-only bind, first on its ``PYTHONPATH``), checks that a
sandboxed interpreter imports the old ``wire.py``, records the peak RSS of the processes
below the policy process (bwrap's children) before it is shut down, and counts their
CPU time as the benchmark's (``MachineLoad.track`` tracked only bwrap, so the sandboxed
policy's CPU showed as other processes'). Then it runs the script unchanged, as
``__main__``.

    cd /tmp/before && PYTHONPATH=/tmp/before_pkg /work/main/.venv/bin/python \\
        /work/main/bench/_before_side.py bench/wire_roundtrip.py --sandbox
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import runpy
import shlex
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _proc_tree  # our only helper here; main() takes this folder off sys.path


def _patch(shim: Path, old_bench: Path) -> None:
    from trifinger_cluster.worker import policy_process, sandbox

    sys.path.insert(0, str(old_bench))
    import _common  # the old script's, imported first here to be patched

    original_track = _common.MachineLoad.track

    def track(self: Any, pid: int) -> None:
        original_track(self, pid)
        for child in _proc_tree.descendants(pid):
            with contextlib.suppress(OSError):  # gone meanwhile
                original_track(self, child)

    _common.MachineLoad.track = track  # type: ignore[method-assign]

    original_wrap = sandbox.Sandbox.wrap

    def wrap(
        self: sandbox.Sandbox, spec: sandbox.SandboxSpec, command: Sequence[str]
    ) -> tuple[list[str], Callable[[], None]]:
        env = dict(spec.env)
        env["PYTHONPATH"] = os.pathsep.join(
            [str(shim), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])]
        )
        spec = dataclasses.replace(spec, env=env, read_only=[*spec.read_only, shim])
        wrapped: tuple[list[str], Callable[[], None]] = original_wrap(self, spec, command)
        return wrapped

    sandbox.Sandbox.wrap = wrap  # type: ignore[method-assign, unused-ignore]

    original_shutdown = policy_process.PolicyProcess.shutdown

    def shutdown(self: policy_process.PolicyProcess) -> Any:
        if self.process.poll() is None:
            for line in _proc_tree.peak_lines(self.process.pid):
                print(line, flush=True)
        return original_shutdown(self)

    policy_process.PolicyProcess.shutdown = shutdown  # type: ignore[method-assign, unused-ignore]


def _check_sandboxed_import() -> str:
    from trifinger_cluster.worker.runtime import PolicyRuntime
    from trifinger_cluster.worker.sandbox import Sandbox, SandboxSpec

    runtime = PolicyRuntime.current()
    sandbox = Sandbox.create(runtime_paths=list(runtime.read_only_paths))
    with tempfile.TemporaryDirectory(prefix="trifinger-bench-check-") as tmp:
        spec = SandboxSpec(job_dir=Path(tmp), read_only=list(runtime.read_only_paths))
        code = "import trifinger_cluster.policy_interface.wire as w; print(w.__file__)"
        argv, preexec = sandbox.wrap(spec, [sys.executable, "-c", code])
        done = subprocess.run(
            argv, preexec_fn=preexec, capture_output=True, text=True, timeout=60, check=False
        )
    if done.returncode != 0:
        raise SystemExit(f"a sandboxed interpreter cannot import the old code: {done.stderr}")
    return done.stdout.strip()


def main() -> int:
    if len(sys.argv) < 2:
        print(__doc__)
        return 2
    import trifinger_cluster
    import trifinger_cluster.worker.job as job

    init = getattr(trifinger_cluster, "__file__", None)
    shim = Path(init).resolve().parent.parent if init else Path("/nonexistent")
    if not Path(job.__file__).is_relative_to(shim):
        raise SystemExit(
            f"trifinger_cluster is imported from {job.__file__}, not from an import shim: "
            "run with PYTHONPATH=<shim folder> (see bench/containment_cost.py)"
        )
    here = str(Path(__file__).resolve().parent)
    sys.path[:] = [p for p in sys.path if p != here]  # the old script's _common, not ours
    script = Path(sys.argv[1]).resolve()
    _patch(shim, script.parent)
    print(f"before side: code from {Path(job.__file__).resolve().parent.parent}", flush=True)
    print(f"before side: a sandboxed policy imports {_check_sandboxed_import()}", flush=True)
    print(
        "before side: reproduce: cd "
        f"{shlex.quote(os.getcwd())} && PYTHONPATH={shlex.quote(str(shim))} "
        f"{shlex.quote(sys.executable)} {shlex.quote(str(Path(__file__).resolve()))} "
        + " ".join(shlex.quote(a) for a in sys.argv[1:]),
        flush=True,
    )
    sys.argv = [str(script), *sys.argv[2:]]
    runpy.run_path(str(script), run_name="__main__")
    return 0


if __name__ == "__main__":
    sys.exit(main())
