"""service.settings: the shipped config, environment overrides, unknown keys and type errors."""

from __future__ import annotations

import re
import tomllib

import pytest

from ingest.errors import ConfigError
from service.settings import DEFAULT_CONFIG, Settings, load_settings

# docs/method.md §9, row by row: (section, key) in config/default.toml -> the default.
# The covariance divisor (k - 1) is fixed by the method and has no key.
METHOD_DEFAULTS = {
    ("engine", "earth_radius_m"): 6_371_000.0,
    ("engine", "coeff"): 1000.0,
    ("engine", "coord_mode"): "degrees",
    ("snapshot", "minute_s"): 60,
    ("snapshot", "hold_s"): 0,
    ("snapshot", "interval_window_s"): 600,
    ("snapshot", "max_gap_s"): 600,
    ("snapshot", "dedup_window_s"): 10,
    ("snapshot", "min_distance_m"): 1.0,
}


def _write(tmp_path, text: str):
    path = tmp_path / "deci.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_shipped_config_holds_every_method_default():
    raw = tomllib.loads(DEFAULT_CONFIG.read_text(encoding="utf-8"))
    settings = load_settings(environ={})
    for (section, key), want in METHOD_DEFAULTS.items():
        assert raw[section][key] == want, (section, key)
        assert getattr(getattr(settings, section), key) == want, (section, key)
    assert settings.snapshot.default_length_m == 0.0  # ARCHITECTURE.md: 0 = off
    assert settings.config_path == str(DEFAULT_CONFIG.resolve())


def test_shipped_config_comments_every_key():
    # Every key of the [section] tables carries its own comment; the [[areas]] entries are
    # described together by the comment block above them.
    table = ""
    for number, line in enumerate(DEFAULT_CONFIG.read_text(encoding="utf-8").splitlines(), 1):
        stripped = line.strip()
        if stripped.startswith("["):
            table = stripped
            continue
        if not stripped or stripped.startswith("#") or table == "[[areas]]":
            continue
        assert "=" in stripped and "#" in stripped, f"line {number} has no comment: {line!r}"


def test_code_defaults_agree_with_the_shipped_file():
    # A settings object built without any file has the same engine and snapshot values.
    loaded = load_settings(environ={})
    assert Settings().engine == loaded.engine
    assert Settings().snapshot == loaded.snapshot


def test_shipped_config_names_the_thesis_area():
    messina = load_settings(environ={}).area("messina")
    assert messina.bbox == (15.45, 37.90, 15.80, 38.35)
    assert messina.timezone == "Europe/Rome"
    with pytest.raises(ConfigError, match="unknown area 'atlantis'.*messina"):
        load_settings(environ={}).area("atlantis")


@pytest.mark.parametrize(
    ("text", "key", "suggestion"),
    [
        ("[engine]\ncoef = 3\n", "engine.coef", "did you mean 'coeff'"),
        ("[enigne]\ncoeff = 3\n", "enigne", "did you mean 'engine'"),
        ("[snapshot]\nhold = 30\n", "snapshot.hold", "did you mean 'hold_s'"),
        ("[[areas]]\nname = 'x'\nbbox = [0, 0, 1, 1]\ntz = 'UTC'\n", "areas.0.tz", "remove or rename it"),
    ],
)
def test_unknown_keys_are_rejected_with_the_key_and_the_fix(tmp_path, text, key, suggestion):
    with pytest.raises(ConfigError) as info:
        load_settings(_write(tmp_path, text), environ={})
    message = info.value.message
    assert key in message
    assert suggestion in message
    assert "remove or rename it" in message


def test_ingest_decoder_takes_fast_or_pyais_and_names_the_closest(tmp_path):
    assert load_settings(environ={}).ingest.decoder == "fast"
    assert load_settings(_write(tmp_path, "[ingest]\ndecoder = 'pyais'\n"), environ={}).ingest.decoder == "pyais"
    with pytest.raises(ConfigError) as info:
        load_settings(_write(tmp_path, "[ingest]\ndecoder = 'pyas'\n"), environ={})
    assert "ingest.decoder" in info.value.message
    assert "did you mean 'pyais'" in info.value.message


def test_unknown_key_from_the_environment_is_rejected(tmp_path):
    with pytest.raises(ConfigError) as info:
        load_settings(environ={"DECI_ENGINE__COEF": "5"})
    assert "DECI_ENGINE__COEF: unknown key 'coef' in [engine]" in info.value.message
    assert "did you mean DECI_ENGINE__COEFF?" in info.value.message
    assert "default.toml" not in info.value.message  # the fix is in the environment, not the file
    with pytest.raises(ConfigError, match="DECI_NOPE__X: not a setting; use DECI_<SECTION>__<KEY> with a section among engine"):
        load_settings(environ={"DECI_NOPE__X": "1"})
    with pytest.raises(ConfigError, match=r"unknown key 'timee' in \[ingest.columns\]"):
        load_settings(environ={"DECI_INGEST__COLUMNS__TIMEE": "ts"})
    with pytest.raises(ConfigError, match="DECI_AREAS__NAME: areas cannot be set from the environment"):
        load_settings(environ={"DECI_AREAS__NAME": "x"})


def test_environment_lists_and_nested_tables():
    s = load_settings(environ={
        "DECI_API__CORS_ORIGINS": "https://a.example, https://b.example",
        "DECI_INGEST__COLUMNS__TIME": "ts",
        "DECI_STORE__DATABASE_URL": "sqlite:///var/a,b.sqlite",
        "DECI_INGEST__REJECTS_FILE": "var/rejects,1.jsonl",
    })
    assert s.api.cors_origins == ("https://a.example", "https://b.example")
    assert s.ingest.columns.time == "ts"
    # a comma inside a plain string setting is kept: only list settings split
    assert s.store.database_url == "sqlite:///var/a,b.sqlite"
    assert s.ingest.rejects_file == "var/rejects,1.jsonl"


def test_environment_overrides_each_type():
    env = {
        "DECI_ENGINE__COEFF": "500",
        "DECI_ENGINE__COORD_MODE": "local",
        "DECI_SNAPSHOT__HOLD_S": "30",
        "DECI_API__PORT": "9001",
        "DECI_STORE__WRITE_SHIPS": "false",
        "DECI_STORE__DATABASE_URL": "sqlite:///elsewhere.sqlite",
        "DECI_API__CORS_ORIGINS": '["https://a.example", "https://b.example"]',  # a TOML array
        "UNRELATED": "ignored",
        "DECI_CONFIGURE": "no double underscore: not an override",
    }
    s = load_settings(environ=env)
    assert s.engine.coeff == 500.0
    assert s.engine.coord_mode == "local"
    assert s.snapshot.hold_s == 30.0
    assert s.api.port == 9001
    assert s.store.write_ships is False
    assert s.store.database_url == "sqlite:///elsewhere.sqlite"
    assert s.api.cors_origins == ("https://a.example", "https://b.example")
    # Untouched keys keep the file's values.
    assert s.snapshot.max_gap_s == 600


def test_environment_overrides_a_given_file(tmp_path):
    path = _write(tmp_path, "[engine]\ncoeff = 10.0\n")
    assert load_settings(path, environ={}).engine.coeff == 10.0
    assert load_settings(path, environ={"DECI_ENGINE__COEFF": "20"}).engine.coeff == 20.0
    # DECI_CONFIG picks the file when no path is given.
    assert load_settings(environ={"DECI_CONFIG": str(path)}).engine.coeff == 10.0


@pytest.mark.parametrize(
    ("text", "key", "fix"),
    [
        ('[api]\nport = "eighty"\n', "api.port", "without quotes"),
        ('[store]\nwrite_ships = "maybe"\n', "store.write_ships", "without quotes"),
        ("[engine]\ncoeff = [1, 2]\n", "engine.coeff", "valid number"),
        ('[engine]\ncoord_mode = "metres"\n', "engine.coord_mode", "'degrees' or 'local'"),
        ("[snapshot]\nhold_s = -1\n", "snapshot.hold_s", "greater than or equal to 0"),
        ("[snapshot]\nminute_s = 30\n", "snapshot.minute_s", "greater than or equal to 60"),
        ("[[areas]]\nname = 'x'\nbbox = [1, 0, 0, 1]\n", "areas.0", "min < max"),
        ("[[areas]]\nname = 'x'\nbbox = [0, 0, 1, 1]\ntimezone = 'Mars/Olympus'\n", "areas.0.timezone",
         "IANA name"),
    ],
)
def test_type_and_value_errors_name_the_key(tmp_path, text, key, fix):
    with pytest.raises(ConfigError) as info:
        load_settings(_write(tmp_path, text), environ={})
    assert key in info.value.message
    assert fix in info.value.message
    assert str(tmp_path) in info.value.message  # and the file


def test_environment_type_error_names_the_key():
    with pytest.raises(ConfigError, match=re.escape("engine.coeff")):
        load_settings(environ={"DECI_ENGINE__COEFF": "lots"})


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(ConfigError, match="not found: pass --config PATH"):
        load_settings(tmp_path / "absent.toml", environ={})
    with pytest.raises(ConfigError, match="is not valid TOML"):
        load_settings(_write(tmp_path, "[engine\n"), environ={})


# ---------------------------------------------------------------- [context] and [alerts]

SECRET = "whsec_" + "MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw"  # 24 bytes of base64
AREA = "[[areas]]\nname = 'messina'\nbbox = [15.45, 37.90, 15.80, 38.35]\ntimezone = 'Europe/Rome'\n"


def test_shipped_context_and_alert_defaults():
    from service.risk.alerts import AlertRule
    from service.risk.context import ContextParams

    s = load_settings(environ={})
    assert (s.context.baseline_days, s.context.min_baseline_minutes) == (28, 60)
    assert (s.context.levels_elevated, s.context.levels_high) == (90.0, 99.0)
    assert [(r.name, r.area, r.level, r.for_minutes, r.clear_minutes, r.cooldown_minutes) for r in s.alerts.rules] == [
        ("high-any", "*", "high", 3, 10, 30)
    ]
    assert s.alerts.webhooks == () and s.alerts.max_attempts >= 1 and s.alerts.timeout_s > 0
    assert ContextParams.from_settings(s, "messina") == ContextParams()
    assert AlertRule.from_settings(s.alerts.rules[0]) == AlertRule("high-any", "*", level="high")
    # A settings object built without a file has the same [context].
    assert Settings().context == s.context


def test_area_context_overrides_and_the_environment(tmp_path):
    from service.risk.context import ContextParams

    text = AREA + "context = {min_baseline_minutes = 10, high_ln_deci = 12.5}\n"
    s = load_settings(_write(tmp_path, text), environ={"DECI_CONTEXT__BASELINE_DAYS": "7"})
    assert ContextParams.from_settings(s, "messina") == ContextParams(
        baseline_days=7, min_baseline_minutes=10, high_ln_deci=12.5
    )
    s = load_settings(_write(tmp_path, AREA), environ={"DECI_CONTEXT__MIN_BASELINE_MINUTES": "10"})
    assert s.context.min_baseline_minutes == 10
    with pytest.raises(ConfigError, match="did you mean DECI_CONTEXT__LEVELS_HIGH"):
        load_settings(environ={"DECI_CONTEXT__LEVELS_HIHG": "95"})
    with pytest.raises(ConfigError, match="did you mean 'high_ln_deci'"):
        load_settings(_write(tmp_path, AREA + "context = {high_ln = 3.0}\n"), environ={})
    with pytest.raises(ConfigError, match="levels_elevated must not exceed levels_high"):
        load_settings(_write(tmp_path, "[context]\nlevels_elevated = 99.5\n"), environ={})
    with pytest.raises(ConfigError, match="elevated_ln_deci must not exceed high_ln_deci"):
        load_settings(_write(tmp_path, AREA + "context = {elevated_ln_deci = 9.0, high_ln_deci = 3.0}\n"), environ={})


def test_alert_rules_and_webhooks_are_validated(tmp_path):
    rule = "[[alerts.rules]]\nname = 'r1'\narea = 'messina'\nabove_ln_deci = 8.0\nfor_minutes = 2\n"
    hook = f"[[alerts.webhooks]]\nurl = 'https://vts.example.org/hook'\nsecret = '{SECRET}'\nrules = ['r1']\n"
    s = load_settings(_write(tmp_path, AREA + rule + hook), environ={"DECI_ALERTS__MAX_ATTEMPTS": "3"})
    assert s.alerts.rules[0].above_ln_deci == 8.0 and s.alerts.rules[0].for_minutes == 2
    assert s.alerts.webhooks[0].rules == ("r1",) and s.alerts.max_attempts == 3
    from service.settings import settings_as_json

    assert SECRET not in settings_as_json(s)  # secrets stay out of logs
    bad = [
        (rule.replace("above_ln_deci = 8.0", "above_ln_deci = 8.0\nlevel = 'high'"), "exactly one of level"),
        (rule.replace("above_ln_deci = 8.0\n", ""), "exactly one of level"),
        (rule.replace("8.0", "8.0\nlevel = 'extreme'"), "'elevated' or 'high'"),
        (rule.replace("'messina'", "'mesina'"), "did you mean 'messina'"),
        (rule + rule, "repeated: r1"),
        (rule.replace("for_minutes", "for_minute"), "did you mean 'for_minutes'"),
        (rule + hook.replace("['r1']", "['r2']"), "unknown rule 'r2'"),
        (rule + hook.replace(SECRET, "s3cret"), "whsec_"),
        (rule + hook.replace("https://vts.example.org/hook", "vts.example.org"), "http:// or https://"),
    ]
    for text, fix in bad:
        with pytest.raises(ConfigError) as info:
            load_settings(_write(tmp_path, AREA + text), environ={})
        assert fix in info.value.message, (text, info.value.message)
