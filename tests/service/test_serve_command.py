"""`hydra-db serve`: registered in the CLI, localhost and read-only by default, token checks, a real server."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import httpx
import pytest

from hydra_db.cli import build_parser
from hydra_db.commands.serve import settings_from_args
from hydra_db.errors import HydraInputError
from svc_support import free_port


def parse(*argv):
    return build_parser().parse_args(["serve", *argv])


def test_defaults_bind_localhost_and_are_read_only(db_url, monkeypatch):
    monkeypatch.delenv("HYDRA_SERVICE_TOKEN", raising=False)
    args = parse("--db", db_url)
    assert args.host == "127.0.0.1" and args.port == 8000
    settings = settings_from_args(args)
    assert settings.token is None and not settings.writable


def test_token_from_flag_or_environment_and_validated(db_url, monkeypatch):
    assert settings_from_args(parse("--db", db_url, "--token", "long-enough-token")).writable
    monkeypatch.setenv("HYDRA_SERVICE_TOKEN", "from-the-environment")
    assert settings_from_args(parse("--db", db_url)).token == "from-the-environment"
    with pytest.raises(HydraInputError, match="token"):
        settings_from_args(parse("--db", db_url, "--token", "short"))
    with pytest.raises(HydraInputError, match="--port"):
        settings_from_args(parse("--db", db_url, "--port", "70000"))


def test_serve_runs_uvicorn_and_answers(db_url, runs):
    port = free_port()
    env = dict(os.environ, HYDRA_SERVICE_TOKEN="")
    proc = subprocess.Popen([sys.executable, "-m", "hydra_db", "serve", "--db", db_url, "--port", str(port), "--log-level", "warning"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True)
    try:
        deadline = time.time() + 60
        while True:
            try:
                r = httpx.get(f"http://127.0.0.1:{port}/health", timeout=2)
                break
            except httpx.TransportError:
                if time.time() > deadline or proc.poll() is not None:
                    raise AssertionError(f"server did not start: {proc.stdout.read() if proc.poll() is not None else ''}")
                time.sleep(0.2)
        assert r.json()["writable"] is False
        assert httpx.get(f"http://127.0.0.1:{port}/runs/{runs['paper2d']}/status").json()["run_id"] == runs["paper2d"]
        assert "hydra-db" in httpx.get(f"http://127.0.0.1:{port}/").text
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    assert "read-only" in out and f"http://127.0.0.1:{port}/" in out


def test_serve_refuses_a_missing_database(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hydra_db", "serve", "--db", f"sqlite:///{tmp_path / 'none.db'}"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "does not exist" in r.stderr  # a runtime failure: the database is not there
