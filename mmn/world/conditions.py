"""The conditions of each traversal: date and time, the sun over Oxford, sky, season and camera."""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..utils import derive_seed, rng
from .config import CONDITION_LIBRARY, OXFORD_LAT_LON, WorldConfig


#: Season names -> the value :meth:`mmn.scene.City.scene` takes (0 summer ... 1 winter).
SEASONS = {"summer": 0.0, "spring": 0.35, "autumn": 0.6, "winter": 1.0}


@dataclass(frozen=True)
class Conditions:
    """The conditions of one traversal (written to ``ground_truth/<run>/conditions.json``)."""

    name: str
    run: str                        # the run folder name (RobotCar style, the start time in UTC)
    start_unix_us: int
    season: str
    season_value: float             # mmn.scene's season: 0 = summer foliage ... 1 = bare winter trees
    sun_azimuth_deg: float          # from north, clockwise (towards east)
    sun_elevation_deg: float
    cloud_cover: float
    overcast: float
    haze: float
    exposure_key: float
    max_exposure: float
    max_gain: float
    white_balance: tuple
    cloud_seed: int
    traversal_seed: int
    speed_mps: float
    lateral_bias_m: float

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


def sun_position(when_utc: _dt.datetime, lat_deg: float = OXFORD_LAT_LON[0],
                 lon_deg: float = OXFORD_LAT_LON[1]) -> tuple[float, float]:
    """Solar (azimuth from north clockwise, elevation) in degrees (low-precision almanac, ~0.1 deg)."""
    jd = when_utc.timestamp() / 86400.0 + 2440587.5
    n = jd - 2451545.0
    L = (280.460 + 0.9856474 * n) % 360.0
    g = math.radians((357.528 + 0.9856003 * n) % 360.0)
    lam = math.radians(L + 1.915 * math.sin(g) + 0.020 * math.sin(2 * g))
    eps = math.radians(23.439 - 4e-7 * n)
    ra = math.atan2(math.cos(eps) * math.sin(lam), math.cos(lam))
    dec = math.asin(math.sin(eps) * math.sin(lam))
    gmst_h = (18.697374558 + 24.06570982441908 * n) % 24.0
    ha = math.radians(gmst_h * 15.0 + lon_deg) - ra
    lat = math.radians(lat_deg)
    el = math.asin(math.sin(lat) * math.sin(dec) + math.cos(lat) * math.cos(dec) * math.cos(ha))
    az = math.atan2(-math.sin(ha), math.tan(dec) * math.cos(lat) - math.sin(lat) * math.cos(ha))
    return math.degrees(az) % 360.0, math.degrees(el)


def _time_for_elevation(date: _dt.date, elevation_deg: float) -> float:
    """The afternoon hour (UTC) at which the sun sinks to ``elevation_deg`` (bisection)."""
    lo, hi = 12.0, 22.0
    for _ in range(50):
        mid = (lo + hi) / 2
        when = _dt.datetime(date.year, date.month, date.day, tzinfo=_dt.timezone.utc) + \
            _dt.timedelta(hours=mid)
        if sun_position(when)[1] > elevation_deg:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def plan_conditions(config: WorldConfig, seed: int) -> list[Conditions]:
    """The conditions of every traversal: dates in increasing order, so run names sort by index."""
    out: list[Conditions] = []
    current = _dt.date(2014, 5, 6)
    for i, name in enumerate(config.conditions):
        spec = CONDITION_LIBRARY[name]
        g = rng(seed, "conditions", i)
        year = current.year + (1 if spec["month"] < current.month or
                               (spec["month"] == current.month and current.day >= 20) else 0)
        day = int(g.integers(1, 29))
        if year == current.year and spec["month"] == current.month:
            day = int(g.integers(current.day + 1, 29))
        date = _dt.date(year, spec["month"], day)
        current = date
        if "sun_elevation_deg" in spec:
            hour = _time_for_elevation(date, spec["sun_elevation_deg"] + g.uniform(-0.5, 0.5))
        else:
            hour = spec["hour"] + g.uniform(-0.4, 0.4)
        start = _dt.datetime(date.year, date.month, date.day, tzinfo=_dt.timezone.utc) + \
            _dt.timedelta(seconds=int(round(hour * 3600)))
        az, el = sun_position(start)
        wb_jitter = g.normal(0.0, 0.03, size=2)
        warm = 0.10 if el < 8 else 0.0                  # dusk: camera white balance leaves it warm
        wb = (float(1.0 + wb_jitter[0] + warm), 1.0, float(1.0 + wb_jitter[1] - warm))
        lo, hi = config.drive.speed_mps
        out.append(Conditions(
            name=name, run=start.strftime("%Y-%m-%d-%H-%M-%S"),
            start_unix_us=int(start.timestamp()) * 1_000_000 + int(g.integers(0, 1_000_000)),
            season=spec["season"], season_value=SEASONS[spec["season"]],
            sun_azimuth_deg=float(az), sun_elevation_deg=float(el),
            cloud_cover=float(np.clip(spec["cloud_cover"] + g.uniform(-0.05, 0.05), 0, 1)),
            overcast=float(spec["overcast"]), haze=float(spec["haze"]),
            exposure_key=float(spec.get("exposure_key", 0.16)),
            max_exposure=float(spec.get("max_exposure", 4.0)),   # the camera's limits: beyond
            max_gain=float(spec.get("max_gain", 2.0)), white_balance=wb,  # them, images darken
            cloud_seed=int(derive_seed(seed, "clouds", i) % (2 ** 31)),
            traversal_seed=int(derive_seed(seed, "traversal", i) % (2 ** 31)),
            speed_mps=float(g.uniform(lo, hi)),
            lateral_bias_m=float(g.uniform(-1, 1) * config.drive.lateral_bias_m)))
    names = [c.run for c in out]
    if len(set(names)) != len(names):  # pragma: no cover - dates strictly increase
        raise ConfigError("two traversals got the same run name")
    return out
