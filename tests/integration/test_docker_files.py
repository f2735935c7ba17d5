"""The compose file and the build context (issue 11, item 8): what `docker compose` will do, read from the files
(no Docker daemon in the tests)."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]


def _compose() -> dict:
    return yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())


def test_long_running_services_exec_their_command_and_get_a_grace_period():
    """Without `exec`, sh is PID 1: it never passes SIGTERM on, and the service is SIGKILLed after 10 s."""
    services = _compose()["services"]
    for name in ("explorer", "worker"):
        command = " ".join(services[name]["command"])
        last = command.split("&&")[-1].strip()
        assert last.startswith("exec hydra-db "), f"{name}: {last!r}"
        assert services[name]["stop_signal"] == "SIGTERM"
        assert services[name]["stop_grace_period"] == "2m"
    assert " ".join(services["api"]["command"]).split("&&")[-1].strip().startswith("exec hydra-db serve")


def _with_defaults(value: str, env: dict) -> str:
    """Compose's ``${VAR:-default}`` interpolation."""
    return re.sub(r"\$\{(\w+):-([^}]*)\}", lambda m: env.get(m.group(1), m.group(2)), value)


def test_api_is_published_on_localhost_unless_overridden():
    (port,) = _compose()["services"]["api"]["ports"]
    assert _with_defaults(port, {}) == "127.0.0.1:8000:8000"
    assert _with_defaults(port, {"HYDRA_BIND": "0.0.0.0", "HYDRA_PORT": "9000"}) == "0.0.0.0:9000:8000"


def test_build_context_leaves_out_git_and_virtualenvs():
    ignored = {line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines()
               if line.strip() and not line.startswith("#")}
    assert {".git", ".venv"} <= ignored
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    for needed in ("pyproject.toml", "README.md", "hydra_db", "service"):  # what the image copies stays in
        assert needed in dockerfile and needed not in ignored
