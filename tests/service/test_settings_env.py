"""Service settings through pydantic-settings: every setting, floats included, comes from the environment."""

from __future__ import annotations

import pytest

from hydra_db.errors import HydraInputError
from hydra_db_service.settings import ServiceSettings, env_name

# a value for every setting other than its default, as the environment spells it
ENVIRONMENT = {"HYDRA_DB_URL": "sqlite:///from-env.db", "HYDRA_SERVICE_TOKEN": "token-from-env",
               "HYDRA_SERVICE_THREADS": "7", "HYDRA_SERVICE_BUSY_TIMEOUT_MS": "1234",
               "HYDRA_SERVICE_STATUS_WINDOW_MIN": "30", "HYDRA_SERVICE_NETWORK_MAX_MINIMA": "99",
               "HYDRA_SERVICE_PAGE_SIZE": "50", "HYDRA_SERVICE_STATUS_REFRESH_S": "0.25",
               "HYDRA_SERVICE_VIEW_CACHE_S": "2.5", "HYDRA_SERVICE_WORKER_STALE_S": "30.5",
               "HYDRA_SERVICE_TITLE": "my landscape"}


def test_every_setting_is_read_from_the_environment(monkeypatch):
    assert {env_name(name) for name in ServiceSettings.model_fields} == set(ENVIRONMENT)
    for key, value in ENVIRONMENT.items():
        monkeypatch.setenv(key, value)
    for settings in (ServiceSettings(), ServiceSettings.from_env()):
        for name in ServiceSettings.model_fields:
            assert str(getattr(settings, name)) == ENVIRONMENT[env_name(name)], name
        assert isinstance(settings.status_refresh_s, float) and settings.status_refresh_s == 0.25
    # an argument wins over the environment (the CLI's --db, --token, --threads)
    assert ServiceSettings(db_url="sqlite:///arg.db", threads=3).db_url == "sqlite:///arg.db"


@pytest.mark.parametrize("key, value, message", [
    ("HYDRA_SERVICE_VIEW_CACHE_S", "soon", "view_cache_s ($HYDRA_SERVICE_VIEW_CACHE_S)"),
    ("HYDRA_SERVICE_STATUS_REFRESH_S", "nan", "finite"),
    ("HYDRA_SERVICE_WORKER_STALE_S", "0", "greater than 0"),
    ("HYDRA_SERVICE_PAGE_SIZE", "5", "greater than or equal to 10"),
])
def test_bad_environment_values_are_named(monkeypatch, key, value, message):
    monkeypatch.setenv("HYDRA_DB_URL", "sqlite:///x.db")
    monkeypatch.setenv(key, value)
    with pytest.raises(HydraInputError, match=message.replace("$", r"\$").replace("(", r"\(").replace(")", r"\)")) as err:
        ServiceSettings()
    assert repr(value) in str(err.value)


def test_settings_are_frozen_and_replace_validates():
    s = ServiceSettings(db_url="sqlite:///x.db")
    with pytest.raises(Exception):
        s.threads = 3
    assert s.replace(threads=3).threads == 3
    with pytest.raises(HydraInputError, match="threads"):
        s.replace(threads=0)
