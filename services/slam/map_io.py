"""Cone map files: JSON, one object per cone, with covariance and sightings.

Format (version 1)::

    {"format": "fsd-cone-map", "version": 1, "frame": "enu", "stamp_ns": 123,
     "cones": [{"id": 0, "x": 1.5, "y": -2.0, "cov": [[sxx, sxy], [sxy, syy]],
                "colour": "BLUE", "sightings": 42}, ...]}

x, y in metres in `frame` (enu: the estimator's frame, origin the first GNSS fix); cov in m^2 (symmetric,
positive definite); colour one of the ConeColour names (UNKNOWN, BLUE, YELLOW, ORANGE, BIG_ORANGE).
"""

from __future__ import annotations

import json
import math
import os
from typing import Any

import numpy as np

from schemas import Header
from schemas.enums import ConeColour
from schemas.messages import ConeMap
from services.slam.config import SlamError

FORMAT = "fsd-cone-map"
VERSION = 1


def map_to_json(cone_map: ConeMap) -> str:
    cones = [
        {"id": int(i), "x": float(xy[0]), "y": float(xy[1]), "cov": np.asarray(c, float).round(12).tolist(),
         "colour": ConeColour(int(col)).name, "sightings": int(n)}
        for i, xy, c, col, n in zip(cone_map.ids, cone_map.xy, cone_map.cov, cone_map.colour, cone_map.sightings,
                                    strict=True)
    ]
    head = json.dumps({"format": FORMAT, "version": VERSION, "frame": "enu",
                       "stamp_ns": int(cone_map.header.stamp)})[:-1]
    body = ",\n  ".join(json.dumps(c) for c in cones)
    return f'{head}, "cones": [\n  {body}\n]}}\n' if cones else f'{head}, "cones": []}}\n'


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SlamError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _cone(c: Any, n: int) -> tuple[int, float, float, np.ndarray, int, int]:
    where = f"cones[{n}]"
    if not isinstance(c, dict):
        raise SlamError(f"{where}: expected an object")
    for key in ("id", "x", "y", "cov", "colour", "sightings"):
        if key not in c:
            raise SlamError(f"{where}.{key}: missing")
    cid, sightings = c["id"], c["sightings"]
    if isinstance(cid, bool) or not isinstance(cid, int) or not 0 <= cid < 2**32:
        raise SlamError(f"{where}.id: expected an integer in [0, 2^32), got {cid!r}")
    if isinstance(sightings, bool) or not isinstance(sightings, int) or not 0 <= sightings < 2**32:
        raise SlamError(f"{where}.sightings: expected a non-negative integer, got {sightings!r}")
    cov = c["cov"]
    if not (isinstance(cov, list) and len(cov) == 2 and all(isinstance(r, list) and len(r) == 2 for r in cov)):
        raise SlamError(f"{where}.cov: expected [[sxx, sxy], [syx, syy]]")
    m = np.array([[_num(v, f"{where}.cov") for v in row] for row in cov])
    if not np.allclose(m, m.T, atol=1e-12) or m[0, 0] <= 0 or np.linalg.det(m) <= 0:
        raise SlamError(f"{where}.cov: not symmetric positive definite")
    try:
        colour = ConeColour[c["colour"]] if isinstance(c["colour"], str) else None
    except KeyError:
        colour = None
    if colour is None:
        raise SlamError(f"{where}.colour: expected one of {[x.name for x in ConeColour]}, got {c['colour']!r}")
    return cid, _num(c["x"], f"{where}.x"), _num(c["y"], f"{where}.y"), m, int(colour), sightings


def map_from_json(text: str) -> ConeMap:
    """Parse and validate a map document; SlamError names the first bad field."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise SlamError(f"not JSON: {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise SlamError(f"format: expected {FORMAT!r}")
    if doc.get("version") != VERSION:
        raise SlamError(f"version: expected {VERSION}, got {doc.get('version')!r}")
    if doc.get("frame", "enu") != "enu":
        raise SlamError(f"frame: expected 'enu', got {doc.get('frame')!r}")
    stamp = doc.get("stamp_ns", 0)
    if isinstance(stamp, bool) or not isinstance(stamp, int) or stamp < 0:
        raise SlamError(f"stamp_ns: expected a non-negative integer, got {stamp!r}")
    cones = doc.get("cones")
    if not isinstance(cones, list):
        raise SlamError("cones: expected a list")
    rows = [_cone(c, n) for n, c in enumerate(cones)]
    ids = [r[0] for r in rows]
    if len(set(ids)) != len(ids):
        raise SlamError("cones: duplicate ids")
    n = len(rows)
    return ConeMap(header=Header(stamp), ids=np.array(ids, np.uint32),
                   xy=np.array([[r[1], r[2]] for r in rows], float).reshape(n, 2),
                   cov=np.array([r[3] for r in rows], float).reshape(n, 2, 2),
                   colour=np.array([r[4] for r in rows], np.uint8), sightings=np.array([r[5] for r in rows], np.uint32))


def save_map(path: str | os.PathLike, cone_map: ConeMap) -> None:
    with open(path, "w", encoding="utf-8") as f:
        f.write(map_to_json(cone_map))


def load_map(path: str | os.PathLike) -> ConeMap:
    try:
        with open(path, encoding="utf-8") as f:
            return map_from_json(f.read())
    except OSError as e:
        raise SlamError(f"{path}: {e.strerror}") from None


def truth_map(xy: np.ndarray, colour: np.ndarray, sigma_m: float = 0.02) -> ConeMap:
    """A map from known cone positions (a track file or the simulator's truth), with a nominal sigma."""
    n = len(xy)
    return ConeMap(ids=np.arange(n, dtype=np.uint32), xy=np.asarray(xy, float).reshape(n, 2),
                   cov=np.tile(np.eye(2) * sigma_m**2, (n, 1, 1)), colour=np.asarray(colour, np.uint8),
                   sightings=np.zeros(n, np.uint32))
