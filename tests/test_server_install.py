"""The server-only install: a plain `pip install continual-dreamer` (no extra) resolves and
installs the replay server's dependencies alone, and its `replay-server` command serves a real
client; torch, Ray and the environments are the `agent` extra. Real pip (the lock, the usual
package index and cache), a fresh venv and a real server process; no mocks. The build runs in a
copy of the repo, so it leaves nothing (build/, *.egg-info) in the checkout."""

import ast
import importlib.metadata
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from cdreamer.cli import AGENT_MODULES
from replay_server.process import wait_listening

ROOT = Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SERVER_DEPS = {canonicalize_name(Requirement(r).name) for r in PROJECT["project"]["dependencies"]}
AGENT_DEPS = {canonicalize_name(Requirement(r).name)
              for r in PROJECT["project"]["optional-dependencies"]["agent"]}
# Never in a server-only install (the list; the agent extra's requirements are checked too).
HEAVY = {"torch", "ray", "gymnasium", "minigrid", "minihack", "nle", "tensorboard"}
PINS = {canonicalize_name(Requirement(line).name): str(Requirement(line).specifier)
        for line in (ROOT / "constraints.txt").read_text().splitlines()
        if line.strip() and not line.startswith("#")}
PIP_TIMEOUT = 600


def test_dependencies_split_as_documented():
    assert SERVER_DEPS == {"numpy", "grpcio", "grpcio-health-checking", "grpcio-reflection",
                           "protobuf", "tqdm"}
    assert HEAVY <= AGENT_DEPS and not SERVER_DEPS & AGENT_DEPS
    scripts = PROJECT["project"]["scripts"]
    assert scripts == {"cdreamer": "cdreamer.cli:main", "replay-server": "replay_server.cli:main"}
    # The lock pins every requirement exactly (torch's CPU build above all).
    for name in SERVER_DEPS | AGENT_DEPS:
        assert PINS.get(name, "").startswith("=="), f"{name} is not pinned in constraints.txt"
    assert PINS["torch"] == "==2.13.0"


def third_party_imports(package: str) -> set[str]:
    found = set()
    for path in (ROOT / package).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found |= {alias.name.partition(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module.partition(".")[0])
    first_party = {"cdreamer", "actors", "learner", "replay_server"}
    return {m for m in found if m not in sys.stdlib_module_names and m not in first_party}


def test_cli_names_every_agent_module():
    """Every third-party module the agent's packages import is either the server's or one that
    `cdreamer` names with the agent extra when it is missing."""
    owners = importlib.metadata.packages_distributions()
    server_modules = {m for m, dists in owners.items()
                      if {canonicalize_name(d) for d in dists} & SERVER_DEPS}
    imported = set().union(*(third_party_imports(p) for p in ("cdreamer", "actors", "learner")))
    assert imported - server_modules <= set(AGENT_MODULES), imported - server_modules - set(
        AGENT_MODULES)
    for module, requirement in AGENT_MODULES.items():  # each names a requirement of the extra
        if module in imported:
            assert canonicalize_name(Requirement(requirement).name) in AGENT_DEPS, module


def source_copy(where: Path) -> Path:
    """The files a build of the package reads, copied (a build writes build/ and *.egg-info
    beside them)."""
    where.mkdir()
    for name in ("pyproject.toml", "README.md", "constraints.txt"):
        shutil.copy2(ROOT / name, where / name)
    for pattern in PROJECT["tool"]["setuptools"]["packages"]["find"]["include"]:
        package = pattern.rstrip("*")
        shutil.copytree(ROOT / package, where / package,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return where


def pip(python: Path, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PIP_NO_CACHE_DIR")}
    done = subprocess.run([str(python), "-m", "pip", "--disable-pip-version-check", *args],
                          cwd=cwd, env=env, capture_output=True, text=True, timeout=PIP_TIMEOUT)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    return done


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return source_copy(tmp_path_factory.mktemp("install") / "src")


def test_plain_install_resolves_the_server_dependencies_alone(source, tmp_path):
    report = tmp_path / "report.json"
    pip(Path(sys.executable), "install", "--dry-run", "--ignore-installed", "--quiet",
        "--report", str(report), "-c", str(source / "constraints.txt"), str(source), cwd=tmp_path)
    resolved = {canonicalize_name(item["metadata"]["name"]): item["metadata"]["version"]
                for item in json.loads(report.read_text())["install"]}
    assert {"numpy", "grpcio", "protobuf"} <= set(resolved), resolved
    assert SERVER_DEPS <= set(resolved), resolved
    assert not (HEAVY | AGENT_DEPS) & set(resolved), (HEAVY | AGENT_DEPS) & set(resolved)
    for name, version in resolved.items():  # the lock decides every version
        if name != "continual-dreamer":
            assert PINS.get(name) == f"=={version}", (name, version, PINS.get(name))


@pytest.fixture(scope="module")
def server_venv(source, tmp_path_factory):
    """A fresh venv with `pip install -c constraints.txt <repo>`: the server-only install."""
    where = tmp_path_factory.mktemp("venv")
    venv = where / "venv"
    start = time.monotonic()
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    pip(python, "install", "--quiet", "-c", str(source / "constraints.txt"), str(source),
        cwd=where)
    print(f"server-only venv installed in {time.monotonic() - start:.1f} s")
    return venv


def venv_python(venv: Path, code: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    """CODE in the venv's python, from a directory outside the repo, no PYTHONPATH."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([str(venv / "bin" / "python"), "-c", code, *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120)


MISSING = """
import importlib, json, sys
found = {}
for name in sys.argv[1:]:
    try:
        importlib.import_module(name)
        found[name] = "imported"
    except ModuleNotFoundError as e:
        found[name] = e.name
import replay_server
found["replay_server"] = replay_server.__file__
print(json.dumps(found))
"""


def test_server_install_lacks_the_agent(server_venv, tmp_path):
    done = venv_python(server_venv, MISSING, "torch", "ray", "gymnasium", "minigrid", "minihack",
                       "nle", "tensorboard", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    found = json.loads(done.stdout)
    package = Path(found.pop("replay_server"))
    assert package.is_relative_to(server_venv), package  # the installed copy, not the repo's
    assert found == {name: name for name in found}, found  # each import failed on itself


def test_installed_cdreamer_runs_the_server_and_names_the_extra(server_venv, tmp_path):
    cdreamer = server_venv / "bin" / "cdreamer"
    served = subprocess.run([str(cdreamer), "replay-server", "--help"], capture_output=True,
                            text=True, timeout=60, cwd=tmp_path)
    assert served.returncode == 0 and "--capacity-steps" in served.stdout, served.stderr
    for command in ("train", "report", "sweep", "learner"):
        done = subprocess.run([str(cdreamer), command, "--help"], capture_output=True, text=True,
                              timeout=60, cwd=tmp_path)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1, (command, done.stderr)
        missing = re.fullmatch(rf"cdreamer {command}: module '(\w+)'( \(\S+\))? is not "
                               r"installed; .*", lines[0])
        assert missing and missing[1] in AGENT_MODULES, lines
        assert 'pip install "continual-dreamer[agent]"' in lines[0], lines

CLIENT = """
import json, sys
import numpy as np
from replay_server.client import ReplayClient
T = 12
episode = {"obs": np.arange(T * 3, dtype=np.uint8).reshape(T, 3),
           "reward": np.linspace(0, 1, T, dtype=np.float32),
           "is_first": np.arange(T) == 0}
with ReplayClient(sys.argv[1]) as client:
    client.wait_ready()
    inserted = client.insert([episode], metadata={"task": "install"})
    with client.sample(batch_size=2, sequence_length=5, num_batches=1) as batches:
        (batch,) = list(batches)
    info = client.info(group_by="task")
print(json.dumps({"admitted": inserted.admitted, "steps": info["steps_by_group"],
                  "shapes": {k: list(v.shape) for k, v in batch.items()},
                  "valid": bool(batch["valid"].all()),
                  "obs_ok": bool(np.isin(batch["obs"], episode["obs"]).all())}))
"""


def test_installed_replay_server_serves_a_client(server_venv, tmp_path):
    log = (tmp_path / "server.log").open("w+")
    server = subprocess.Popen(
        [str(server_venv / "bin" / "replay-server"), "--data-dir", str(tmp_path / "data"),
         "--capacity-steps", "100", "--port", "0"],
        stdout=subprocess.PIPE, stderr=log, text=True, cwd=tmp_path,
        env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    try:
        address = wait_listening(server)
        done = venv_python(server_venv, CLIENT, address, cwd=tmp_path)
        assert done.returncode == 0, done.stderr
        result = json.loads(done.stdout)
        shapes = result.pop("shapes")
        assert result == {"admitted": 1, "steps": {"install": 12}, "valid": True, "obs_ok": True}
        expected = {"obs": [2, 5, 3], "reward": [2, 5], "is_first": [2, 5], "valid": [2, 5]}
        assert {k: shapes.get(k) for k in expected} == expected, shapes
        server.send_signal(signal.SIGTERM)
        assert server.wait(timeout=60) == 0, (log.seek(0), log.read())[1]
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
        log.close()
