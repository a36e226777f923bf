import pytest

from robotd.config import ConfigError, load_config
from robotd.daemon import check_exposure


def test_defaults_work_in_sim_without_a_file(tmp_path):
    cfg = load_config(env={})
    assert cfg.profile == "sim" and cfg.is_sim
    assert (cfg.api.host, cfg.api.port) == ("127.0.0.1", 8080)
    assert cfg.robot.wheel_radius == 0.033 and cfg.robot.wheel_separation == 0.160
    check_exposure(cfg)  # loopback without a token is fine


def test_file_env_and_overrides_precedence(tmp_path):
    f = tmp_path / "robotd.toml"
    f.write_text('[api]\nport = 9000\nhost = "127.0.0.2"\n[sim]\nspeed = 2.0\n')
    cfg = load_config(f, env={"ROBOTD_API__PORT": "9100", "ROBOTD_TOKEN": "s3cret"})
    assert cfg.api.port == 9100  # env beats the file
    assert cfg.api.host == "127.0.0.2"
    assert cfg.sim.speed == 2.0
    assert cfg.api.token == "s3cret"
    cfg = load_config(f, env={"ROBOTD_API__PORT": "9100"}, overrides={"api": {"port": 9200}})
    assert cfg.api.port == 9200


def test_bad_value_names_the_key(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[robot]\nmax_linear = -1\n")
    with pytest.raises(ConfigError) as e:
        load_config(f, env={})
    assert "robot.max_linear" in str(e.value) and str(f) in str(e.value)


def test_unknown_key_is_an_error(tmp_path):
    with pytest.raises(ConfigError, match="api.prot: unknown key"):
        load_config(env={"ROBOTD_API__PROT": "1"})


def test_unreadable_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml", env={})
    f = tmp_path / "x.toml"
    f.write_text("[api\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(f, env={})


def test_unknown_profile():
    with pytest.raises(ConfigError, match="unknown profile 'turtle'"):
        load_config(profile="turtle", env={})


def test_burger_profile_binds_all_and_refuses_without_token():
    cfg = load_config(profile="burger", env={})
    assert cfg.api.host == "0.0.0.0" and not cfg.is_sim
    with pytest.raises(ConfigError, match="without an API token"):
        check_exposure(cfg)
    check_exposure(load_config(profile="burger", env={"ROBOTD_TOKEN": "t"}))
    check_exposure(load_config(profile="burger", env={}, overrides={"api": {"insecure": True}}))
