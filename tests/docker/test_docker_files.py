"""The images and the compose file reference commands and paths that exist (Docker
itself cannot run here)."""

from __future__ import annotations

import json
import re
import shlex
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[2]
DOCKER = ROOT / "docker"
IMAGES = ("Dockerfile.api", "Dockerfile.worker", "Dockerfile.worker-cuda")


def instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with line continuations joined and comments dropped."""
    text = re.sub(r"\\\n", " ", path.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            op, _, rest = line.partition(" ")
            out.append((op.upper(), rest.strip()))
    return out


def dm4d_parser():  # type: ignore[no-untyped-def]
    from pipeline.cli import build_parser

    return build_parser()


def check_dm4d_command(argv: list[str]) -> None:
    """``dm4d <sub> [options]`` must parse with the real CLI."""
    assert argv[0] == "dm4d", argv
    args = dm4d_parser().parse_args(argv[1:])
    assert getattr(args, "func", None) is not None, argv


def pyproject_deps() -> dict[str, str]:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {}
    for dep in meta["dependencies"]:
        name = re.split(r"[<>=!~;\[ ]", dep, maxsplit=1)[0].lower()
        names[name] = dep
    return names


@pytest.mark.parametrize("image", IMAGES)
def test_dockerfile_copies_existing_paths_and_runs_real_commands(image: str) -> None:
    steps = instructions(DOCKER / image)
    assert steps[0][0] == "FROM"
    copies = [shlex.split(a) for op, a in steps if op == "COPY"]
    assert copies
    for args in copies:
        *sources, _dest = [a for a in args if not a.startswith("--")]
        for src in sources:
            assert (ROOT / src).exists(), f"{image}: COPY {src} does not exist"
    # the package's importable code is all there
    copied = {Path(s).name for args in copies for s in args[:-1]}
    assert {"api_schema", "service", "worker", "pipeline", "pyproject.toml"} <= copied
    cmd = [json_cmd for op, json_cmd in steps if op == "CMD"]
    assert len(cmd) == 1
    check_dm4d_command(json.loads(cmd[0]))
    runs = " ".join(a for op, a in steps if op == "RUN")
    if image == "Dockerfile.api":
        assert "--no-deps" in runs and "torch" not in runs.replace("'torch' not in", "")
    else:
        torch_at = runs.index("download.pytorch.org")
        package_at = re.search(r"pip install \"?\.", runs)
        assert package_at and torch_at < package_at.start(), "torch must be installed first"
        index = "cu126" if image.endswith("cuda") else "/whl/cpu"
        assert index in runs
    if image.endswith("cuda"):
        assert '".[gpu]"' in runs and steps[0][1].startswith("nvidia/cuda:")
    assert (DOCKER / f"{image}.dockerignore").exists()


def test_api_requirements_are_project_dependencies_without_torch() -> None:
    deps = pyproject_deps()
    lines = [
        line.split("#")[0].strip()
        for line in (DOCKER / "requirements-api.txt").read_text().splitlines()
    ]
    reqs = [line for line in lines if line]
    assert reqs
    for req in reqs:
        name = re.split(r"[<>=!~;\[ ]", req, maxsplit=1)[0].lower()
        assert name in deps, f"{req} is not a dependency in pyproject.toml"
        assert name not in {"torch", "numba", "usd-core", "libigl", "potpourri3d"}, req
    # everything the service imports at run time is in the list
    names = {re.split(r"[<>=!~;\[ ]", r, maxsplit=1)[0].lower() for r in reqs}
    assert {
        "fastapi",
        "uvicorn",
        "rq",
        "redis",
        "pydantic-settings",
        "python-multipart",
        "av",
    } <= names


def test_compose_wires_redis_api_worker_reaper_to_one_volume() -> None:
    yaml = pytest.importorskip("yaml")
    spec = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    services = spec["services"]
    assert {"redis", "api", "worker", "reaper"} <= set(services)
    redis_cmd = " ".join(services["redis"]["command"])
    assert "--appendonly yes" in redis_cmd and "--maxmemory-policy noeviction" in redis_cmd
    mounts = {}
    for name in ("api", "worker", "reaper", "worker-cuda"):
        svc = services[name]
        check_dm4d_command(svc["command"])
        dockerfile = svc["build"]["dockerfile"]
        assert (ROOT / dockerfile).exists(), dockerfile
        assert svc["build"]["context"] == ".."
        env = svc["environment"]
        assert env["REDIS_URL"].startswith("redis://redis:")
        vols = [v for v in svc["volumes"] if v.split(":")[1] == env["DM4D_DATA_DIR"]]
        assert len(vols) == 1, f"{name} must mount the artifact volume at DM4D_DATA_DIR"
        mounts[name] = vols[0].split(":")[0]
        assert svc["depends_on"]["redis"]["condition"] == "service_healthy"
    assert set(mounts.values()) == {"artifacts"} and "artifacts" in spec["volumes"]
    assert services["reaper"]["command"][-1] == "--reaper"
    assert "DM4D_API_KEYS" in services["api"]["environment"]
    assert services["worker-cuda"]["deploy"]["resources"]["reservations"]["devices"][0][
        "capabilities"
    ] == ["gpu"]
