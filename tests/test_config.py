"""Edge and cloud configuration files: defaults, every rejection path, key files, docs.

Configurations are written from Python dicts by a small TOML emitter, so each
rejection case is one dotted-key edit of a valid configuration.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path
from typing import Any

import pytest

from common import defaults
from common.compensator import ActuatorLimits, CompensatorPolicy
from common.config import (
    MIN_KEY_BYTES,
    ConfigError,
    NodeConfig,
    load_cloud_config,
    load_edge_config,
    load_key,
    reference_markdown,
)
from common.protocol import MAX_HORIZON
from lab.harness import write_key

REPO = Path(__file__).resolve().parents[1]
DELETE = object()

# --- a minimal TOML writer ---------------------------------------------------------------


def _scalar(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, list):
        return "[" + ", ".join(_scalar(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_scalar(v)}" for k, v in value.items()) + "}"
    raise TypeError(value)


def _is_table_array(value: object) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def dump(table: dict[str, Any], prefix: str = "") -> str:
    lines = [
        f"{k} = {_scalar(v)}"
        for k, v in table.items()
        if not isinstance(v, dict) and not _is_table_array(v)
    ]
    for k, v in table.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            lines += ["", f"[{name}]", dump(v, name + ".")]
        elif _is_table_array(v):
            for item in v:
                lines += ["", f"[[{name}]]", dump(item, name + ".")]
    return "\n".join(lines)


def edit(table: dict[str, Any], dotted: str, value: object) -> None:
    """Set (or with DELETE remove) ``a.b[2].c`` in a nested dict."""
    parts: list[str | int] = []
    for piece in dotted.split("."):
        name, _, index = piece.partition("[")
        parts.append(name)
        if index:
            parts.append(int(index.rstrip("]")))
    node: Any = table
    for part in parts[:-1]:
        node = node[part]
    if value is DELETE:
        del node[parts[-1]]
    else:
        node[parts[-1]] = value


# --- fixtures ------------------------------------------------------------------------------


def edge_table() -> dict[str, Any]:
    return {
        "node_id": 7,
        "key_id": 70,
        "key_file": "keys/edge.key",
        "cloud": {"host": "192.0.2.10", "port": 47000},
        "serial": {"port": "/dev/ttyUSB0"},
        "actuator": {"min_rad": -0.8, "max_rad": 0.8},
    }


def cloud_table() -> dict[str, Any]:
    node = {"key_file": "keys/a.key", "u_min_rad": -0.8, "u_max_rad": 0.8}
    return {
        "listen": {"port": 47000},
        "nodes": [
            {"id": 1, "key_id": 10, **node},
            {"id": 2, "key_id": 20, **node, "key_file": "keys/b.key"},
        ],
    }


@pytest.fixture
def cfg_dir(tmp_path: Path) -> Path:
    for name in ("edge", "a", "b"):
        write_key(tmp_path / "keys" / f"{name}.key")
    return tmp_path


def write(cfg_dir: Path, table: dict[str, Any], name: str = "test.toml") -> Path:
    path = cfg_dir / name
    path.write_text(dump(table) + "\n")
    return path


# --- valid files -----------------------------------------------------------------------------


def test_minimal_edge_config_takes_the_defaults(cfg_dir: Path) -> None:
    cfg = load_edge_config(write(cfg_dir, edge_table()))
    assert (cfg.node_id, cfg.key_id) == (7, 70)
    assert cfg.key_file.path == cfg_dir / "keys" / "edge.key"  # relative to the config file
    assert cfg.key_file.secret == bytes.fromhex((cfg_dir / "keys" / "edge.key").read_text())
    assert cfg.sample_period_s == defaults.SAMPLE_PERIOD_S
    assert cfg.sample_period_ns == 20_000_000
    assert (cfg.local.host, cfg.local.port) == ("0.0.0.0", 0)
    serial = cfg.serial
    assert (serial.baudrate, serial.bytesize, serial.parity, serial.stopbits) == (115200, 8, "N", 1)
    assert (serial.rtscts, serial.xonxoff, serial.exclusive) == (False, False, True)
    assert cfg.compensator.policy is CompensatorPolicy.ALIGNED
    assert cfg.silence_limit_ns is None
    assert (cfg.fallback.kp, cfg.fallback.ki, cfg.fallback.kd) == (9.0, 3.0, 7.5)
    assert cfg.session.hello_interval_s == defaults.HELLO_INTERVAL_S
    assert cfg.session.counter_file is None
    assert cfg.actuator.limits() == ActuatorLimits(-0.8, 0.8, 0.0, math.inf)
    params = cfg.fallback.params(cfg.actuator.limits())
    assert (params.kp, params.u_min, params.u_max) == (9.0, -0.8, 0.8)


def test_minimal_cloud_config_takes_the_defaults(cfg_dir: Path) -> None:
    cfg = load_cloud_config(write(cfg_dir, cloud_table()))
    assert cfg.listen.host == "0.0.0.0"
    assert cfg.pool.workers == 0
    assert cfg.bind.lifetime_s == defaults.BIND_LIFETIME_S
    assert cfg.bind.max_binds == defaults.BIND_TABLE_MAX
    assert cfg.telemetry.recording is None and cfg.telemetry.connect_url is None
    first = cfg.nodes[0]
    assert (first.horizon, first.columns, first.lam) == (
        defaults.HORIZON_N,
        defaults.WINDOW_J,
        defaults.LAMBDA,
    )
    assert first.reference_m == defaults.REFERENCE_M
    assert first.delay_aware is defaults.DDPC_DELAY_AWARE
    assert (first.column_gate, first.prefilter_hz) == (
        defaults.DDPC_COLUMN_GATE,
        defaults.DDPC_PREFILTER_HZ,
    )
    assert first.pid_params().u_max == 0.8
    assert [n.id for n in cfg.nodes] == [1, 2]


def test_values_are_read_not_just_defaulted(cfg_dir: Path) -> None:
    table = edge_table()
    table["compensator"] = {"policy": "paper", "silence_limit_s": 0.5}
    table["serial"].update(stopbits=2, parity="E", baudrate=9600, exclusive=False)
    table["session"] = {"counter_file": "/var/lib/x/counter"}
    table["actuator"]["max_rate_rad_s"] = math.inf
    cfg = load_edge_config(write(cfg_dir, table))
    assert cfg.compensator.policy is CompensatorPolicy.PAPER
    assert cfg.silence_limit_ns == 500_000_000
    serial = cfg.serial
    assert (serial.stopbits, serial.parity, serial.baudrate, serial.exclusive) == (
        2,
        "E",
        9600,
        False,
    )
    assert cfg.session.counter_file == Path("/var/lib/x/counter")
    table = cloud_table()
    table["nodes"][0].update({"lambda": 2.5, "horizon": MAX_HORIZON, "columns": 3 * MAX_HORIZON})
    table["telemetry"] = {"connect_url": "rerun+http://127.0.0.1:9876/proxy", "recording": "r.rrd"}
    cloud = load_cloud_config(write(cfg_dir, table))
    assert (cloud.nodes[0].lam, cloud.nodes[0].horizon) == (2.5, MAX_HORIZON)
    assert cloud.telemetry.connect_url == "rerun+http://127.0.0.1:9876/proxy"
    assert cloud.telemetry.recording == cfg_dir / "r.rrd"


def test_examples_load(tmp_path: Path) -> None:
    for name in ("edge.toml", "cloud.toml"):
        shutil.copy(REPO / "examples" / name, tmp_path / name)
    secret = write_key(tmp_path / "keys" / "node-1.key")
    write_key(tmp_path / "keys" / "node-2.key")
    edge = load_edge_config(tmp_path / "edge.toml")
    cloud = load_cloud_config(tmp_path / "cloud.toml")
    assert edge.key_file.secret == secret
    node = next(n for n in cloud.nodes if n.id == edge.node_id)
    assert node.key_id == edge.key_id
    assert node.key_file.secret == secret  # the example pairs edge and cloud correctly
    assert node.sample_period_s == edge.sample_period_s
    assert edge.cloud.port == cloud.listen.port


def test_secrets_stay_out_of_repr(cfg_dir: Path) -> None:
    cfg = load_edge_config(write(cfg_dir, edge_table()))
    assert cfg.key_file.secret.hex() not in repr(cfg)


# --- rejections: every one names file, dotted key and what is allowed ------------------------

EDGE_REJECTIONS: list[tuple[str, object, str, str]] = [
    ("node_id", -1, "node_id", "integer in [0, 4294967295]"),
    ("node_id", 2**32, "node_id", "integer in [0, 4294967295]"),
    ("node_id", "7", "node_id", "got string '7'"),
    ("node_id", True, "node_id", "got boolean True"),
    ("node_id", 7.0, "node_id", "got number 7.0"),
    ("node_id", DELETE, "node_id", "required key missing"),
    ("bogus", 1, "bogus", "unknown key; allowed keys: actuator, cloud,"),
    ("sample_period_s", 0.0, "sample_period_s", "number in [0.001, 10]"),
    ("sample_period_s", math.nan, "sample_period_s", "number in [0.001, 10]"),
    ("sample_period_s", math.inf, "sample_period_s", "number in [0.001, 10]"),
    ("key_file", "", "key_file", "path of a key file"),
    ("key_file", "keys/missing.key", "key_file", "cannot open key file"),
    ("cloud", DELETE, "cloud", "required key missing; allowed: table"),
    ("cloud", "192.0.2.10", "cloud", "allowed: table"),
    ("cloud.port", 0, "cloud.port", "integer in [1, 65535]"),
    ("cloud.port", DELETE, "cloud.port", "required key missing"),
    ("cloud.host", "no spaces allowed", "cloud.host", "IP address or DNS host name"),
    ("cloud.hostname", "x", "cloud.hostname", "allowed keys: host, port"),
    ("local", {"host": "localhost"}, "local.host", "IPv4 or IPv6 address"),
    ("local", {"port": 65536}, "local.port", "integer in [0, 65535]"),
    ("serial.port", "", "serial.port", "non-empty string"),
    ("serial.baudrate", 1234, "serial.baudrate", "one of 9600, 19200"),
    ("serial.baudrate", 115200.0, "serial.baudrate", "one of 9600"),
    ("serial.bytesize", 9, "serial.bytesize", "one of 5, 6, 7, 8"),
    ("serial.parity", "M", "serial.parity", 'one of "N", "E", "O"'),
    ("serial.stopbits", 1.5, "serial.stopbits", "one of 1, 2"),
    ("serial.stopbits", 1.0, "serial.stopbits", "one of 1, 2"),
    ("serial.stopbits", True, "serial.stopbits", "one of 1, 2"),
    ("serial.rtscts", "no", "serial.rtscts", "allowed: boolean"),
    ("serial.timeout_s", 0.03, "serial.timeout_s", "below sample_period_s = 0.02"),
    ("serial.timeout_s", 0.0, "serial.timeout_s", "number in (0, 1]"),
    ("actuator.min_rad", -4.0, "actuator.min_rad", "number in [-π, π]"),
    ("actuator.max_rad", -0.9, "actuator.max_rad", "greater than min_rad = -0.8"),
    ("actuator.safe_rad", 0.9, "actuator.safe_rad", "[min_rad, max_rad] = [-0.8, 0.8]"),
    ("actuator.max_rate_rad_s", 0.0, "actuator.max_rate_rad_s", "number in (0, inf]"),
    ("actuator.max_rate_rad_s", -math.inf, "actuator.max_rate_rad_s", "number in (0, inf]"),
    ("actuator", {"min_rad": 0.0, "max_rad": 0.8}, "guard.enabled", "min_rad < 0 < max_rad"),
    ("guard", {"gear_rate_rad_s": 0.0}, "guard.gear_rate_rad_s", "number in (0, 1000]"),
    ("guard", {"deceleration_angle_rad": 2.0}, "guard.deceleration_angle_rad", "(0, 1.5708]"),
    ("guard", {"turn_time_s": 0.16}, "guard.turn_time_s", "unknown key"),
    ("compensator", {"policy": "smith"}, "compensator.policy", '"aligned", "paper", "off"'),
    ("compensator", {"policy": 1}, "compensator.policy", '"aligned", "paper", "off"'),
    (
        "compensator",
        {"silence_limit_s": 0.01},
        "compensator.silence_limit_s",
        "at least sample_period_s = 0.02",
    ),
    ("compensator", {"silence_limit_s": 61.0}, "compensator.silence_limit_s", "(0, 60]"),
    ("fallback", {"kp": -1.0}, "fallback.kp", "number in [0, 1000000]"),
    ("fallback", {"kp": 0.0}, "fallback.kd", "kd = 0 or kp > 0"),
    ("fallback", {"derivative_filter_n": 0.0}, "fallback.derivative_filter_n", "(0, 1000]"),
    ("fallback", {"reference_m": math.inf}, "fallback.reference_m", "finite number"),
    ("session", {"hello_interval_s": 300.0}, "session.hello_interval_s", "[1, 120]"),
    (
        "session",
        {"hello_retry_s": 2.0, "hello_retry_max_s": 1.0},
        "session.hello_retry_max_s",
        "at least hello_retry_s = 2",
    ),
    ("session", {"counter_file": 3}, "session.counter_file", 'path ("" for none)'),
]


@pytest.mark.parametrize(("dotted", "value", "key", "allowed"), EDGE_REJECTIONS)
def test_edge_rejection_names_file_key_and_allowed(
    cfg_dir: Path, dotted: str, value: object, key: str, allowed: str
) -> None:
    table = edge_table()
    edit(table, dotted, value)
    path = write(cfg_dir, table, "edge.toml")
    with pytest.raises(ConfigError) as caught:
        load_edge_config(path)
    err = caught.value
    assert (err.file, err.key) == (str(path), key)
    assert str(err).startswith(f"{path}: {key}: ")
    assert allowed in err.problem


def test_the_guard_gets_its_keys_and_can_be_disabled(cfg_dir: Path) -> None:
    table = edge_table()
    table["guard"] = {"gear_rate_rad_s": 3.0, "reaction_time_s": 0.085}
    params = load_edge_config(write(cfg_dir, table, "edge.toml")).guard.params()
    assert params is not None
    assert (params.gear_rate_rad_s, params.reaction_time_s) == (3.0, 0.085)
    # Without the guard the actuator may be one-sided (nothing has to brake both ways).
    table["guard"] = {"enabled": False}
    table["actuator"] = {"min_rad": 0.0, "max_rad": 0.8}
    assert load_edge_config(write(cfg_dir, table, "edge.toml")).guard.params() is None


CLOUD_REJECTIONS: list[tuple[str, object, str, str]] = [
    ("nodes[1].horizon", MAX_HORIZON + 1, "nodes[1].horizon", f"allowed 1..{MAX_HORIZON}"),
    ("nodes[1].horizon", 0, "nodes[1].horizon", "does not fit one datagram"),
    ("nodes[1].horizon", "10", "nodes[1].horizon", f"integer in [1, {MAX_HORIZON}]"),
    (
        "nodes[0].columns",
        3 * defaults.HORIZON_N - 1,
        "nodes[0].columns",
        f"at least 3·horizon = {3 * defaults.HORIZON_N}",
    ),
    ("nodes[0].columns", 0, "nodes[0].columns", "integer in [1, 100000]"),
    ("nodes[1].id", 1, "nodes[1].id", "as nodes[0].id; allowed: unique values"),
    ("nodes[1].key_id", 10, "nodes[1].key_id", "as nodes[0].key_id; allowed: unique values"),
    ("nodes[0].id", DELETE, "nodes[0].id", "required key missing"),
    ("nodes[0].lambda", -0.1, "nodes[0].lambda", "number in [0, 1000000]"),
    ("nodes[0].lam", 0.1, "nodes[0].lam", "unknown key"),  # the TOML key is "lambda"
    ("nodes[0].delay_aware", "yes", "nodes[0].delay_aware", "allowed: boolean"),
    ("nodes[0].increment_penalty", -1, "nodes[0].increment_penalty", "[0, 1000000]"),
    ("nodes[0].u_min_rad", DELETE, "nodes[0].u_min_rad", "required key missing"),
    ("nodes[0].u_max_rad", -0.8, "nodes[0].u_max_rad", "greater than u_min_rad = -0.8"),
    ("nodes[0].dither_rad", 0.8, "nodes[0].dither_rad", "(u_max_rad − u_min_rad) / 2 = 0.8"),
    ("nodes[0].pid_kp", 0.0, "nodes[0].pid_kd", "pid_kd = 0 or pid_kp > 0"),
    ("nodes[0].sample_period_s", 20, "nodes[0].sample_period_s", "[0.001, 10]"),
    ("nodes[0].blend_samples", -1, "nodes[0].blend_samples", "integer in [0, 10000]"),
    ("nodes[0].recheck_every", 0, "nodes[0].recheck_every", "integer in [1, 100000]"),
    ("nodes[0].max_gap", 1.5, "nodes[0].max_gap", "integer in [0, 1000]"),
    ("nodes[0].min_innovation", 2.0, "nodes[0].min_innovation", "number in [0, 1]"),
    ("nodes[0].ridge", 0.0, "nodes[0].ridge", "number in (0, 1]"),
    ("nodes[0].key_file", "keys/none.key", "nodes[0].key_file", "cannot open key file"),
    ("nodes", [], "nodes", "array of at least 1 tables"),
    ("nodes", {"id": 1}, "nodes", "array of at least 1 tables"),
    ("nodes", [1, 2], "nodes[0]", "allowed: table"),
    ("nodes", DELETE, "nodes", "required key missing"),
    ("listen.port", DELETE, "listen.port", "required key missing"),
    ("listen.host", "localhost", "listen.host", "IPv4 or IPv6 address"),
    ("pool", {"workers": -1}, "pool.workers", "integer in [0, 1024]"),
    ("pool", {"control_socket": ""}, "pool.control_socket", "allowed: path"),
    ("bind", {"max_binds": 1}, "nodes", "at most bind.max_binds = 1"),
    ("bind", {"lifetime_s": 0.5}, "bind.lifetime_s", "[1, 3600]"),
    ("bind", {"unauth_rate_per_s": 0}, "bind.unauth_rate_per_s", "(0, 1000000]"),
    ("telemetry", {"connect_url": "nope"}, "telemetry.connect_url", "URL with a scheme"),
    ("telemetry", {"serve": 1}, "telemetry.serve", "allowed: boolean"),
    ("telemetry", {"rrd": "x.rrd"}, "telemetry.rrd", "allowed keys: connect_url, recording"),
]


@pytest.mark.parametrize(("dotted", "value", "key", "allowed"), CLOUD_REJECTIONS)
def test_cloud_rejection_names_file_key_and_allowed(
    cfg_dir: Path, dotted: str, value: object, key: str, allowed: str
) -> None:
    table = cloud_table()
    edit(table, dotted, value)
    path = write(cfg_dir, table, "cloud.toml")
    with pytest.raises(ConfigError) as caught:
        load_cloud_config(path)
    err = caught.value
    assert (err.file, err.key) == (str(path), key)
    assert str(err).startswith(f"{path}: {key}: ")
    assert allowed in err.problem


def test_invalid_toml_names_the_file(cfg_dir: Path) -> None:
    path = cfg_dir / "broken.toml"
    path.write_text("node_id = = 3\n")
    with pytest.raises(ConfigError, match="not valid TOML") as caught:
        load_edge_config(path)
    assert caught.value.file == str(path)


def test_missing_file_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read") as caught:
        load_cloud_config(tmp_path / "absent.toml")
    assert caught.value.file == str(tmp_path / "absent.toml")


def test_config_error_is_a_value_error() -> None:
    assert issubclass(ConfigError, ValueError)


# --- run-time changes: NodeConfig.with_changes ---------------------------------------------


def test_with_changes_returns_a_new_checked_config(cfg_dir: Path) -> None:
    node = load_cloud_config(write(cfg_dir, cloud_table(), "cloud.toml")).nodes[0]
    changed = node.with_changes({"lambda": 0.05, "horizon": 25, "delay_aware": True}, origin="x")
    assert (changed.lam, changed.horizon, changed.delay_aware) == (0.05, 25, True)
    assert isinstance(changed.lam, float) and node.lam == defaults.LAMBDA  # node unchanged
    assert changed.settings()["lambda"] == 0.05 and "key_file" not in changed.settings()
    assert set(changed.settings()) == set(NodeConfig.settable_keys())
    # An integer where a number is allowed, as in the file.
    assert node.with_changes({"reference_m": 1}, origin="x").reference_m == 1.0


@pytest.mark.parametrize(
    ("changes", "key", "problem"),
    [
        ({"lambda": -1.0}, "lambda", "got number -1.0; allowed: number in [0, 1000000]"),
        ({"lambda": "big"}, "lambda", "got string 'big'; allowed: number in [0, 1000000]"),
        ({"delay_aware": 1}, "delay_aware", "got integer 1; allowed: boolean"),
        ({"horizon": 140}, "columns", "got 400; allowed: at least 3·horizon = 420"),
        ({"key_id": 5}, "key_id", "cannot change at run time; allowed keys: blend_samples"),
        ({"sample_period_s": 0.01}, "sample_period_s", "cannot change at run time"),
        ({"lam": 0.1}, "lam", "unknown key; allowed keys: blend_samples"),
        ({}, "", "no key=value given"),
    ],
)
def test_with_changes_refuses_as_the_file_does(
    cfg_dir: Path, changes: dict[str, object], key: str, problem: str
) -> None:
    node = load_cloud_config(write(cfg_dir, cloud_table(), "cloud.toml")).nodes[0]
    with pytest.raises(ConfigError) as caught:
        node.with_changes(changes, origin="set-params")
    assert (caught.value.file, caught.value.key) == ("set-params", key)
    assert caught.value.problem.startswith(problem)


def test_with_changes_and_the_file_give_the_same_message(cfg_dir: Path) -> None:
    table = cloud_table()
    node = load_cloud_config(write(cfg_dir, table, "cloud.toml")).nodes[0]
    edit(table, "nodes[0].ridge", 0.0)
    with pytest.raises(ConfigError) as from_file:
        load_cloud_config(write(cfg_dir, table, "bad.toml"))
    with pytest.raises(ConfigError) as from_change:
        node.with_changes({"ridge": 0.0}, origin="set-params")
    assert from_file.value.key == "nodes[0].ridge" and from_change.value.key == "ridge"
    assert from_file.value.problem == from_change.value.problem


# --- key files ---------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", [0o600, 0o400])
def test_key_file_private_to_its_owner_is_read(tmp_path: Path, mode: int) -> None:
    secret = write_key(tmp_path / "k.key", mode=mode)
    assert load_key(tmp_path / "k.key") == secret


def test_key_hex_may_span_lines(tmp_path: Path) -> None:
    path = tmp_path / "k.key"
    secret = bytes(range(32))
    path.write_text(secret[:16].hex() + "\n  " + secret[16:].hex().upper() + "\n")
    path.chmod(0o600)
    assert load_key(path) == secret


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o660, 0o644, 0o601, 0o610])
def test_key_file_readable_by_group_or_others_is_refused(tmp_path: Path, mode: int) -> None:
    path = tmp_path / "k.key"
    write_key(path, mode=mode)
    with pytest.raises(ConfigError, match=r"group or others.*chmod 600") as caught:
        load_key(path)
    assert caught.value.file == str(path)
    assert f"{mode:04o}" in caught.value.problem


def test_key_file_permission_refusal_names_config_file_and_key(cfg_dir: Path) -> None:
    (cfg_dir / "keys" / "b.key").chmod(0o644)
    path = write(cfg_dir, cloud_table(), "cloud.toml")
    with pytest.raises(ConfigError) as caught:
        load_cloud_config(path)
    err = caught.value
    assert (err.file, err.key) == (str(path), "nodes[1].key_file")
    assert str(cfg_dir / "keys" / "b.key") in err.problem
    assert "chmod 600" in err.problem


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        ("00" * (MIN_KEY_BYTES - 1), f"allowed {MIN_KEY_BYTES}..64 bytes"),
        ("00" * 65, "allowed 16..64 bytes"),
        ("", "key is 0 bytes"),
        ("zz" * 32, "hexadecimal"),
        ("0" * 33, "hexadecimal"),  # odd digit count
        ("é" * 32, "hexadecimal"),
        ("ab" * 3000, "larger than 4096 bytes"),
    ],
)
def test_bad_key_content_is_refused(tmp_path: Path, content: str, problem: str) -> None:
    path = tmp_path / "k.key"
    path.write_text(content)
    path.chmod(0o600)
    with pytest.raises(ConfigError, match=problem):
        load_key(path)


def test_key_file_must_be_a_regular_file(tmp_path: Path) -> None:
    directory = tmp_path / "dir.key"
    directory.mkdir(mode=0o700)
    with pytest.raises(ConfigError, match="not a regular file"):
        load_key(directory)


def test_missing_key_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot open key file"):
        load_key(tmp_path / "none.key")


def test_symlinked_key_is_judged_by_its_target(tmp_path: Path) -> None:
    secret = write_key(tmp_path / "real.key")
    os.symlink(tmp_path / "real.key", tmp_path / "link.key")
    assert load_key(tmp_path / "link.key") == secret
    (tmp_path / "real.key").chmod(0o644)
    with pytest.raises(ConfigError, match="group or others"):
        load_key(tmp_path / "link.key")


# --- documentation -------------------------------------------------------------------------------


def test_docs_carry_the_generated_key_reference() -> None:
    """docs/configuration.md holds exactly what the specs say (regenerate on change)."""
    doc = (REPO / "docs" / "configuration.md").read_text()
    begin, end = "<!-- BEGIN KEY REFERENCE -->\n", "<!-- END KEY REFERENCE -->"
    assert begin in doc and end in doc
    generated = doc.split(begin, 1)[1].split(end, 1)[0].strip("\n") + "\n"
    assert generated == reference_markdown(), (
        "docs/configuration.md is stale: paste the output of "
        "`python -c 'from common.config import reference_markdown as r; print(r())'`"
    )


def test_reference_lists_every_key_of_the_examples() -> None:
    import tomllib

    reference = reference_markdown()
    for name in ("edge.toml", "cloud.toml"):
        data = tomllib.loads((REPO / "examples" / name).read_text())
        stack: list[dict[str, Any]] = [data]
        while stack:
            table = stack.pop()
            for key, value in table.items():
                if isinstance(value, dict):
                    stack.append(value)
                elif _is_table_array(value):
                    stack.extend(value)
                else:
                    assert f"| `{key}` |" in reference, f"{name}: {key} undocumented"


def test_serial_table_opens_the_drive_config(cfg_dir: Path) -> None:
    """Every accepted [serial] table is one edge_daemon.drive.SerialConfig takes."""
    from dataclasses import fields

    from edge_daemon.drive import SerialConfig as DriveSerialConfig

    table = edge_table()
    table["serial"].update(parity="O", stopbits=2, bytesize=7, baudrate=921600, rtscts=True)
    serial = load_edge_config(write(cfg_dir, table)).serial
    shared = {f.name: getattr(serial, f.name) for f in fields(DriveSerialConfig)}
    assert DriveSerialConfig(**shared).parity == "O"


def test_prefilter_must_stay_below_the_nyquist_frequency(cfg_dir: Path) -> None:
    table = cloud_table()
    table["nodes"][0]["prefilter_hz"] = 25.0  # Nyquist at Ts = 20 ms
    with pytest.raises(ConfigError, match=r"prefilter_hz.*Nyquist.*25 Hz"):
        load_cloud_config(write(cfg_dir, table))
    table["nodes"][0]["prefilter_hz"] = 0.0  # off
    assert load_cloud_config(write(cfg_dir, table)).nodes[0].prefilter_hz == 0.0
