"""policy_interface runs next to user code and in researchers' environments: keep it light."""

import subprocess
import sys

HEAVY = ("pybullet", "trifinger_simulation", "trifinger_rl_datasets", "h5py", "matplotlib", "torch")


def test_policy_interface_imports_only_numpy_and_gymnasium() -> None:
    code = (
        "import sys\n"
        "import trifinger_cluster.policy_interface\n"
        "import trifinger_cluster.policy_interface.policy_host\n"
        "import trifinger_cluster.policy_interface.experiment_config\n"
        f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert result.stdout.strip() == ""


def test_policy_interface_never_imports_worker_or_server() -> None:
    code = (
        "import sys\n"
        "import trifinger_cluster.policy_interface.policy_host\n"
        "print(','.join(m for m in sys.modules if m.startswith(('trifinger_cluster.worker', "
        "'trifinger_cluster.server', 'trifinger_cluster.client'))))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert result.stdout.strip() == ""
