"""Push a settings file to a Hesai PandarXT32 over PTC: read, apply the differences, read back.

    python -m firmware_configs.hesai_xt32.push --host 192.168.1.201 settings.yaml

Exit status 0 when the sensor reads back every setting of the file, 1 when a command failed
or a setting did not stick, 2 when the file is invalid. ``--dry-run`` only shows the
differences.
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import sys
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from drivers.hesai_xt32.ptc import PTC_PORT, PtcClient, PtcConfig, PtcError, return_mode_name
from edge.config import problems_from, read_yaml
from edge.errors import ConfigError, ConfigProblem

DEST_KEYS = ("dest_ipaddr", "dest_lidar_udp_port", "dest_gps_udp_port")
SYNC_KEYS = ("sync", "sync_angle")
# Wake the head first and put it to sleep last; the network destination before the rest.
ORDER = ("standby_mode", *DEST_KEYS, "clock_source", "return_mode", "spin_rate", *SYNC_KEYS)


class Xt32Settings(BaseModel):
    """The keys of settings.yaml (get_config_info's names); None = leave as it is."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    spin_rate: Literal[600, 1200] | None = None
    return_mode: str | None = None
    clock_source: Literal["gps", "ptp"] | None = None
    dest_ipaddr: str | None = None
    dest_lidar_udp_port: int | None = Field(None, ge=1, le=65535)
    dest_gps_udp_port: int | None = Field(None, ge=1, le=65535)
    sync: bool | None = None
    sync_angle: int | None = Field(None, ge=0, le=359)
    standby_mode: bool | None = None

    @field_validator("return_mode")
    @classmethod
    def _mode(cls, v: str | None) -> str | None:
        return None if v is None else return_mode_name(v)

    @field_validator("dest_ipaddr")
    @classmethod
    def _ip(cls, v: str | None) -> str | None:
        return None if v is None else str(ipaddress.IPv4Address(v))

    def wanted(self) -> dict[str, Any]:
        return {k: v for k, v in self.model_dump().items() if v is not None}


def load_settings(path: str | Path) -> Xt32Settings:
    """Read and validate a settings file; ConfigError names every bad key."""
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError([ConfigProblem("<top>", data, "a mapping of settings")], str(path))
    try:
        return Xt32Settings.model_validate(data)
    except ValidationError as err:
        raise ConfigError(problems_from(err), str(path)) from None


def differences(settings: Xt32Settings, config: PtcConfig) -> dict[str, tuple[Any, Any]]:
    """{key: (what the sensor has, what the file wants)} for every key that differs."""
    return {k: (getattr(config, k), v) for k, v in settings.wanted().items()
            if getattr(config, k) != v}


async def apply(ptc: PtcClient, settings: Xt32Settings, config: PtcConfig,
                diff: dict[str, tuple[Any, Any]]) -> list[str]:
    """Send the commands that turn ``config`` into ``settings``; the keys they set."""
    want = settings.wanted()
    done: list[str] = []
    for key in ORDER:
        if key not in diff or key in done:
            continue
        if key in DEST_KEYS:
            ip, lp, gp = (want.get(k, getattr(config, k)) for k in DEST_KEYS)
            await ptc.set_destination(ip, lp, gp)
            done += [k for k in DEST_KEYS if k in diff]
        elif key in SYNC_KEYS:
            await ptc.set_sync_angle(bool(want.get("sync", config.sync)),
                                     int(want.get("sync_angle", config.sync_angle)))
            done += [k for k in SYNC_KEYS if k in diff]
        else:
            setters: dict[str, Callable[[Any], Awaitable[None]]] = {
                "standby_mode": ptc.set_standby, "clock_source": ptc.set_clock_source,
                "return_mode": ptc.set_return_mode, "spin_rate": ptc.set_spin_rate}
            setter = setters[key]
            await setter(want[key])
            done.append(key)
    return done


async def push(host: str, settings: Xt32Settings, *, port: int = PTC_PORT,
               timeout_s: float = 3.0, settle_s: float = 0.5, dry_run: bool = False,
               out: Callable[[str], None] = print) -> int:
    """The whole exchange; 0 when the sensor ends up with every setting, 1 otherwise."""
    try:
        async with PtcClient(host, port, timeout_s) as ptc:
            before = await ptc.get_config()
            diff = differences(settings, before)
            for key, value in settings.wanted().items():
                cur = getattr(before, key)
                out(f"{key:22} {cur!s:>16} -> {value!s:<16} "
                    f"{'change' if key in diff else 'unchanged'}")
            if dry_run or not diff:
                out("nothing to change" if not diff else f"{len(diff)} setting(s) would change")
                return 0
            await apply(ptc, settings, before, diff)
            if settle_s > 0:
                await asyncio.sleep(settle_s)
            left = differences(settings, await ptc.get_config())
    except PtcError as err:
        out(f"error: {err}")
        return 1
    for key, (cur, want) in left.items():
        out(f"error: {key} reads back {cur!r}, wanted {want!r}")
    if left:
        return 1
    out(f"applied {len(diff)} setting(s); read back ok")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m firmware_configs.hesai_xt32.push",
                                description="push a settings file to a Hesai XT32 over PTC")
    p.add_argument("settings", type=Path, help="settings YAML (see settings.yaml)")
    p.add_argument("--host", required=True, help="the sensor's address (default 192.168.1.201)")
    p.add_argument("--port", type=int, default=PTC_PORT, help="PTC TCP port (9347)")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds per command")
    p.add_argument("--settle", type=float, default=0.5,
                   help="seconds to wait before reading back")
    p.add_argument("--dry-run", action="store_true", help="show the differences only")
    args = p.parse_args(argv)
    try:
        settings = load_settings(args.settings)
    except ConfigError as err:
        print(err, file=sys.stderr)
        return 2
    return asyncio.run(push(args.host, settings, port=args.port, timeout_s=args.timeout,
                            settle_s=args.settle, dry_run=args.dry_run))


if __name__ == "__main__":
    sys.exit(main())
