"""Mission file (``mission.toml``) and stage options, validated before anything runs.

The contract keys (``../shared/contract.md``) are enough on their own::

    [satellite]     name, norad_id
    [spacecraft]    principal_inertia_kgm2 (3), kind = "spinner" | "gravity_gradient" | "free"
    [magnetometer]  sensor_to_body_quat_xyzw (4), gain_nT_per_unit (3x3), offset_units (3), noise_nT

Optional sections hold stage options; each stage declares a frozen dataclass of its options and
reads its section with :func:`options_from_mapping`, so an unknown key or a bad value is a
:class:`~recon.errors.ConfigError` that names the key and what is allowed.
``[ingest]``, ``[calibration]``, ``[detector]``, ``[estimator]``, ``[prior]``, ``[orbit]`` and ``[gyro]`` are the stage
sections; ``[simulation]`` is free-form provenance written by ``recon simulate``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .errors import ConfigError

SPACECRAFT_KINDS = ("spinner", "gravity_gradient", "free")
STAGE_SECTIONS = ("ingest", "calibration", "detector", "estimator", "prior", "orbit", "gyro", "simulation")


@dataclass(frozen=True)
class Magnetometer:
    """Prior magnetometer model: ``b_sensor_nT = gain @ (raw - offset)``; ``R(q).apply(v_sensor) = v_body``."""

    sensor_to_body_quat_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    gain_nT_per_unit: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    offset_units: tuple[float, float, float] = (0.0, 0.0, 0.0)
    noise_nT: float = 1.0

    @property
    def gain(self) -> np.ndarray:
        """(3, 3) nT per raw unit."""
        return np.array(self.gain_nT_per_unit, dtype=float)

    @property
    def offset(self) -> np.ndarray:
        """(3,) raw units."""
        return np.array(self.offset_units, dtype=float)

    @property
    def sensor_to_body(self) -> np.ndarray:
        """(4,) scalar-last unit quaternion taking sensor-frame vectors to the body frame."""
        q = np.array(self.sensor_to_body_quat_xyzw, dtype=float)
        return q / np.linalg.norm(q)


@dataclass(frozen=True)
class Mission:
    """Validated contents of a mission file."""

    name: str
    norad_id: int | None
    principal_inertia_kgm2: tuple[float, float, float]
    kind: str
    magnetometer: Magnetometer
    sections: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    source: str = "<memory>"

    @property
    def inertia(self) -> np.ndarray:
        """(3,) principal moments of inertia, kg m^2, body axes."""
        return np.array(self.principal_inertia_kgm2, dtype=float)

    def section(self, name: str) -> Mapping[str, Any]:
        """Options of one stage section (empty mapping when absent)."""
        if name not in STAGE_SECTIONS:
            raise KeyError(name)
        return self.sections.get(name, {})

    def to_toml_dict(self) -> dict[str, Any]:
        """A dict that ``tomli_w`` writes back as an equivalent mission file."""
        sat: dict[str, Any] = {"name": self.name}
        if self.norad_id is not None:
            sat["norad_id"] = int(self.norad_id)
        d: dict[str, Any] = {
            "satellite": sat,
            "spacecraft": {"principal_inertia_kgm2": list(self.principal_inertia_kgm2), "kind": self.kind},
            "magnetometer": {
                "sensor_to_body_quat_xyzw": list(self.magnetometer.sensor_to_body_quat_xyzw),
                "gain_nT_per_unit": [list(r) for r in self.magnetometer.gain_nT_per_unit],
                "offset_units": list(self.magnetometer.offset_units),
                "noise_nT": self.magnetometer.noise_nT,
            },
        }
        for k, v in self.sections.items():
            d[k] = dict(v)
        return d


def _floats(value: Any, shape: tuple[int, ...], key: str, src: str) -> np.ndarray:
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{src}: '{key}' must be numbers of shape {shape}, got {value!r}") from None
    if a.shape != shape:
        raise ConfigError(f"{src}: '{key}' must have shape {shape}, got shape {a.shape} ({value!r})")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{src}: '{key}' must be finite numbers, got {value!r}")
    return a


def _check_keys(d: Mapping[str, Any], allowed: typing.Iterable[str], where_: str, src: str) -> None:
    allowed = list(allowed)
    unknown = [k for k in d if k not in allowed]
    if unknown:
        raise ConfigError(
            f"{src}: unknown key(s) {', '.join(repr(k) for k in unknown)} in {where_}; "
            f"allowed: {', '.join(allowed)}"
        )


def mission_from_mapping(d: Mapping[str, Any], source: str = "<memory>") -> Mission:
    """Validate a parsed mission mapping; raises :class:`ConfigError` naming the bad key."""
    _check_keys(d, ("satellite", "spacecraft", "magnetometer", *STAGE_SECTIONS), "the top level", source)
    for req in ("spacecraft", "magnetometer"):
        if req not in d:
            raise ConfigError(f"{source}: missing section [{req}]; see ../shared/contract.md for its keys")
    sat = dict(d.get("satellite", {}))
    _check_keys(sat, ("name", "norad_id"), "[satellite]", source)
    sc = dict(d["spacecraft"])
    _check_keys(sc, ("principal_inertia_kgm2", "kind"), "[spacecraft]", source)
    if "principal_inertia_kgm2" not in sc:
        raise ConfigError(f"{source}: [spacecraft] needs principal_inertia_kgm2 = [Ixx, Iyy, Izz] (kg m^2)")
    inertia = _floats(sc["principal_inertia_kgm2"], (3,), "spacecraft.principal_inertia_kgm2", source)
    if np.any(inertia <= 0):
        raise ConfigError(f"{source}: spacecraft.principal_inertia_kgm2 must be positive, got {inertia.tolist()}")
    kind = sc.get("kind", "free")
    if kind not in SPACECRAFT_KINDS:
        raise ConfigError(f"{source}: spacecraft.kind = {kind!r}; allowed: {', '.join(SPACECRAFT_KINDS)}")
    mg = dict(d["magnetometer"])
    _check_keys(mg, [f.name for f in dataclasses.fields(Magnetometer)], "[magnetometer]", source)
    q = _floats(mg.get("sensor_to_body_quat_xyzw", [0, 0, 0, 1]), (4,), "magnetometer.sensor_to_body_quat_xyzw", source)
    if abs(np.linalg.norm(q) - 1.0) > 1e-6:
        raise ConfigError(f"{source}: magnetometer.sensor_to_body_quat_xyzw must be a unit quaternion "
                          f"(x, y, z, w), its norm is {np.linalg.norm(q):.9f}")
    gain = _floats(mg.get("gain_nT_per_unit", np.eye(3).tolist()), (3, 3), "magnetometer.gain_nT_per_unit", source)
    if abs(np.linalg.det(gain)) < 1e-12:
        raise ConfigError(f"{source}: magnetometer.gain_nT_per_unit is singular; it must map raw units to nT")
    off = _floats(mg.get("offset_units", [0, 0, 0]), (3,), "magnetometer.offset_units", source)
    noise = float(_floats(mg.get("noise_nT", 1.0), (), "magnetometer.noise_nT", source))
    if noise <= 0:
        raise ConfigError(f"{source}: magnetometer.noise_nT must be > 0, got {noise}")
    sections = {}
    for s in STAGE_SECTIONS:
        if s in d:
            if not isinstance(d[s], Mapping):
                raise ConfigError(f"{source}: [{s}] must be a table of keys")
            sections[s] = dict(d[s])
    norad = sat.get("norad_id")
    return Mission(
        name=str(sat.get("name", "UNKNOWN")),
        norad_id=None if norad is None else int(norad),
        principal_inertia_kgm2=tuple(float(x) for x in inertia),
        kind=kind,
        magnetometer=Magnetometer(
            sensor_to_body_quat_xyzw=tuple(float(x) for x in q),
            gain_nT_per_unit=tuple(tuple(float(x) for x in r) for r in gain),
            offset_units=tuple(float(x) for x in off),
            noise_nT=noise,
        ),
        sections=sections,
        source=source,
    )


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission TOML file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"cannot read mission file {p}: {e.strerror}") from None
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML ({e}); see ../shared/contract.md for the format") from None
    return mission_from_mapping(d, source=str(p))


def write_mission(mission: Mission, path: str | Path) -> None:
    """Write a mission file (used by the simulator)."""
    import tomli_w

    Path(path).write_text(tomli_w.dumps(mission.to_toml_dict()), encoding="utf-8")


T = typing.TypeVar("T")


def options_from_mapping(cls: type[T], d: Mapping[str, Any] | None, section: str) -> T:
    """Build a frozen options dataclass ``cls`` from a mission/recipe section.

    Unknown keys and values of the wrong type raise :class:`ConfigError` naming the key, its
    allowed keys and the expected type. Fields keep their dataclass defaults when absent.
    """
    d = dict(d or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}
    _check_keys(d, fields, f"[{section}]", "options")
    hints = typing.get_type_hints(cls)
    kw = {}
    for k, v in d.items():
        t = hints[k]
        try:
            if t is float:
                v = float(v)
                if not math.isfinite(v):
                    raise ValueError
            elif t is int:
                if isinstance(v, bool) or int(v) != v:
                    raise ValueError
                v = int(v)
            elif t is bool:
                if not isinstance(v, bool):
                    raise ValueError
            elif t is str:
                if not isinstance(v, str):
                    raise ValueError
            elif typing.get_origin(t) is tuple:
                v = tuple(float(x) for x in v)
        except (TypeError, ValueError):
            raise ConfigError(f"[{section}] {k} = {v!r}: expected {getattr(t, '__name__', t)}") from None
        kw[k] = v
    try:
        return cls(**kw)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"[{section}]: {e}") from None
