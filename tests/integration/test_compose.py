"""docker/compose.yaml cannot be run here; these checks keep it consistent with the CLI: every hydra-db
container gets HYDRA_DB_URL (which every --db command and the service read), and no command still passes the
old HYDRA_DB variable."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import yaml

from hydra_db.cli import build_parser

COMPOSE = Path(__file__).resolve().parents[2] / "docker" / "compose.yaml"


def _hydra_services():
    doc = yaml.safe_load(COMPOSE.read_text())
    return {name: svc for name, svc in doc["services"].items() if svc.get("image", "").startswith("hydra-db")}


def test_every_hydra_container_has_the_database_url():
    services = _hydra_services()
    assert set(services) == {"explorer", "worker", "api"}
    for name, svc in services.items():
        assert svc["environment"]["HYDRA_DB_URL"].startswith("postgresql+psycopg://"), name
        assert "HYDRA_DB" not in svc["environment"], name  # the old name, read by nothing now


def test_compose_commands_parse_and_use_the_environment(monkeypatch):
    text = COMPOSE.read_text()
    assert not re.search(r"\$\$?\{?HYDRA_DB\b(?!_URL)", text), "compose still reads the old HYDRA_DB variable"
    for name, svc in _hydra_services().items():
        monkeypatch.setenv("HYDRA_DB_URL", svc["environment"]["HYDRA_DB_URL"])
        parser = build_parser()  # the --db default is read when the parser is built
        script = " ".join(svc["command"]).replace("$$", "$")
        for part in script.split("&&"):
            words = shlex.split(part.strip().removeprefix("exec "))
            assert words[0] == "hydra-db", (name, part)
            assert "--db" not in words, (name, part)  # the URL comes from HYDRA_DB_URL
            # shell parameters with a default, ${NAME:-value}, as the shell expands them when NAME is unset
            args = [re.sub(r"^\$\{\w+:-([^}]*)\}$", r"\1", w) for w in words[1:]]
            ns = parser.parse_args(args)  # SystemExit on a flag or value the CLI refuses
            assert ns.db == svc["environment"]["HYDRA_DB_URL"], (name, part)
