"""deploy/: every file parses and names only commands and flags the code accepts; what can run
here does (the cluster script with stand-in binaries, the image's health probe against a real
replay server). No network, no real cluster, no docker."""

import configparser
import copy
import importlib
import importlib.metadata
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import jsonschema
import pytest
import ray
import ray.autoscaler
import yaml
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from cdreamer.cli import COMMANDS
from replay_server.cli import build_parser
from replay_server.process import wait_listening

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
SCRIPT = DEPLOY / "local-cluster.sh"
DEPLOY_FILES = ["local-cluster.sh", "cluster.yaml", "kuberay-rayjob.yaml", "replay-server.service",
                "Dockerfile.replay-server", "README.md"]
RAY_IMAGE = f"{ray.__version__}-py{sys.version_info.major}{sys.version_info.minor}"


def text(name: str) -> str:
    return (DEPLOY / name).read_text()


def parses(parser, argv: list[str]):
    try:
        return parser.parse_args(argv)
    except SystemExit:
        pytest.fail(f"{parser.prog} rejects {argv} (its error is in the captured stderr)")


def joined_lines(name: str) -> list[str]:
    """The file's lines, backslash continuations joined."""
    return re.sub(r"\\\n\s*", " ", text(name)).splitlines()


def test_every_yaml_parses():
    found = sorted(p.name for p in DEPLOY.glob("*.yaml"))
    assert found == ["cluster.yaml", "kuberay-rayjob.yaml"]
    for name in found:
        assert isinstance(yaml.safe_load(text(name)), dict), name


def test_cluster_yaml_is_valid_for_rays_launcher():
    config = yaml.safe_load(text("cluster.yaml"))
    schema = json.loads((Path(ray.autoscaler.__file__).parent / "ray-schema.json").read_text())
    jsonschema.validate(config, schema)
    # What `ray up` does before it talks to AWS: fill in the provider's defaults, check again.
    from ray.autoscaler._private.commands import prepare_config
    from ray.autoscaler._private.util import validate_config
    validate_config(prepare_config(copy.deepcopy(config)))

    types = config["available_node_types"]
    workers = {n: t for n, t in types.items() if n != config["head_node_type"]}
    assert any(t["resources"].get("GPU") for t in workers.values()), "no GPU worker type"
    assert any(t["resources"].get("CPU") and not t["resources"].get("GPU")
               for t in workers.values()), "no CPU worker type"
    images = [config["docker"]["image"]] + [t["docker"]["worker_image"] for t in types.values()
                                            if "worker_image" in t.get("docker", {})]
    assert all(f"rayproject/ray:{RAY_IMAGE}" in image for image in images), images
    (remote_repo,) = config["file_mounts"]
    installs = config["setup_commands"] + [c for t in types.values()
                                           for c in t.get("worker_setup_commands", [])]
    for command in installs:  # the repo with the agent extra, locked
        argv = shlex.split(command)
        assert argv[argv.index("-c") + 1] == f"{remote_repo}/constraints.txt", command
        assert argv[argv.index("-e") + 1] == f"{remote_repo}[agent]", command


def test_rayjob_runs_a_sweep_with_shared_run_dirs():
    job = yaml.safe_load(text("kuberay-rayjob.yaml"))
    assert (job["apiVersion"], job["kind"]) == ("ray.io/v1", "RayJob")
    entrypoint = shlex.split(job["spec"]["entrypoint"])
    assert entrypoint[:2] == ["cdreamer", "sweep"]
    cluster = job["spec"]["rayClusterSpec"]
    assert cluster["rayVersion"] == ray.__version__
    assert cluster["workerGroupSpecs"], "no worker groups"
    pods = [cluster["headGroupSpec"]["template"]["spec"]] + [
        group["template"]["spec"] for group in cluster["workerGroupSpecs"]]
    run_dir = Path(entrypoint[entrypoint.index("--dir") + 1])
    for pod in pods:
        assert pod["containers"] and all(c["image"] for c in pod["containers"])
        claims = {v["name"]: v["persistentVolumeClaim"]["claimName"] for v in pod["volumes"]
                  if "persistentVolumeClaim" in v}
        # --dir lies on the same claim in every pod: each trial writes from its own pod.
        mounted = {claims.get(m["name"]) for c in pod["containers"]
                   for m in c.get("volumeMounts", []) if run_dir.is_relative_to(m["mountPath"])}
        assert mounted == {"cdreamer-runs"}, pod


def test_every_cdreamer_command_named_exists():
    named = set()  # the Dockerfile's (ENTRYPOINT) is checked with it below
    for name in set(DEPLOY_FILES) - {"Dockerfile.replay-server"}:
        named |= set(re.findall(r'\bcdreamer"?[ \t]+([a-z][a-z-]*)', text(name)))
    assert {"sweep", "replay-server"} <= named  # the search finds what the files use
    assert named <= set(COMMANDS), named - set(COMMANDS)


class _Parsed(BaseException):
    """Raised by the patched `ray.init`; not an Exception, so no start-up retry handler takes it."""


def test_every_sweep_invocation_is_accepted(monkeypatch):
    """Each complete `cdreamer sweep` line in deploy/ runs `cdreamer sweep` up to connecting to
    Ray: flags, presets, variants and seeds all accepted."""
    invocations = []
    for name in DEPLOY_FILES:
        for line in joined_lines(name):
            for match in re.finditer(r"(cdreamer|local-cluster\.sh) sweep ([^`#|;&]*)", line):
                if "--preset" not in match[2]:
                    continue  # prose or a usage line, not a command
                argv = shlex.split(match[2])
                if match[1] == "local-cluster.sh":
                    argv = ["--ray-address", "127.0.0.1:6379", *argv]
                invocations.append(argv)
    assert len(invocations) >= 4, invocations  # README (2), cluster.yaml, the RayJob

    module, function = COMMANDS["sweep"][0].split(":")
    main = getattr(importlib.import_module(module), function)

    def init(*args, **kwargs):
        raise _Parsed(kwargs.get("address", args[0] if args else None))

    monkeypatch.setattr(ray, "init", init)
    for argv in invocations:
        try:
            with pytest.raises(_Parsed) as parsed:
                main(argv)
        except SystemExit as e:
            pytest.fail(f"cdreamer sweep {shlex.join(argv)}: exit {e.code}")
        assert parsed.value.args[0] == argv[argv.index("--ray-address") + 1]


def systemd_unit() -> configparser.ConfigParser:
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.read_string(text("replay-server.service"))
    return unit


def test_systemd_unit_runs_the_replay_server():
    unit = systemd_unit()
    assert {"Unit", "Service", "Install"} <= set(unit.sections())
    service = unit["Service"]
    argv = shlex.split(service["ExecStart"].replace("\\\n", " "))
    assert Path(argv[0]).is_absolute() and Path(argv[0]).name == "cdreamer"
    assert argv[1] == "replay-server"
    args = parses(build_parser(), argv[2:])
    assert (args.host, args.port) == ("0.0.0.0", 50051)
    assert args.data_dir == Path("/var/lib") / service["StateDirectory"]
    assert not any(a.startswith("--auth-token") for a in argv) and service["EnvironmentFile"]
    assert service["Restart"] == "on-failure" and service["KillSignal"] == "SIGTERM"
    assert float(service["TimeoutStopSec"].removesuffix("s")) > args.grace
    assert unit["Install"]["WantedBy"]


@pytest.mark.skipif(not shutil.which("systemd-analyze"), reason="no systemd-analyze here")
def test_systemd_accepts_the_unit(tmp_path):
    """systemd's own parser: no unknown keys or bad values. The binary is this venv's (the
    unit's is where a server installs it); a missing User= is not checked."""
    venv_cdreamer = Path(sys.executable).parent / "cdreamer"
    unit = text("replay-server.service").replace("/opt/continual-dreamer/.venv/bin/cdreamer",
                                                 str(venv_cdreamer))
    assert str(venv_cdreamer) in unit
    (tmp_path / "cdreamer-replay.service").write_text(unit)
    done = subprocess.run(["systemd-analyze", "verify", str(tmp_path / "cdreamer-replay.service")],
                          check=False, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and not done.stderr.strip(), done.stderr


def dockerfile() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) in order; comments dropped, continuations joined."""
    lines = [line for line in text("Dockerfile.replay-server").splitlines()
             if not line.lstrip().startswith("#")]
    joined = re.sub(r"\\\n\s*", " ", "\n".join(lines))
    return [(line.split(None, 1)[0].upper(), line.split(None, 1)[1].strip())
            for line in joined.splitlines() if line.strip()]


def instruction(name: str) -> list[str]:
    return [args for ins, args in dockerfile() if ins == name]


def test_dockerfile_runs_the_replay_server():
    assert instruction("FROM") == ["python:3.11-slim"]
    assert instruction("EXPOSE") == ["50051"]
    argv = json.loads(instruction("ENTRYPOINT")[-1]) + json.loads(instruction("CMD")[-1])
    assert argv[:2] == ["cdreamer", "replay-server"]
    args = parses(build_parser(), argv[2:])
    assert (args.host, args.port) == ("0.0.0.0", 50051)
    assert instruction("VOLUME") == [str(args.data_dir)]
    for copy_args in instruction("COPY"):
        for source in copy_args.split()[:-1]:
            assert (ROOT / source).exists(), source


def pip_installs() -> list[list[str]]:
    """The arguments of each `pip install` in the Dockerfile's RUNs."""
    out = []
    for run in instruction("RUN"):
        for command in run.split("&&"):
            argv = shlex.split(command)
            if argv[:2] == ["pip", "install"]:
                out.append(argv[2:])
    return out


def requirement_closure(names) -> set[str]:
    seen, todo = set(), [canonicalize_name(n) for n in names]
    while todo:
        name = todo.pop()
        if name not in seen:
            seen.add(name)
            for line in importlib.metadata.requires(name) or []:
                req = Requirement(line)
                if req.marker is None or req.marker.evaluate({"extra": ""}):
                    todo.append(canonicalize_name(req.name))
    return seen


def image_distributions() -> set[str]:
    """What the image installs: the package, pinned by the lock, with its own dependencies (the
    server's; the agent's are an extra the image does not ask for)."""
    (package,) = pip_installs()
    assert "--no-deps" not in package and package[-1] == "."  # the package's own dependencies
    assert package[package.index("-c") + 1] == "constraints.txt"
    assert [a for a in package if not a.startswith("-")] == ["constraints.txt", "."]  # no extra
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    deps = [Requirement(line).name for line in project["dependencies"]]
    pinned = {canonicalize_name(Requirement(line).name)
              for line in (ROOT / "constraints.txt").read_text().splitlines()
              if line.strip() and not line.startswith("#")}
    assert {canonicalize_name(n) for n in deps} <= pinned, "a dependency the lock lacks"
    return requirement_closure(deps)


# Runs CODE (argv[2]) in this venv with only the image's distributions importable: any other
# installed one, and first-party packages the image does not copy, raise ModuleNotFoundError.
IMAGE_PYTHON = """
import importlib.abc, importlib.metadata, json, re, sys
allowed, copied = json.loads(sys.argv[1])
owners = importlib.metadata.packages_distributions()
class Image(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        top = name.partition(".")[0]
        dists = {re.sub(r"[-_.]+", "-", d).lower() for d in owners.get(top, [])}
        if dists and not (dists & set(allowed) or dists == {"continual-dreamer"} and top in copied):
            raise ModuleNotFoundError(f"{name} is not in the image", name=name)
sys.meta_path.insert(0, Image())
exec(sys.argv[2])
"""


def image_python(tmp_path: Path, code: str, copied: list[str], **kwargs) -> subprocess.Popen:
    script = tmp_path / "image_python.py"
    script.write_text(IMAGE_PYTHON)
    image = json.dumps([sorted(image_distributions()), copied])
    return subprocess.Popen([sys.executable, str(script), image, code], cwd=tmp_path, text=True,
                            **kwargs)


def test_image_entrypoint_serves_and_its_healthcheck_tells(tmp_path):
    """The image's ENTRYPOINT + CMD (plus a data dir and a free port on loopback) with only what
    the image installs and copies importable: it serves, the HEALTHCHECK probe passes, and fails
    once SIGTERM has stopped the server."""
    copied = [Path(c.split()[0]).name for c in instruction("COPY")]
    argv = json.loads(instruction("ENTRYPOINT")[-1]) + json.loads(instruction("CMD")[-1])
    argv += ["--host", "127.0.0.1", "--port", "0", "--data-dir", str(tmp_path / "data")]
    (healthcheck,) = instruction("HEALTHCHECK")
    probe = json.loads(healthcheck[healthcheck.index("CMD") + 3:])
    assert probe[:2] == ["python", "-c"] and "127.0.0.1:50051" in probe[2]

    server = image_python(tmp_path, f"from cdreamer.cli import main; main({argv[1:]!r})", copied,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        probe_code = probe[2].replace("127.0.0.1:50051", wait_listening(server))

        def healthy() -> bool:
            proc = image_python(tmp_path, probe_code, copied, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
            return proc.wait(timeout=60) == 0

        assert healthy()
        server.send_signal(signal.SIGTERM)
        assert server.wait(timeout=30) == 0, server.stderr.read()
        assert not healthy()
    finally:
        server.kill()
        server.wait()


def test_the_image_check_blocks_what_the_image_lacks(tmp_path):
    """The restriction above is real: torch and ray (installed here) are not importable."""
    for code, rc in [("import torch", 1), ("import ray", 1), ("import learner", 1),
                     ("import grpc, numpy, replay_server.cli", 0)]:
        proc = image_python(tmp_path, code, ["cdreamer", "replay_server"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        assert proc.wait(timeout=120) == rc, (code, proc.stderr.read())


def test_local_cluster_script_is_executable_bash():
    assert os.access(SCRIPT, os.X_OK)
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True, timeout=30)
    assert text("local-cluster.sh").startswith("#!/usr/bin/env bash\n")
    assert "set -euo pipefail" in text("local-cluster.sh")


STAND_IN = """#!/usr/bin/env bash
echo "LABEL$(basename "$0") $*" >> "$CALLS"
if [[ "$(basename "$0") $1" == "ray start" ]]; then  # as Ray does: record the head's address
  mkdir -p "$RAY_TMPDIR/ray" && printf 10.0.0.7:%s "$4" > "$RAY_TMPDIR/ray/ray_current_cluster"
fi
"""


@pytest.fixture
def cluster_script(tmp_path):
    """run(*args, env=...) runs a copy of the script in a repo whose .venv/bin has stand-ins for
    ray and cdreamer that log their arguments (`ray start` also records the address). PATH
    starts with stand-ins too (logged as "PATH ..."): no real `ray stop` can run here."""
    repo = tmp_path / "repo"
    (repo / "deploy").mkdir(parents=True)
    shutil.copy2(SCRIPT, repo / "deploy" / SCRIPT.name)
    for where, label in ((repo / ".venv" / "bin", ""), (tmp_path / "path", "PATH ")):
        where.mkdir(parents=True)
        for name in ("ray", "cdreamer"):
            (where / name).write_text(STAND_IN.replace("LABEL", label))
            (where / name).chmod(0o755)
    calls = tmp_path / "calls"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_", "CDREAMER_"))}
    env.update(CALLS=str(calls), RAY_TMPDIR=str(tmp_path / "tmp"),
               PATH=f"{tmp_path / 'path'}:{os.environ['PATH']}")

    def run(*args, env_extra=None):
        calls.unlink(missing_ok=True)
        done = subprocess.run(["bash", str(repo / "deploy" / SCRIPT.name), *args], check=False,
                              capture_output=True, text=True, timeout=30, cwd=tmp_path,
                              env={**env, **(env_extra or {})})
        done.calls = calls.read_text().splitlines() if calls.exists() else []
        return done

    run.repo = repo
    return run


def test_local_cluster_start_sweep_stop(cluster_script):
    started = cluster_script("start", "4")
    assert started.returncode == 0, started.stderr
    assert started.calls == ["ray start --head --port 6379 --disable-usage-stats --num-cpus 4"]
    assert "ray start --address 10.0.0.7:6379" in started.stdout

    swept = cluster_script("sweep", "--preset", "minigrid3-cpu", "--seeds", "0-1")
    assert swept.returncode == 0, swept.stderr
    assert swept.calls == [
        "cdreamer sweep --ray-address 10.0.0.7:6379 --preset minigrid3-cpu --seeds 0-1"]
    elsewhere = cluster_script("sweep", "--seeds", "0", env_extra={"RAY_ADDRESS": "10.9.9.9:6379"})
    assert elsewhere.calls == ["cdreamer sweep --ray-address 10.9.9.9:6379 --seeds 0"]

    assert cluster_script("stop").calls == ["ray stop"]
    every_cpu = cluster_script("start", env_extra={"CDREAMER_RAY_PORT": "7000"})
    assert every_cpu.calls == ["ray start --head --port 7000 --disable-usage-stats"]


def test_local_cluster_refuses_bad_use(cluster_script):
    no_head = cluster_script("sweep", "--seeds", "0")
    assert no_head.returncode == 1 and no_head.calls == [] and "start" in no_head.stderr
    for args in [(), ("bogus",), ("start", "four"), ("start", "4", "5"), ("stop", "now")]:
        done = cluster_script(*args)
        assert done.returncode == 2 and done.calls == [], args


def test_local_cluster_falls_back_to_path(cluster_script):
    shutil.rmtree(cluster_script.repo / ".venv")
    assert cluster_script("stop").calls == ["PATH ray stop"]
    assert cluster_script("start").calls == [
        "PATH ray start --head --port 6379 --disable-usage-stats"]
    assert cluster_script("sweep", "--seeds", "0").calls == [
        "PATH cdreamer sweep --ray-address 10.0.0.7:6379 --seeds 0"]
