"""Load a scenario and run its simulated devices as asyncio tasks on one sim clock."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from edge.config import problems_from, read_yaml
from edge.errors import ConfigError, ConfigProblem, UnknownNameError
from edge.plugins import Catalog
from edge.udp import parse_hostport
from simulators.clock import NS, SimClock
from simulators.device import SimDevice, SimDeviceSpec
from simulators.world import Scenario, World

_LOG = logging.getLogger(__name__)
SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"


def resolve_scenario(name_or_path: str | Path) -> Path:
    """A file path, or the name of a built-in scenario (``harbour``)."""
    p = Path(name_or_path)
    if p.exists() or p.suffix:
        return p
    return SCENARIO_DIR / f"{p.name}.yaml"


def parse_scenario(data: Any, source: str = "scenario") -> Scenario:
    if not isinstance(data, dict):
        raise ConfigError([ConfigProblem("<top>", data, "a mapping of sections")], source)
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        raise ConfigError(problems_from(err), source) from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario YAML file (or a built-in scenario name)."""
    p = resolve_scenario(path)
    data = read_yaml(p)
    return parse_scenario(data, str(p))


def device_specs(scenario: Scenario, catalog: Catalog[Any],
                 source: str = "scenario") -> list[SimDeviceSpec]:
    """Validate every device block against the options model its simulator registered."""
    problems: list[ConfigProblem] = []
    specs = []
    for i, block in enumerate(scenario.devices):
        try:
            entry = catalog.get(block.sim)
        except UnknownNameError as err:
            problems.append(ConfigProblem(f"devices.{i}.sim", block.sim,
                                          f"one of the known simulators: {', '.join(err.known)}"))
            continue
        try:
            opts = entry.options.model_validate(dict(block.model_extra or {}))
        except ValidationError as err:
            problems.extend(problems_from(err, ("devices", i)))
            continue
        if block.target is not None:
            try:
                parse_hostport(block.target)
            except ValueError as err:
                problems.append(ConfigProblem(f"devices.{i}.target", block.target, str(err)))
                continue
        specs.append(SimDeviceSpec(block.name or f"{block.sim}#{i}", block.sim, block.mount,
                                   block.target, opts))
    if problems:
        raise ConfigError(problems, source)
    return specs


class Simulation:
    """One world, one clock, every device of the scenario."""

    def __init__(self, scenario: Scenario, catalog: Catalog[Any], speed: float = 1.0,
                 start_ns: int | None = None) -> None:
        specs = device_specs(scenario, catalog)
        start = start_ns if start_ns is not None else scenario.start_ns()
        self.clock = SimClock(start, speed)
        self.world = World(scenario, self.clock.start_ns)
        self.scenario = scenario
        self.devices: list[SimDevice] = [
            catalog.get(s.sim).factory(s, self.world, self.clock) for s in specs]
        self._tasks: dict[asyncio.Future[Any], str] = {}
        self._changed: asyncio.Event | None = None

    def device(self, name: str) -> SimDevice:
        for d in self.devices:
            if d.name == name:
                return d
        raise KeyError(f"no simulated device {name!r}; devices: "
                       f"{', '.join(d.name for d in self.devices)}")

    async def stop_device(self, name: str) -> None:
        """Stop one running device, as if it lost power (the others carry on); call it on the
        simulation's event loop. :meth:`start_device` powers it up again."""
        for task, n in list(self._tasks.items()):
            if n == name:
                del self._tasks[task]
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
        self._wake()

    def start_device(self, name: str) -> None:
        """Run a stopped device again (on the simulation's event loop)."""
        if name not in self._tasks.values():
            self._tasks[asyncio.ensure_future(self.device(name).run())] = name
        self._wake()

    def _wake(self) -> None:
        if self._changed is not None:
            self._changed.set()

    def status(self) -> dict[str, Any]:
        return {"sim_time_s": round(self.clock.elapsed_s(), 3),
                "devices": {d.name: d.status() for d in self.devices}}

    async def _truth(self, path: Path, rate_hz: float) -> None:
        step = int(NS / rate_hz)
        with path.open("w", encoding="utf-8") as fh:
            t = self.clock.start_ns
            while True:
                await self.clock.sleep_until(t)
                for rec in self.world.truth_records(t):
                    fh.write(json.dumps(rec) + "\n")
                fh.flush()
                t += step

    async def _until(self, duration_s: float) -> None:
        await self.clock.sleep_until(self.clock.start_ns + int(duration_s * NS))
        self.clock.halt()

    async def _log(self, interval_s: float) -> None:
        while True:
            await asyncio.sleep(interval_s)
            _LOG.info("simulate: %s", json.dumps(self.status()))

    async def run(self, stop_event: asyncio.Event | None = None,
                  duration_s: float | None = None, truth_path: str | Path | None = None,
                  truth_rate_hz: float = 10.0, log_interval_s: float | None = None,
                  ) -> dict[str, Any]:
        """Run until ``stop_event`` is set, ``duration_s`` of sim time has passed (default:
        the scenario's ``duration_s``; none = forever) or a device fails (which re-raises)."""
        duration = duration_s if duration_s is not None else self.scenario.duration_s
        self.clock.start()
        self._changed = asyncio.Event()
        self._tasks = tasks = {asyncio.ensure_future(d.run()): d.name for d in self.devices}
        extra: list[asyncio.Future[Any]] = []
        if truth_path is not None:
            extra.append(asyncio.ensure_future(self._truth(Path(truth_path), truth_rate_hz)))
        if log_interval_s:
            extra.append(asyncio.ensure_future(self._log(log_interval_s)))
        enders: list[asyncio.Future[Any]] = []
        if stop_event is not None:
            enders.append(asyncio.ensure_future(stop_event.wait()))
        if duration is not None:
            enders.append(asyncio.ensure_future(self._until(duration)))
        try:
            while True:  # until an ender, or a device or helper ends by itself
                self._changed.clear()
                changed = asyncio.ensure_future(self._changed.wait())
                waiting = [*tasks, *extra, *enders, changed]
                done, _ = await asyncio.wait(waiting, return_when=asyncio.FIRST_COMPLETED)
                changed.cancel()
                ended = [t for t in done if t in tasks or t in extra]
                for t in ended:
                    exc = t.exception()
                    if exc is not None:
                        _LOG.error("simulated device %s failed: %r", tasks.get(t, "?"), exc)
                        raise exc
                if ended or any(t in done for t in enders):
                    break
        finally:
            self.clock.halt()
            for t in (*tasks, *extra, *enders):
                t.cancel()
            for t in (*tasks, *extra, *enders):
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
        return self.status()


async def run_scenario(scenario: Scenario, catalog: Catalog[Any], speed: float = 1.0,
                       stop_event: asyncio.Event | None = None,
                       duration_s: float | None = None, truth_path: str | Path | None = None,
                       start_ns: int | None = None, truth_rate_hz: float = 10.0,
                       log_interval_s: float | None = None) -> dict[str, Any]:
    """Build the scenario's devices from ``catalog`` (the registry's simulators) and run them.

    ``speed`` 1.0 is real time, 4.0 four times faster, 0 as fast as possible. Returns the
    final status (sim time, each device's counters).
    """
    sim = Simulation(scenario, catalog, speed, start_ns)
    return await sim.run(stop_event, duration_s, truth_path, truth_rate_hz, log_interval_s)
