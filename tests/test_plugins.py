"""The plugin contract: built-ins, entry points, duplicates, unknown names."""

from __future__ import annotations

import asyncio
import sys
import textwrap
import types

import pytest

from edge.config import validate_config
from edge.errors import DuplicateNameError, UnknownNameError
from edge.hookspecs import hookimpl
from edge.plugins import build_registry

SONAR = textwrap.dedent('''
    """A third-party driver package, found only through its entry point."""
    import asyncio
    from pydantic import BaseModel, ConfigDict
    from edge.driver import Driver
    from edge.hookspecs import hookimpl
    from edge.messages import Attitude

    class SonarOptions(BaseModel):
        model_config = ConfigDict(extra="forbid", frozen=True)
        heading_deg: float = 0.0

    class Sonar(Driver):
        async def run(self, publish):
            while True:
                publish(Attitude(self.name, 0, self.spec.options.heading_deg / 57.29577951))
                self.mark_published()
                await asyncio.sleep(0.01)

    @hookimpl
    def edge_register_drivers(catalog):
        catalog.add("acme_sonar", Sonar, options=SonarOptions, summary="ACME heading sonar")
''')


@pytest.fixture
def installed_plugin(tmp_path, monkeypatch):
    """Install a plugin distribution into a temp path: module + dist-info with entry point."""
    (tmp_path / "acme_sonar.py").write_text(SONAR)
    dist = tmp_path / "acme_sonar-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: acme-sonar\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[edge.plugins]\nacme = acme_sonar\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    sys.modules.pop("acme_sonar", None)


def test_entry_point_plugin_usable_from_config(installed_plugin):
    registry = build_registry(builtins=("plugins.strategies.lidar",))
    assert "acme_sonar" in registry.drivers
    assert registry.drivers.get("acme_sonar").plugin == "acme"
    cfg = validate_config({"sensors": {"sonar": {"driver": "acme_sonar", "heading_deg": 90}}},
                          registry)
    spec = cfg.sensors["sonar"]
    driver = registry.drivers.get(spec.driver).factory(spec)
    got = []

    async def briefly():
        task = asyncio.create_task(driver.run(got.append))
        await asyncio.sleep(0.05)
        task.cancel()

    asyncio.run(briefly())
    assert got
    assert abs(got[0].heading_rad - 1.5707963) < 1e-6


def test_blocked_entry_point_is_not_loaded(installed_plugin, monkeypatch):
    monkeypatch.setenv("EDGE_DISABLED_PLUGINS", "acme")
    registry = build_registry(builtins=())
    assert "acme_sonar" not in registry.drivers


def test_duplicate_names_rejected():
    def plugin(name):
        mod = types.ModuleType(name)

        @hookimpl
        def edge_register_sinks(catalog):
            catalog.add("console", object)

        mod.edge_register_sinks = edge_register_sinks
        return mod

    with pytest.raises(DuplicateNameError, match="console"):
        build_registry(extra_plugins=[plugin("a"), plugin("b")], load_entry_points=False,
                       builtins=())


def test_unknown_name_lists_known():
    registry = build_registry(load_entry_points=False, builtins=("plugins.strategies.lidar",))
    with pytest.raises(UnknownNameError, match=r"known: lidar"):
        registry.strategies.get("mid")


def test_builtins_register_the_issue_two_factories():
    registry = build_registry(load_entry_points=False)
    assert {"hesai_xt32", "nmea_gnss"} <= set(registry.drivers.names())
    assert "nmea_udp" in registry.sinks
    assert "lidar" in registry.strategies
    assert {"hesai_xt32", "nmea_gnss"} <= set(registry.simulators.names())
    assert {"simulate", "demo"} <= set(registry.commands.names())
