"""One base class for the project's local errors (common/errors.py, docs/architecture.md)."""

from __future__ import annotations

import pytest

from cloud_pool.front import CommandError
from cloud_pool.ipc import IpcError
from common.config import ConfigError
from common.errors import DpccsError
from common.schema import ConfigError as SchemaConfigError
from edge_daemon.daemon import StartupError
from edge_daemon.uplink import UplinkError
from lab.harness import Interrupted, RunError


@pytest.mark.parametrize(
    ("cls", "also"),
    [
        (ConfigError, ValueError),
        (CommandError, ValueError),
        (IpcError, ValueError),
        (StartupError, Exception),
        (UplinkError, Exception),
        (RunError, RuntimeError),
        (Interrupted, RuntimeError),
    ],
)
def test_every_local_error_is_a_dpccs_error_and_keeps_its_old_base(
    cls: type[Exception], also: type[Exception]
) -> None:
    # Callers catch DpccsError where a program meets its user, and the old bases
    # where they did before; both must keep working.
    assert issubclass(cls, DpccsError) and issubclass(cls, also)
    with pytest.raises(DpccsError, match="what and why"):
        raise cls("what and why") if cls is not ConfigError else cls("f", "k", "what and why")


def test_config_error_is_the_schema_engines() -> None:
    assert ConfigError is SchemaConfigError
    err = ConfigError(
        "cloud.toml", "nodes[0].horizon", "got integer 0; allowed: integer in [1, 60]"
    )
    assert str(err) == "cloud.toml: nodes[0].horizon: got integer 0; allowed: integer in [1, 60]"
    assert str(ConfigError("cloud.toml", "", "not valid TOML")) == "cloud.toml: not valid TOML"
