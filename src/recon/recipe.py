"""Pipeline recipes (``pipelines/*.toml``): which stages run, their parameters, what is written.

A recipe is validated completely before any stage runs; an unknown key or a bad value is a
:class:`~recon.errors.ConfigError` naming the key and the allowed values. The mission file of
the contract stays enough on its own: no recipe means the default stages and outputs with the
mission file's own stage sections.

Format::

    [recipe]
    name = "freja"                       # free text, defaults to the file stem
    description = "..."
    mission_kind = "spinner"             # spinner | gravity_gradient | free | any
    stages = ["ingest", "orbit", "field", "calibrate", "detect", "estimate", "smooth",
              "refine_calibration", "products", "aem", "report"]

    [outputs]
    attitude = true                      # always true: the contract product
    events = true
    calibration = true
    residuals = "columns"                # columns | table | none
    aem = true                           # attitude.aem (CCSDS ADM 504.0-B-2)
    aem_frame = "ICRF"                   # ICRF | EME2000
    report = true                        # quick-look PNGs + summary
    report_format = "markdown"           # markdown | html

    [calibration] / [detector] / [estimator] / [prior] / [orbit]
    ...                                  # stage options; overlay the mission file's sections

**Overlay rule.** For each stage section the recipe's keys replace the mission file's keys of
the same name; keys only in the mission file are kept (:func:`apply_recipe`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from .config import SPACECRAFT_KINDS, Mission, options_from_mapping
from .errors import ConfigError

#: every stage a recipe may name, in the only order they can run
STAGES = ("ingest", "orbit", "field", "calibrate", "detect", "estimate", "smooth",
          "refine_calibration", "products", "aem", "report")
#: stages without which no attitude product can be made
REQUIRED_STAGES = ("ingest", "orbit", "field", "calibrate", "estimate", "smooth", "products")
DEFAULT_STAGES = ("ingest", "orbit", "field", "calibrate", "detect", "estimate", "smooth",
                  "refine_calibration", "products")
#: the recipe sections that overlay the mission file's stage sections
STAGE_OPTION_SECTIONS = ("calibration", "detector", "estimator", "prior", "orbit")
MISSION_KINDS = (*SPACECRAFT_KINDS, "any")

#: options dataclass of each section, "module:Class"; a stage module may also call
#: :func:`register_stage_options`. A section whose class cannot be imported yet is checked for
#: TOML value types only.
STAGE_OPTIONS: dict[str, str] = {
    "calibration": "recon.calibrate:CalibrationOptions",
    "detector": "recon.detect:DetectorOptions",
    "estimator": "recon.mekf:EstimatorOptions",
    "prior": "recon.init:PriorOptions",
    "orbit": "recon.orbit:OrbitOptions",
}
_REGISTERED: dict[str, type] = {}


def register_stage_options(section: str, cls: type) -> None:
    """Declare the frozen options dataclass that validates ``[section]``."""
    if section not in STAGE_OPTION_SECTIONS:
        raise ValueError(f"unknown stage section {section!r}; allowed: {', '.join(STAGE_OPTION_SECTIONS)}")
    _REGISTERED[section] = cls


def options_class(section: str) -> type | None:
    """The options dataclass for ``section``, or None if its stage module is not available."""
    if section in _REGISTERED:
        return _REGISTERED[section]
    mod, _, name = STAGE_OPTIONS.get(section, ":").partition(":")
    try:
        cls = getattr(importlib.import_module(mod), name)
    except (ImportError, AttributeError):
        return None
    return cls if dataclasses.is_dataclass(cls) else None


@dataclass(frozen=True)
class Outputs:
    """What a pass writes besides ``attitude.parquet``."""

    attitude: bool = True
    events: bool = True
    calibration: bool = True
    residuals: str = "columns"
    aem: bool = False
    aem_frame: str = "ICRF"
    report: bool = False
    report_format: str = "markdown"


_OUTPUT_CHOICES = {"residuals": ("columns", "table", "none"), "aem_frame": ("ICRF", "EME2000"),
                   "report_format": ("markdown", "html")}


@dataclass(frozen=True)
class Recipe:
    """A validated pipeline recipe."""

    name: str
    description: str = ""
    mission_kind: str = "any"
    stages: tuple[str, ...] = DEFAULT_STAGES
    outputs: Outputs = field(default_factory=Outputs)
    sections: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    source: str = "<memory>"

    def to_dict(self) -> dict[str, Any]:
        """Canonical content (no source path), as written to provenance and hashed."""
        return {
            "recipe": {"name": self.name, "description": self.description,
                       "mission_kind": self.mission_kind, "stages": list(self.stages)},
            "outputs": dataclasses.asdict(self.outputs),
            **{k: dict(v) for k, v in sorted(self.sections.items())},
        }

    @property
    def hash(self) -> str:
        """SHA-256 of the canonical JSON of :meth:`to_dict` (what the batch ledger keys on)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()


def recipe_hash(recipe: Recipe | None) -> str:
    """Hash of a recipe; the mission-file-only run (no recipe) has the hash ``"none"``."""
    return "none" if recipe is None else recipe.hash


def _check_keys(d: Mapping[str, Any], allowed, where: str, src: str) -> None:
    allowed = list(allowed)
    unknown = [k for k in d if k not in allowed]
    if unknown:
        raise ConfigError(f"{src}: unknown key(s) {', '.join(repr(k) for k in unknown)} in {where}; "
                          f"allowed: {', '.join(allowed)}")


def _toml_value_ok(v: Any) -> bool:
    if isinstance(v, (bool, int, float, str)):
        return True
    if isinstance(v, list):
        return all(_toml_value_ok(x) for x in v)
    return False


def recipe_from_mapping(d: Mapping[str, Any], source: str = "<memory>", default_name: str = "recipe") -> Recipe:
    """Validate a parsed recipe; raises :class:`ConfigError` naming the key and allowed values."""
    _check_keys(d, ("recipe", "outputs", *STAGE_OPTION_SECTIONS), "the top level", source)
    head = d.get("recipe", {})
    if not isinstance(head, Mapping):
        raise ConfigError(f"{source}: [recipe] must be a table")
    _check_keys(head, ("name", "description", "mission_kind", "stages"), "[recipe]", source)
    name = head.get("name", default_name)
    desc = head.get("description", "")
    if not isinstance(name, str) or not isinstance(desc, str):
        raise ConfigError(f"{source}: recipe.name and recipe.description must be strings")
    kind = head.get("mission_kind", "any")
    if kind not in MISSION_KINDS:
        raise ConfigError(f"{source}: recipe.mission_kind = {kind!r}; allowed: {', '.join(MISSION_KINDS)}")
    stages = head.get("stages", list(DEFAULT_STAGES))
    if not isinstance(stages, list) or not all(isinstance(s, str) for s in stages):
        raise ConfigError(f"{source}: recipe.stages must be a list of stage names; allowed: {', '.join(STAGES)}")
    for s in stages:
        if s not in STAGES:
            raise ConfigError(f"{source}: recipe.stages has unknown stage {s!r}; allowed: {', '.join(STAGES)}")
    if len(set(stages)) != len(stages):
        raise ConfigError(f"{source}: recipe.stages names a stage twice: {stages}")
    order = [STAGES.index(s) for s in stages]
    if order != sorted(order):
        raise ConfigError(f"{source}: recipe.stages out of order {stages}; stages run in the order "
                          f"{', '.join(STAGES)}")
    missing = [s for s in REQUIRED_STAGES if s not in stages]
    if missing:
        raise ConfigError(f"{source}: recipe.stages lacks required stage(s) {', '.join(missing)}; "
                          f"required: {', '.join(REQUIRED_STAGES)}")

    out = dict(d.get("outputs", {}))
    fields = {f.name: f for f in dataclasses.fields(Outputs)}
    _check_keys(out, fields, "[outputs]", source)
    for k, v in out.items():
        if k in _OUTPUT_CHOICES:
            if v not in _OUTPUT_CHOICES[k]:
                raise ConfigError(f"{source}: outputs.{k} = {v!r}; allowed: {', '.join(_OUTPUT_CHOICES[k])}")
        elif not isinstance(v, bool):
            raise ConfigError(f"{source}: outputs.{k} = {v!r}; allowed: true, false")
    if out.get("attitude", True) is not True:
        raise ConfigError(f"{source}: outputs.attitude = false; allowed: true (attitude.parquet is the contract product)")
    outputs = Outputs(**out)
    if outputs.aem and "aem" not in stages:
        raise ConfigError(f"{source}: outputs.aem = true needs 'aem' in recipe.stages")
    if outputs.report and "report" not in stages:
        raise ConfigError(f"{source}: outputs.report = true needs 'report' in recipe.stages")

    sections: dict[str, dict[str, Any]] = {}
    for s in STAGE_OPTION_SECTIONS:
        if s not in d:
            continue
        sec = d[s]
        if not isinstance(sec, Mapping):
            raise ConfigError(f"{source}: [{s}] must be a table of keys")
        cls = options_class(s)
        if cls is not None:
            try:
                options_from_mapping(cls, sec, s)
            except ConfigError as e:
                raise ConfigError(f"{source}: {e}") from None
        else:
            for k, v in sec.items():
                if not _toml_value_ok(v):
                    raise ConfigError(f"{source}: [{s}] {k} = {v!r}: expected a number, string, boolean or list")
        sections[s] = dict(sec)
    return Recipe(name=name, description=desc, mission_kind=kind, stages=tuple(stages), outputs=outputs,
                  sections=sections, source=source)


def pipelines_dir() -> Path:
    """The ``pipelines/`` folder shipped beside the package source (editable installs)."""
    return Path(__file__).resolve().parents[2] / "pipelines"


def find_recipe(name_or_path: str | Path) -> Path:
    """A recipe file: an existing path, or ``pipelines/NAME.toml``."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    cand = pipelines_dir() / f"{name_or_path}.toml"
    if cand.is_file():
        return cand
    avail = sorted(x.stem for x in pipelines_dir().glob("*.toml")) if pipelines_dir().is_dir() else []
    raise ConfigError(f"recipe {str(name_or_path)!r} not found: give a TOML file or one of: "
                      f"{', '.join(avail) or '(no pipelines/ folder)'}")


def load_recipe(name_or_path: str | Path) -> Recipe:
    """Read and validate a recipe (a path or the name of a shipped recipe)."""
    p = find_recipe(name_or_path)
    try:
        d = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML ({e})") from None
    except OSError as e:
        raise ConfigError(f"cannot read recipe {p}: {e.strerror}") from None
    return recipe_from_mapping(d, source=str(p), default_name=p.stem)


def apply_recipe(mission: Mission, recipe: Recipe | None) -> Mission:
    """The mission with the recipe's stage sections laid over its own (recipe keys win).

    Raises :class:`ConfigError` when the recipe is for another kind of spacecraft, or when the
    merged section is not valid for its stage.
    """
    if recipe is None:
        return mission
    if recipe.mission_kind not in ("any", mission.kind):
        raise ConfigError(f"recipe {recipe.name!r} ({recipe.source}) is for mission_kind = {recipe.mission_kind!r} "
                          f"but {mission.source} has spacecraft.kind = {mission.kind!r}; choose a matching recipe")
    merged = {k: dict(v) for k, v in mission.sections.items()}
    for s, sec in recipe.sections.items():
        merged.setdefault(s, {}).update(sec)
        cls = options_class(s)
        if cls is not None:
            options_from_mapping(cls, merged[s], s)
    return dataclasses.replace(mission, sections=merged)
