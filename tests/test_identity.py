"""An audit's identity is its settings and its inputs' bytes, never their locations."""

from __future__ import annotations

from audit.config import Config
from audit.core.identity import audit_identity, content_sha256


def _identity(tmp_path, **changes):
    (tmp_path / "rules.toml").write_text("# no rules\n")
    config = Config().replace(model__path=str(tmp_path / "rules.toml"),
                              thresholds__rules_file=str(tmp_path / "rules.toml"), **changes)
    return audit_identity(config.to_dict(), {"data.eval": "f" * 64})


def test_place_only_settings_do_not_change_identity(tmp_path):
    base = _identity(tmp_path)
    for change in ({"run__cache": "elsewhere"}, {"report__archive": "/copied/archive"},
                   {"batch_size": 7}, {"run__runner": "beam"}, {"mlflow__enabled": True}):
        assert _identity(tmp_path, **change)["sha256"] == base["sha256"], change
    respelled = Config().replace(model__path=f"{tmp_path}/./rules.toml",
                                 thresholds__rules_file=f"{tmp_path}//rules.toml")
    assert audit_identity(respelled.to_dict(), {"data.eval": "f" * 64}) == base


def test_settings_and_bytes_change_identity(tmp_path):
    base = _identity(tmp_path)["sha256"]
    assert _identity(tmp_path, seed=1)["sha256"] != base
    assert _identity(tmp_path, robustness__severities=[1, 2])["sha256"] != base
    (tmp_path / "rules.toml").write_text("# one byte more\n")  # rewritten by _identity
    other = Config().replace(model__path=str(tmp_path / "rules.toml"))
    assert audit_identity(other.to_dict(), {"data.eval": "e" * 64})["sha256"] != base


def test_content_sha256_of_a_folder(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.txt").write_text("1")
    first = content_sha256(tmp_path / "a")
    (tmp_path / "a" / "x.txt").write_text("2")
    assert content_sha256(tmp_path / "a") != first
    assert content_sha256(tmp_path / "missing") is None


def test_a_config_is_validated_however_it_is_built():
    """Issue 44: one validator that every construction passes (by hand too)."""
    import pytest

    from audit.config import Config, from_dict, sim_settings
    from audit.core.errors import ConfigError

    with pytest.raises(ConfigError, match="seed must be an integer"):
        Config(seed="abc")
    with pytest.raises(ConfigError, match="speed_factor"):
        from_dict({"sim": {"speed_factor": "fast"}})
    with pytest.raises(ConfigError, match="results.json \\[sim\\]: sim.mode"):
        sim_settings({"mode": "bogus"}, "results.json [sim]")
    assert sim_settings({"mode": "full"})["speed_factor"] == Config().sim.speed_factor


def test_a_configs_lists_cannot_be_changed_after_it_is_built():
    """Issue 44: a frozen section's lists are tuples; its plain data (validated, hashed,
    written to results.json) still holds lists."""
    import pytest

    from audit.config import Config, from_dict

    config = from_dict({"fairness": {"groups": ["site", ["site", "camera"]]}})
    with pytest.raises(AttributeError):
        config.robustness.severities.append(9)
    assert config.fairness.groups == ("site", ("site", "camera"))
    assert config.to_dict()["fairness"]["groups"] == ["site", ["site", "camera"]]
    assert config.replace(seed=3).fairness.groups == config.fairness.groups
    assert Config().to_dict()["robustness"]["severities"] == [1, 2, 3, 4, 5]
