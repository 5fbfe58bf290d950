"""The plant fields as the experiment layer sees them: one record per [plant] key, which is both
a result column and (with its `knob`) a margin knob.

A local stand-in, read from scenario.format.PLANT_KEYS in this one place, until the table of
plant fields (scenario/plant_fields.py, issue 25) lands; it has the same names (PLANT_FIELDS,
FIELDS, PlantField.key / unit / knob, Knob.low / high / scale / harsher), so that switching to
it is this module's import.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..scenario import PLANT_KEYS


@dataclass(frozen=True)
class Knob:
    """How `margin --over KEY` bisects a plant key: the default bracket, linearly or
    geometrically, and which way the key is harsher ("larger" or "smaller")."""

    low: float = 0.0
    high: float = 1.0
    scale: str = "linear"
    harsher: str = "larger"


@dataclass(frozen=True)
class PlantField:
    key: str  # the [plant] key = the result column's name
    unit: str  # "1": dimensionless
    knob: Knob | None = None


_ACC = "m/s^2, rad/s^2"  # (v', omega1', omega2')
_GEO = "geometric"
_KNOWN = {  # key -> (unit, knob)
    "disturbance_std": (_ACC, Knob(1e-3, 1.0, _GEO)),
    "disturbance_bias": (_ACC, Knob(0.0, 0.5)),
    "correlation_time": ("s", Knob(0.02, 100.0, _GEO)),
    "lag": ("s", Knob(0.01, 5.0, _GEO)),  # >= dt / 2
    "gain_error": ("1", Knob(0.0, 1.0)),
    "saturation": (_ACC, Knob(1e-2, 10.0, _GEO, "smaller")),
    "L1_error": ("1", Knob(0.0, 0.5)),
    "L2_error": ("1", Knob(0.0, 0.5)),
    "pose_noise": ("m, rad", Knob(1e-4, 1.0, _GEO)),
}
PLANT_FIELDS: tuple[PlantField, ...] = tuple(
    PlantField(k, *_KNOWN.get(k, ("1", None))) for k in PLANT_KEYS
)
FIELDS = {f.key: f for f in PLANT_FIELDS}
