"""G-FOLD problem definition: a frozen dataclass, its validation and the TOML loader.

Frame and units (SI throughout): x east, y north, z up, origin at the landing target.
The lander's position is therefore given *relative to the target*; re-targeting is a
shift of the origin, done by the caller.

Mass-flow convention (read this before entering a vehicle)
-----------------------------------------------------------
``alpha = 1 / (Isp * g0)`` with ``g0 = 9.80665 m/s^2`` is the mass flow per newton of
thrust *along each engine's own axis*.  The problem's thrust bounds and the optimised
thrust vector are the *effective* (net, axial) thrust of the vehicle.  With engines
canted by ``phi`` from the thrust axis, a net thrust ``T`` needs ``T / cos(phi)`` of
engine thrust, so the vehicle's effective mass-flow constant is
``alpha_eff = alpha / cos(phi)``.  Give ``cant_deg`` and this module divides for you.

Blackmore, Acikmese & Scharf (2010) print alpha = 4.53e-4 s/m, i.e. 1/(225 s * g0),
for six engines canted 27 deg with bounds given as effective thrust; their fuel
figures (about 399 kg on the Acikmese & Ploen 2007 case) only reproduce with
alpha / cos(27 deg) = 5.08e-4 s/m.  Used literally, 4.53e-4 gives about 362 kg.

TOML keys are listed, with their rules, in :data:`KEY_DOCS`.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

G0_M_PER_S2 = 9.80665  # standard gravity, defines Isp in seconds

DISCRETIZATIONS = ("zoh", "foh")

KEY_DOCS: dict[str, str] = {
    "gravity_m_per_s2": "required, 3 floats: gravity vector in the target frame (x east, y north, z up)",
    "wet_mass_kg": "required, float > 0: mass at the start of the plan",
    "dry_mass_kg": "required, float > 0 and < wet_mass_kg: mass with no usable propellant",
    "isp_s": "one of isp_s / alpha_s_per_m, float > 0: engine Isp; alpha = 1/(isp_s * 9.80665)",
    "alpha_s_per_m": "one of isp_s / alpha_s_per_m, float > 0: mass flow per newton of engine-axis thrust",
    "cant_deg": "optional float in [0, 90), default 0: engine cant; alpha is divided by cos(cant_deg) "
    "because thrust bounds are effective (axial) thrust",
    "thrust_min_N": "required, float > 0: lower bound on effective thrust magnitude",
    "thrust_max_N": "required, float > thrust_min_N: upper bound on effective thrust magnitude",
    "position_m": "required, 3 floats: lander position relative to the target",
    "velocity_m_per_s": "required, 3 floats: lander velocity",
    "glide_slope_deg": "optional float in (0, 90): minimum elevation of the lander seen from the "
    "target (from the horizontal), nodes after the first; absent = no glide-slope (and no "
    "altitude) constraint",
    "pointing_max_deg": "optional float in (0, 180]: maximum angle between thrust and +z",
    "speed_max_m_per_s": "optional float > 0: maximum speed (nodes after the first)",
    "planet_rate_rad_per_s": "optional 3 floats: planet angular velocity in the target frame "
    "(adds Coriolis and centrifugal terms)",
    "intervals": "optional int in [5, 2000], default 100: number of discretisation intervals N",
    "discretization": 'optional "zoh" (default) or "foh": how u = T/m and Gamma/m vary inside an interval',
    "tf_s": "optional float > 0: fixed time of flight (else it is searched)",
    "tf_range_s": "optional [lo, hi] with 0 < lo < hi: time-of-flight search range "
    "(default from physics, see tf_search.default_tf_range)",
}

_REQUIRED = ("gravity_m_per_s2", "wet_mass_kg", "dry_mass_kg", "thrust_min_N", "thrust_max_N",
             "position_m", "velocity_m_per_s")


class GfoldProblemError(ValueError):
    """A G-FOLD problem (file or dataclass) breaks a rule; the message names the key."""


def _where(source: str) -> str:
    return f"{source}: " if source else ""


def _as_float(source: str, key: str, value: Any) -> float:
    # bool is an int subclass in Python; `true` is never a sensible mass or thrust.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise GfoldProblemError(
            f"{_where(source)}key '{key}' must be a number, got {type(value).__name__} {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise GfoldProblemError(f"{_where(source)}key '{key}' must be finite, got {value!r}")
    return out


def _as_vector(source: str, key: str, value: Any, length: int = 3) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)):
        raise GfoldProblemError(
            f"{_where(source)}key '{key}' must be a list of {length} numbers, got "
            f"{type(value).__name__} {value!r}")
    if len(value) != length:
        raise GfoldProblemError(
            f"{_where(source)}key '{key}' must have {length} components, got {len(value)}: {list(value)!r}")
    return tuple(_as_float(source, f"{key}[{i}]", v) for i, v in enumerate(value))


@dataclass(frozen=True)
class GfoldProblem:
    """One powered-descent problem in the target frame (x east, y north, z up; SI).

    ``alpha_s_per_m`` is the engine-axis mass-flow constant 1/(Isp g0); the solver uses
    :attr:`alpha_effective_s_per_m` = alpha / cos(cant).  See the module docstring.
    """

    gravity_m_per_s2: tuple[float, float, float]
    wet_mass_kg: float
    dry_mass_kg: float
    alpha_s_per_m: float
    thrust_min_N: float
    thrust_max_N: float
    position_m: tuple[float, float, float]
    velocity_m_per_s: tuple[float, float, float]
    cant_deg: float = 0.0
    glide_slope_deg: float | None = None
    pointing_max_deg: float | None = None
    speed_max_m_per_s: float | None = None
    planet_rate_rad_per_s: tuple[float, float, float] | None = None
    intervals: int = 100
    discretization: str = "zoh"
    tf_s: float | None = None
    tf_range_s: tuple[float, float] | None = None
    # Where the problem came from, for error messages only.
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        s = self.source
        # Normalise sequences to float tuples so the dataclass is hashable and immutable.
        for key in ("gravity_m_per_s2", "position_m", "velocity_m_per_s"):
            object.__setattr__(self, key, _as_vector(s, key, getattr(self, key)))
        if self.planet_rate_rad_per_s is not None:
            object.__setattr__(self, "planet_rate_rad_per_s",
                               _as_vector(s, "planet_rate_rad_per_s", self.planet_rate_rad_per_s))
        for key in ("wet_mass_kg", "dry_mass_kg", "alpha_s_per_m", "thrust_min_N", "thrust_max_N",
                    "cant_deg"):
            object.__setattr__(self, key, _as_float(s, key, getattr(self, key)))
        for key in ("glide_slope_deg", "pointing_max_deg", "speed_max_m_per_s", "tf_s"):
            if getattr(self, key) is not None:
                object.__setattr__(self, key, _as_float(s, key, getattr(self, key)))
        w = _where(s)
        if self.dry_mass_kg <= 0.0:
            raise GfoldProblemError(f"{w}key 'dry_mass_kg' must be > 0, got {self.dry_mass_kg!r}")
        if not self.wet_mass_kg > self.dry_mass_kg:
            raise GfoldProblemError(
                f"{w}key 'dry_mass_kg' must be below wet_mass_kg ({self.wet_mass_kg!r}), got "
                f"{self.dry_mass_kg!r}")
        if self.alpha_s_per_m <= 0.0:
            raise GfoldProblemError(f"{w}key 'alpha_s_per_m' must be > 0, got {self.alpha_s_per_m!r}")
        if self.thrust_min_N <= 0.0:
            raise GfoldProblemError(
                f"{w}key 'thrust_min_N' must be > 0 (lossless convexification needs a positive "
                f"lower bound), got {self.thrust_min_N!r}")
        if not self.thrust_max_N > self.thrust_min_N:
            raise GfoldProblemError(
                f"{w}key 'thrust_min_N' must be below thrust_max_N ({self.thrust_max_N!r}), got "
                f"{self.thrust_min_N!r}")
        if not 0.0 <= self.cant_deg < 90.0:
            raise GfoldProblemError(f"{w}key 'cant_deg' must be in [0, 90), got {self.cant_deg!r}")
        if self.glide_slope_deg is not None and not 0.0 < self.glide_slope_deg < 90.0:
            raise GfoldProblemError(
                f"{w}key 'glide_slope_deg' must be in (0, 90), got {self.glide_slope_deg!r}")
        if self.pointing_max_deg is not None and not 0.0 < self.pointing_max_deg <= 180.0:
            raise GfoldProblemError(
                f"{w}key 'pointing_max_deg' must be in (0, 180], got {self.pointing_max_deg!r}")
        if self.speed_max_m_per_s is not None and self.speed_max_m_per_s <= 0.0:
            raise GfoldProblemError(
                f"{w}key 'speed_max_m_per_s' must be > 0, got {self.speed_max_m_per_s!r}")
        if isinstance(self.intervals, bool) or not isinstance(self.intervals, int):
            raise GfoldProblemError(
                f"{w}key 'intervals' must be an integer, got {type(self.intervals).__name__} "
                f"{self.intervals!r}")
        if not 5 <= self.intervals <= 2000:
            raise GfoldProblemError(f"{w}key 'intervals' must be in [5, 2000], got {self.intervals!r}")
        if self.discretization not in DISCRETIZATIONS:
            raise GfoldProblemError(
                f"{w}key 'discretization' must be one of {DISCRETIZATIONS}, got {self.discretization!r}")
        if self.tf_s is not None and self.tf_s <= 0.0:
            raise GfoldProblemError(f"{w}key 'tf_s' must be > 0, got {self.tf_s!r}")
        if self.tf_range_s is not None:
            lo, hi = _as_vector(s, "tf_range_s", self.tf_range_s, length=2)
            if not 0.0 < lo < hi:
                raise GfoldProblemError(
                    f"{w}key 'tf_range_s' must satisfy 0 < lo < hi, got {[lo, hi]!r}")
            object.__setattr__(self, "tf_range_s", (lo, hi))

    @property
    def alpha_effective_s_per_m(self) -> float:
        """Mass flow per newton of *effective* thrust: alpha / cos(cant)."""
        return self.alpha_s_per_m / math.cos(math.radians(self.cant_deg))

    @property
    def fuel_kg(self) -> float:
        return self.wet_mass_kg - self.dry_mass_kg

    def with_state(self, position_m, velocity_m_per_s, mass_kg: float | None = None) -> "GfoldProblem":
        """The same vehicle and constraints from a new state (position relative to the target)."""
        return replace(self, position_m=tuple(position_m), velocity_m_per_s=tuple(velocity_m_per_s),
                       wet_mass_kg=self.wet_mass_kg if mass_kg is None else float(mass_kg))


def problem_from_mapping(data: dict[str, Any], source: str = "") -> GfoldProblem:
    """Validate a parsed TOML mapping (keys of :data:`KEY_DOCS`) and build the problem."""
    w = _where(source)
    if not isinstance(data, dict):
        raise GfoldProblemError(f"{w}expected a table of keys, got {type(data).__name__}")
    unknown = sorted(set(data) - set(KEY_DOCS))
    if unknown:
        raise GfoldProblemError(
            f"{w}unknown key '{unknown[0]}' (allowed keys: {', '.join(KEY_DOCS)})")
    for key in _REQUIRED:
        if key not in data:
            raise GfoldProblemError(f"{w}missing required key '{key}' ({KEY_DOCS[key]})")
    has_isp, has_alpha = "isp_s" in data, "alpha_s_per_m" in data
    if has_isp == has_alpha:
        raise GfoldProblemError(
            f"{w}give exactly one of keys 'isp_s' and 'alpha_s_per_m', got "
            f"{'both' if has_isp else 'neither'}")
    if has_isp:
        isp = _as_float(source, "isp_s", data["isp_s"])
        if isp <= 0.0:
            raise GfoldProblemError(f"{w}key 'isp_s' must be > 0, got {isp!r}")
        alpha = 1.0 / (isp * G0_M_PER_S2)
    else:
        alpha = data["alpha_s_per_m"]
    kwargs = {k: v for k, v in data.items() if k not in ("isp_s", "alpha_s_per_m")}
    if "intervals" in kwargs and not isinstance(kwargs["intervals"], int):
        raise GfoldProblemError(
            f"{w}key 'intervals' must be an integer, got {type(kwargs['intervals']).__name__} "
            f"{kwargs['intervals']!r}")
    if "discretization" in kwargs and not isinstance(kwargs["discretization"], str):
        raise GfoldProblemError(
            f"{w}key 'discretization' must be a string, got {kwargs['discretization']!r}")
    return GfoldProblem(alpha_s_per_m=alpha, source=source, **kwargs)


def load_problem(path: str | Path) -> GfoldProblem:
    """Read and validate a G-FOLD problem TOML file; errors name the file and the key."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise GfoldProblemError(f"{path}: cannot read problem file ({exc.strerror or exc})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise GfoldProblemError(f"{path}: not valid TOML ({exc})") from None
    return problem_from_mapping(data, source=str(path))
