"""What a fusion strategy names in its options, checked at ``edge check-config`` and built
once at start-up: the cameras it reads and the 2D detectors it runs.

A strategy's options model declares which of its fields name what (class variables, so a
plugin author writes them beside the fields):

- ``CAMERA_FIELDS: ClassVar[dict[str, CameraNeed]]``: field -> ``"camera"`` (any camera whose
  images a detector reads: mono, or the left eye of a pair), ``"stereo"`` (a stereo pair) or
  ``"thermal"`` (a thermal camera). The field holds a sensor name, a list of them, or None.
- ``DETECTOR_FIELDS: ClassVar[tuple[str, ...]]``: fields holding a :class:`DetectorRef`
  (``{plugin: onnx, ...that detector's options}``) or None.

:func:`check_references` validates them against the configured sensors and the detector
registry (a camera that is not a configured camera, a stereo field pointed at a mono camera,
an uncalibrated camera, an unknown detector: each a problem with its key path);
:func:`equip` builds the :class:`~edge.perception.camera_rig.CameraRig` of every named camera
(the driver's options build it: ``camera_rig(name, mount)``) and every detector. A detector
that fails to load does not stop start-up: ``StrategySpec.problems`` says why and the
strategy runs the levels it can without it.

A camera driver's options implement the camera side (``drivers/camera`` is the built-in):
``camera_facts() -> CameraFacts`` (cheap, no file read) and ``camera_rig(name, mount) ->
CameraRig`` (reads the calibration; raises ``CalibrationError`` naming the file).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, ValidationError

from edge.errors import ConfigError, ConfigProblem, EdgeError, UnknownNameError

if TYPE_CHECKING:
    from edge.config import Config, SensorSpec, StrategySpec
    from edge.plugins import Registry

_LOG = logging.getLogger(__name__)

CameraNeed = Literal["camera", "stereo", "thermal"]


class DetectorRef(BaseModel):
    """A detector by its registered name and that detector's own options."""

    model_config = ConfigDict(extra="allow", frozen=True)

    plugin: str = "onnx"

    @property
    def options(self) -> dict[str, Any]:
        return dict(self.model_extra or {})


def camera_fields(options: BaseModel) -> dict[str, CameraNeed]:
    fields = getattr(type(options), "CAMERA_FIELDS", None)
    return dict(fields) if isinstance(fields, dict) else {}


def detector_fields(options: BaseModel) -> tuple[str, ...]:
    fields = getattr(type(options), "DETECTOR_FIELDS", None)
    return tuple(fields) if isinstance(fields, (tuple, list)) else ()


def named_cameras(options: BaseModel) -> Iterator[tuple[str, int | None, str, CameraNeed]]:
    """(field, index in a list or None, sensor name, need) for every camera the options name."""
    for key, need in camera_fields(options).items():
        value = getattr(options, key, None)
        if isinstance(value, str):
            yield key, None, value, need
        elif isinstance(value, (list, tuple)):
            for i, name in enumerate(value):
                if isinstance(name, str):
                    yield key, i, name, need


def _facts(spec: SensorSpec) -> Any:
    fn = getattr(spec.options, "camera_facts", None)
    return fn() if callable(fn) else None


def check_references(options: BaseModel, prefix: str, sensors: dict[str, SensorSpec],
                     all_sensors: list[str], registry: Registry) -> list[ConfigProblem]:
    """Every problem with the cameras and detectors a strategy's options name."""
    problems: list[ConfigProblem] = []
    cameras = {n: f for n, s in sensors.items() if (f := _facts(s)) is not None}
    listed = ", ".join(cameras) or "none"
    for key, i, name, need in named_cameras(options):
        path = f"{prefix}.{key}" + ("" if i is None else f".{i}")
        facts = cameras.get(name)
        if facts is None:
            why = ("is not an enabled camera" if name in all_sensors
                   else "is not a configured sensor")
            problems.append(ConfigProblem(path, name, f"a configured camera ({name} {why}); "
                                                      f"cameras: {listed}"))
            continue
        if need == "stereo" and not facts.stereo:
            problems.append(ConfigProblem(path, name, (
                f"a stereo camera: sensors.{name} is a mono camera (set 'right' or "
                "'side_by_side' on it, or name a stereo pair)")))
        elif need == "thermal" and facts.kind != "thermal":
            problems.append(ConfigProblem(path, name, (
                f"a thermal camera: sensors.{name} is a {facts.kind} camera")))
        elif need != "thermal" and facts.kind == "thermal":
            problems.append(ConfigProblem(path, name, (
                f"a visual camera: sensors.{name} is thermal (name it under 'thermal')")))
        if not facts.calibrated:
            problems.append(ConfigProblem(f"sensors.{name}.calibration", None, (
                f"a calibration file: {prefix}.{key} projects LiDAR points into this camera, "
                "which needs its intrinsics")))
    for key in detector_fields(options):
        ref = getattr(options, key, None)
        if ref is None:
            continue
        if not isinstance(ref, DetectorRef):
            continue  # the options model's own validation said so
        try:
            entry = registry.detectors.get(ref.plugin)
        except UnknownNameError as err:
            known = ", ".join(err.known) or "none"
            problems.append(ConfigProblem(f"{prefix}.{key}.plugin", ref.plugin,
                                          f"one of the known detectors: {known}"))
            continue
        if entry.options is not None:
            try:
                entry.options.model_validate(ref.options)
            except ValidationError as err:
                from edge.config import problems_from

                problems.extend(problems_from(err, (prefix, key)))
    return problems


class EquipError(EdgeError):
    """A named camera whose rig cannot be built (its calibration file)."""


def equip(config: Config, registry: Registry) -> StrategySpec:
    """The strategy spec with its camera rigs and detectors built.

    A camera whose calibration cannot be read stops start-up (ConfigError, the key named);
    a detector that cannot be built is recorded in ``problems`` and logged, once.
    """
    spec = config.strategy
    options = spec.options
    prefix = config.strategy_prefix
    rigs: dict[str, Any] = {}
    bad: list[ConfigProblem] = []
    for key, i, name, _need in named_cameras(options):
        if name in rigs:
            continue
        sensor = config.sensors.get(name)
        build = getattr(sensor.options, "camera_rig", None) if sensor is not None else None
        if not callable(build):
            path = f"{prefix}.{key}" + ("" if i is None else f".{i}")
            bad.append(ConfigProblem(path, name, "a camera whose driver describes its images "
                                                 "(camera_rig)"))
            continue
        try:
            rigs[name] = build(name, sensor.mount)  # type: ignore[union-attr]
        except (EdgeError, OSError, ValueError) as err:
            bad.append(ConfigProblem(f"sensors.{name}.calibration", None,
                                     f"a readable calibration ({err})"))
    if bad:
        raise ConfigError(bad, "config")
    detectors: dict[str, Any] = {}
    problems: dict[str, str] = {}
    for key in detector_fields(options):
        ref = getattr(options, key, None)
        if not isinstance(ref, DetectorRef):
            continue
        path = f"{prefix}.{key}"
        try:
            entry = registry.detectors.get(ref.plugin)
            opts = (entry.options.model_validate(ref.options) if entry.options is not None
                    else ref.options)
            detectors[key] = entry.factory(opts)
        except Exception as err:  # noqa: BLE001 - any load failure: run without it
            problems[path] = f"detector {ref.plugin} failed to load: {type(err).__name__}: {err}"
            _LOG.error("%s: %s; the strategy runs without it", path, problems[path])
    return dataclasses.replace(spec, cameras=rigs, detectors=detectors, problems=problems)
