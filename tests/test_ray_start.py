"""A local Ray start is quiet: Ray always runs a (minimal) dashboard head, even with
include_dashboard=False, and a head that dies at start-up prints four ERROR lines."""

import re
import subprocess
import sys
from pathlib import Path

START = """
import ray
from cdreamer.run import start_ray
start_ray(None, 2)
print(ray._private.worker._global_node.get_session_dir_path(), flush=True)
ray.shutdown()
"""


def test_a_local_ray_start_prints_no_error_and_its_dashboard_head_comes_up():
    done = subprocess.run([sys.executable, "-c", START], capture_output=True, text=True,
                          timeout=180)
    assert done.returncode == 0, done.stderr[-3000:]
    errors = [line for line in done.stderr.splitlines() if re.search(r"\bERROR\b", line)]
    assert not errors, "\n".join(errors)
    log = Path(done.stdout.split()[-1]) / "logs" / "dashboard.log"
    assert log.is_file() and log.stat().st_size > 0, f"{log}: the dashboard head never logged"
    assert not re.search(r"\bERROR\b", log.read_text()), log.read_text()[-3000:]
