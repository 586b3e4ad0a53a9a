"""Synthetic street scenes ray-cast with a 64-beam spinning LiDAR, written in the SemanticKITTI layout.

The zero-download default data set. Every scan is a deterministic function of ``(seed, split, index)``:
a straight street (road with a dashed lane marking, optional parking lanes, curbed sidewalks, terrain
strips, an optional cross street) lined with buildings, fences, trees (trunk + canopy), bushes, poles
with traffic signs, and cars, trucks, people and cyclists, built from boxes, vertical cylinders and
ellipsoids. Rays of a sensor 1.73 m above the road (64 beams, -25°..+3°, 2048 azimuth steps) keep their
nearest hit; returns get range noise, random drop-outs (more at long range) and a per-material
intensity. Labels are raw SemanticKITTI ids (moving objects partly 252..255, lane marks 60, a few
unlabelled 0) with instance ids for objects, so the SemanticKITTI reader, label map and cache apply
unchanged. Geometry is class-distinctive and consistent (learnable), varied by seed. numpy-only.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from lidarseg_cli.datasets.base import (
    DATA_ENV,
    PrepareCommand,
    PrepareOption,
    ScanRef,
    default_roots,
    split_sequences,
    write_kitti_scan,
)
from lidarseg_cli.datasets.semantickitti import INFO as KITTI_INFO
from lidarseg_cli.datasets.semantickitti import SemanticKittiOptions, check_root, list_kitti_scans
from lidarseg_cli.datasets.spec import DatasetSpec
from lidarseg_cli.io.atomic import replacing

GENERATOR_VERSION = 1
"""Bumped whenever the generated scans change; a data set made by another version is regenerated."""

SPLIT_SEQUENCES: dict[str, str] = {"train": "00", "val": "01", "test": "02"}
_SPLIT_CODE = {"train": 0, "val": 1, "test": 2}

# raw SemanticKITTI ids used by the generator
UNLABELLED, CAR, TRUCK, PERSON, BICYCLIST = 0, 10, 18, 30, 31
MOVING_CAR, MOVING_BICYCLIST, MOVING_PERSON = 252, 253, 254
ROAD, PARKING, SIDEWALK, BUILDING, FENCE = 40, 44, 48, 50, 51
LANE_MARKING, VEGETATION, TRUNK, TERRAIN, POLE, SIGN = 60, 70, 71, 72, 80, 81


@dataclass(frozen=True)
class Sensor:
    """Spinning LiDAR model (HDL-64E-like)."""

    beams: int = 64
    elev_min_deg: float = -25.0
    elev_max_deg: float = 3.0
    azimuth_steps: int = 2048
    height: float = 1.73
    min_range: float = 1.5
    max_range: float = 80.0
    range_noise: float = 0.015
    drop_prob: float = 0.01
    far_drop_prob: float = 0.12


@dataclass
class _Prim:
    kind: str  # "box" | "cyl" | "ell"
    params: tuple[float, ...]
    raw: int
    instance: int
    intensity: float


class _Caster:
    """Depth buffer over the (beam, azimuth) ray grid; primitives are tested only on the rays they can hit."""

    def __init__(self, s: Sensor) -> None:
        self.s = s
        self.el = np.deg2rad(np.linspace(s.elev_min_deg, s.elev_max_deg, s.beams))
        self.az = np.arange(s.azimuth_steps) * (2 * np.pi / s.azimuth_steps) - np.pi
        ce = np.cos(self.el)[:, None]
        self.d = np.stack(
            [
                ce * np.cos(self.az)[None],
                ce * np.sin(self.az)[None],
                np.broadcast_to(np.sin(self.el)[:, None], (s.beams, s.azimuth_steps)),
            ],
            axis=-1,
        )
        self.t = np.full((s.beams, s.azimuth_steps), np.inf)
        self.raw = np.zeros((s.beams, s.azimuth_steps), np.uint32)
        self.inten = np.zeros((s.beams, s.azimuth_steps), np.float32)

    def _block(self, cx: float, cy: float, radius: float, zlo: float, zhi: float) -> tuple[slice, np.ndarray]:
        n = self.s.azimuth_steps
        dist = float(np.hypot(cx, cy))
        step = 2 * np.pi / n
        if dist <= radius + 0.2:
            cols = np.arange(n)
            dmin = 0.2
        else:
            half = np.arcsin(min(1.0, radius / dist))
            az = np.arctan2(cy, cx)
            c0 = int(np.floor((az - half + np.pi) / step)) - 1
            c1 = int(np.ceil((az + half + np.pi) / step)) + 1
            cols = np.arange(c0, c1 + 1) % n
            dmin = dist - radius
        dmax = dist + radius
        lo = min(np.arctan2(zlo, dmin), np.arctan2(zlo, dmax))
        hi = max(np.arctan2(zhi, dmin), np.arctan2(zhi, dmax))
        r0 = max(0, int(np.searchsorted(self.el, lo)) - 1)
        r1 = min(len(self.el), int(np.searchsorted(self.el, hi)) + 1)
        return slice(r0, r1), cols

    def _commit(self, rows: slice, cols: np.ndarray, t: np.ndarray, p: _Prim) -> None:
        cur = self.t[rows][:, cols]
        hit = t < cur
        if not hit.any():
            return
        self.t[rows, cols] = np.where(hit, t, cur)
        self.raw[rows, cols] = np.where(hit, np.uint32(p.raw | (p.instance << 16)), self.raw[rows][:, cols])
        self.inten[rows, cols] = np.where(hit, np.float32(p.intensity), self.inten[rows][:, cols])

    def add(self, p: _Prim) -> None:
        if p.kind == "box":
            cx, cy, cz, hx, hy, hz, yaw = p.params
            rows, cols = self._block(cx, cy, float(np.hypot(hx, hy)), cz - hz, cz + hz)
            d = self.d[rows][:, cols]
            c, s = np.cos(yaw), np.sin(yaw)
            o = np.array([-(c * cx + s * cy), -(-s * cx + c * cy), -cz])
            dl = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], axis=-1)
            half = np.array([hx, hy, hz])
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / dl
                t1 = (-half - o) * inv
                t2 = (half - o) * inv
            tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
            tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
            t = np.where((tmax >= tmin) & (tmin > 0), tmin, np.inf)
        elif p.kind == "cyl":
            cx, cy, r, z0, z1 = p.params
            rows, cols = self._block(cx, cy, r, z0, z1)
            d = self.d[rows][:, cols]
            a = d[..., 0] ** 2 + d[..., 1] ** 2
            b = d[..., 0] * cx + d[..., 1] * cy
            disc = b * b - a * (cx * cx + cy * cy - r * r)
            with np.errstate(invalid="ignore", divide="ignore"):
                t = (b - np.sqrt(disc)) / a
            z = t * d[..., 2]
            t = np.where((disc > 0) & (t > 0) & (z >= z0) & (z <= z1), t, np.inf)
        else:
            cx, cy, cz, ax, ay, az_, yaw = p.params
            rows, cols = self._block(cx, cy, max(ax, ay), cz - az_, cz + az_)
            d = self.d[rows][:, cols]
            c, s = np.cos(yaw), np.sin(yaw)
            scale = np.array([ax, ay, az_])
            o = np.array([-(c * cx + s * cy), -(-s * cx + c * cy), -cz]) / scale
            dl = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], axis=-1) / scale
            qa = (dl * dl).sum(-1)
            qb = (dl * o).sum(-1)
            disc = qb * qb - qa * (float(o @ o) - 1.0)
            with np.errstate(invalid="ignore"):
                t = (-qb - np.sqrt(disc)) / qa
            t = np.where((disc > 0) & (t > 0), t, np.inf)
        self._commit(rows, cols, t, p)


@dataclass
class _Street:
    left: float  # road edge y (left, > 0)
    right: float  # road edge y (right, < 0)
    centre: float
    parking: tuple[float, float]  # width per side (left, right)
    sidewalk: tuple[float, float]
    terrain: tuple[float, float]
    cross: tuple[float, float] | None  # (x centre, half width) of a cross street


def _ground(caster: _Caster, st: _Street) -> None:
    """Analytic ground: road (+ lane marks), parking, curbed sidewalk, bumpy terrain, by hit position."""
    with np.errstate(invalid="ignore"):
        _ground_hits(caster, st)


def _ground_hits(caster: _Caster, st: _Street) -> None:
    h = caster.s.height
    dz = caster.d[..., 2]
    down = dz < -1e-3
    with np.errstate(divide="ignore"):
        t0 = np.where(down, -h / dz, np.inf)
    x0 = caster.d[..., 0] * t0
    y0 = caster.d[..., 1] * t0

    def regions(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        out = np.full(x.shape, TERRAIN, np.uint32)
        for side, edge in ((0, st.left), (1, st.right)):
            sign = 1.0 if side == 0 else -1.0
            off = (y - edge) * sign  # distance beyond the road edge on this side
            park, walk = st.parking[side], st.sidewalk[side]
            on_side = off >= 0
            out = np.where(on_side & (off < park), PARKING, out)
            out = np.where(on_side & (off >= park) & (off < park + walk), SIDEWALK, out)
        out = np.where((y < st.left) & (y > st.right), ROAD, out)
        if st.cross is not None:
            out = np.where(np.abs(x - st.cross[0]) < st.cross[1], ROAD, out)
        return out

    reg = regions(x0, y0)
    lift = np.where(reg == SIDEWALK, 0.15, np.where(reg == TERRAIN, 0.08, 0.0))
    lift = lift + np.where(reg == TERRAIN, 0.05 * np.sin(0.7 * x0) * np.cos(0.9 * y0), 0.0)
    with np.errstate(divide="ignore"):
        t = np.where(down, (-h + lift) / dz, np.inf)
    x, y = caster.d[..., 0] * t, caster.d[..., 1] * t
    reg = regions(x, y)
    lane = (reg == ROAD) & (np.abs(y - st.centre) < 0.12) & (np.mod(x, 9.0) < 3.0)
    reg = np.where(lane, LANE_MARKING, reg)
    base = {ROAD: 0.12, LANE_MARKING: 0.75, PARKING: 0.24, SIDEWALK: 0.32, TERRAIN: 0.42}
    inten = np.zeros(reg.shape, np.float32)
    for k, v in base.items():
        inten[reg == k] = v
    hit = t < caster.t
    caster.t = np.where(hit, t, caster.t)
    caster.raw = np.where(hit, reg, caster.raw).astype(np.uint32)
    caster.inten = np.where(hit, inten, caster.inten).astype(np.float32)


def _slots(
    rng: np.random.Generator,
    lengths: Callable[[], float],
    gap: tuple[float, float],
    p: float,
    blocked: Callable[[float, float], bool],
    span: float = 62.0,
) -> list[tuple[float, float]]:
    """Non-overlapping (x centre, length) placements along a band, skipping blocked x ranges."""
    out = []
    x = -span + rng.uniform(0, gap[1])
    while x < span:
        length = lengths()
        if rng.random() < p and not blocked(x, x + length):
            out.append((x + length / 2, length))
        x += length + rng.uniform(*gap)
    return out


def _kinds(
    rng: np.random.Generator, slots: list[tuple[float, float]], required: list[str], choices: list[str]
) -> list[str]:
    """A kind per slot: random from ``choices``, with each ``required`` kind on the slots nearest the sensor."""
    kinds = [str(rng.choice(choices)) for _ in slots]
    order = np.argsort([abs(x) for x, _ in slots], kind="stable")
    for kind, j in zip(required, order, strict=False):
        kinds[int(j)] = kind
    return kinds


def generate_scan(seed: int | list[int], sensor: Sensor | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One synthetic scan: points float32 [N, 4] (x, y, z, remission) and raw uint32 label words [N]."""
    s = sensor or Sensor()
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    h = s.height
    g = -h  # ground z
    width = rng.uniform(7.0, 12.0)
    centre = rng.uniform(-width / 4, width / 4)
    park = [2.5 if rng.random() < 0.5 else 0.0 for _ in range(2)]
    if not any(park):
        park[int(rng.integers(2))] = 2.5
    st = _Street(
        left=centre + width / 2, right=centre - width / 2, centre=centre, parking=(park[0], park[1]),
        sidewalk=(rng.uniform(2.0, 4.0), rng.uniform(2.0, 4.0)), terrain=(rng.uniform(3.0, 8.0), rng.uniform(3.0, 8.0)),
        cross=(float(rng.choice([-1, 1]) * rng.uniform(18, 40)), rng.uniform(3.5, 5.0)) if rng.random() < 0.4 else None,
    )  # fmt: skip

    def in_cross(a: float, b: float, margin: float = 1.0) -> bool:
        return (
            st.cross is not None and b > st.cross[0] - st.cross[1] - margin and a < st.cross[0] + st.cross[1] + margin
        )

    prims: list[_Prim] = []
    inst = iter(range(1, 1 << 15))

    def add_box(
        x: float, y: float, z0: float, length: float, w: float, hgt: float, yaw: float, raw: int, i: int, inten: float
    ) -> None:
        prims.append(_Prim("box", (x, y, z0 + hgt / 2, length / 2, w / 2, hgt / 2, yaw), raw, i, inten))

    # buildings and the terrain strip (trees, bushes, fences), per side
    for side in (0, 1):
        sign = 1.0 if side == 0 else -1.0
        edge = st.left if side == 0 else st.right
        walk0 = edge + sign * st.parking[side]
        terr0 = walk0 + sign * st.sidewalk[side]
        front = terr0 + sign * st.terrain[side]
        for x, length in _slots(rng, lambda: rng.uniform(10, 30), (0.5, 6.0), 0.9, in_cross):
            depth = rng.uniform(8, 15)
            hgt = rng.uniform(6, 18)
            y = front + sign * (rng.uniform(0, 1.5) + depth / 2)
            add_box(x, y, g, length, depth, hgt, 0.0, BUILDING, 0, rng.uniform(0.25, 0.45))
        mid = terr0 + sign * st.terrain[side] / 2
        slots = _slots(rng, lambda: rng.uniform(4, 12), (1.0, 8.0), 0.75, in_cross)
        for (x, length), kind in zip(
            slots, _kinds(rng, slots, ["fence", "tree"], ["tree", "tree", "bush", "fence"]), strict=True
        ):
            if kind == "fence":
                y = front - sign * rng.uniform(0.3, 0.8)
                add_box(x, y, g, length, 0.1, rng.uniform(1.1, 1.9), 0.0, FENCE, 0, 0.55)
            elif kind == "bush":
                a = rng.uniform(0.6, 1.4)
                prims.append(
                    _Prim(
                        "ell",
                        (x, mid, g + 0.2, a, a * rng.uniform(0.7, 1.0), rng.uniform(0.5, 0.9), 0.0),
                        VEGETATION,
                        0,
                        0.45,
                    )
                )
            else:
                r = rng.uniform(0.15, 0.3)
                top = g + rng.uniform(2.0, 3.0)
                prims.append(_Prim("cyl", (x, mid, r, g, top + 0.5), TRUNK, 0, 0.22))
                a, c = rng.uniform(1.6, 2.8), rng.uniform(1.4, 2.6)
                prims.append(_Prim("ell", (x, mid, top + c * 0.9, a, a, c, 0.0), VEGETATION, 0, 0.45))
        # curb band: poles, some carrying a traffic sign
        curb = walk0 + sign * 0.4
        slots = _slots(rng, lambda: 0.3, (6.0, 20.0), 0.8, in_cross)
        for (x, _), kind in zip(slots, _kinds(rng, slots, ["sign", "pole"], ["pole", "sign"]), strict=True):
            hgt = rng.uniform(4.0, 7.5) if kind == "pole" else rng.uniform(2.6, 3.2)
            prims.append(_Prim("cyl", (x, curb, rng.uniform(0.07, 0.12), g, g + hgt), POLE, 0, 0.35))
            if kind == "sign":
                size = rng.uniform(0.6, 0.9)
                add_box(x + 0.1, curb, g + hgt - size, 0.06, size, size, 0.0, SIGN, 0, 0.95)
        # sidewalk band: people
        walk_mid = walk0 + sign * (0.9 + 0.5 * (st.sidewalk[side] - 1.0))
        slots = _slots(rng, lambda: 0.7, (2.0, 12.0), 0.5, lambda a, b: False)
        for (x, _), kind in zip(slots, _kinds(rng, slots, ["person"], ["person", "none"]), strict=True):
            if kind == "none":
                continue
            hgt = rng.uniform(1.55, 1.9)
            raw = MOVING_PERSON if rng.random() < 0.5 else PERSON
            prims.append(
                _Prim(
                    "ell",
                    (
                        x,
                        walk_mid + rng.uniform(-0.4, 0.4),
                        g + 0.15 + hgt / 2,
                        0.22,
                        0.28,
                        hgt / 2,
                        rng.uniform(0, np.pi),
                    ),
                    raw,
                    next(inst),
                    0.30,
                )
            )
        # parked cars
        if st.parking[side] > 0:
            y = edge + sign * st.parking[side] / 2
            for x, length in _slots(rng, lambda: rng.uniform(3.9, 4.8), (0.8, 6.0), 0.6, lambda a, b: False):
                _car(prims, rng, x, y, length, rng.normal(0, 0.04), CAR, next(inst))
    # road lanes: cars, trucks, cyclists
    lanes = np.arange(st.right + 1.75, st.left - 1.0, 3.5)
    road: list[tuple[float, float, int]] = []
    for k, ly in enumerate(lanes):
        ego = abs(ly) < 1.75

        def blocked(a: float, b: float, ego: bool = ego) -> bool:
            return ego and b > -7.0 and a < 7.0

        road += [(x, length, k) for x, length in _slots(rng, lambda: 11.0, (2.0, 14.0), 0.55, blocked)]
    kinds = _kinds(
        rng, [(x, n) for x, n, _ in road], ["truck", "cyclist", "car"], ["car", "car", "car", "truck", "cyclist"]
    )
    for (x, _, k), kind in zip(road, kinds, strict=True):
        ly = float(lanes[k])
        edge_lane = k in (0, len(lanes) - 1)
        if kind == "cyclist":
            y = ly + (1.0 if ly > centre else -1.0) * (1.2 if edge_lane else 0.0)
            raw = MOVING_BICYCLIST if rng.random() < 0.5 else BICYCLIST
            i = next(inst)
            yaw = rng.normal(0, 0.05)
            add_box(x, y, g + 0.05, 1.75, 0.5, 0.95, yaw, raw, i, 0.28)
            prims.append(_Prim("ell", (x, y, g + 1.35, 0.32, 0.25, 0.42, yaw), raw, i, 0.28))
        elif kind == "truck":
            i = next(inst)
            tl = rng.uniform(6.5, 9.5)
            tw = rng.uniform(2.4, 2.6)
            add_box(x - 1.2, ly, g + 0.6, tl, tw, rng.uniform(2.6, 3.4), 0.0, TRUCK, i, rng.uniform(0.3, 0.5))
            add_box(x - 1.2 + tl / 2 + 1.1, ly, g + 0.4, 2.0, tw, 2.4, 0.0, TRUCK, i, 0.35)
        else:
            raw = MOVING_CAR if rng.random() < 0.5 else CAR
            _car(prims, rng, x, ly + rng.normal(0, 0.2), rng.uniform(3.9, 4.8), rng.normal(0, 0.03), raw, next(inst))
    caster = _Caster(s)
    _ground(caster, st)
    for p in prims:
        caster.add(p)
    return _returns(caster, rng, float(rng.uniform(-0.26, 0.26)))


def _car(
    prims: list[_Prim], rng: np.random.Generator, x: float, y: float, length: float, yaw: float, raw: int, i: int
) -> None:
    g = -Sensor.height
    w = rng.uniform(1.7, 1.9)
    paint = float(rng.uniform(0.1, 0.6))
    prims.append(_Prim("box", (x, y, g + 0.6, length / 2, w / 2, 0.4, yaw), raw, i, paint))
    cl = length * 0.55
    prims.append(_Prim("box", (x - 0.1 * length, y, g + 1.25, cl / 2, w * 0.45, 0.27, yaw), raw, i, paint))


def _returns(caster: _Caster, rng: np.random.Generator, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Turn the depth buffer into noisy returns, rotated by the street's yaw."""
    s = caster.s
    t = caster.t
    valid = (t > s.min_range) & (t < s.max_range)
    pdrop = s.drop_prob + s.far_drop_prob * (np.minimum(t, s.max_range) / s.max_range) ** 2
    valid &= rng.random(t.shape) >= pdrop
    rng_t = t[valid] + rng.normal(0, s.range_noise, int(valid.sum()))
    d = caster.d[valid]
    xyz = d * rng_t[:, None]
    c, sn = np.cos(yaw), np.sin(yaw)
    x = c * xyz[:, 0] - sn * xyz[:, 1]
    y = sn * xyz[:, 0] + c * xyz[:, 1]
    inten = np.clip(caster.inten[valid] + rng.normal(0, 0.03, rng_t.shape[0]), 0.0, 1.0)
    raw = caster.raw[valid].astype(np.uint32)
    raw[rng.random(raw.shape[0]) < 0.002] = UNLABELLED  # a few unlabelled points, as in the real data
    points = np.stack([x, y, xyz[:, 2], inten], axis=1).astype(np.float32)
    return points, raw


# ------------------------------------------------------------------------------------------------
# the on-disk data set


class SyntheticConfig(BaseModel):
    """Size and seed of the generated synthetic data set (``[dataset.synthetic]``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    train_scans: int = Field(48, ge=1)
    val_scans: int = Field(8, ge=1)
    test_scans: int = Field(4, ge=0)
    seed: int = Field(0, ge=0)


class SyntheticOptions(SemanticKittiOptions):
    """The synthetic data set's own ``[dataset]`` keys: SemanticKITTI's (its layout) and ``synthetic``."""

    synthetic: SyntheticConfig = Field(default_factory=SyntheticConfig)


def labels_folder(cfg: Any, split: str) -> str:
    """The label folder of the generated sequences (``dataset.labels``); also a split's cache tag."""
    return SyntheticOptions.of(cfg).labels


def default_root() -> Path:
    """``user_data_dir("lidarseg")/synthetic``."""
    import platformdirs

    return Path(platformdirs.user_data_dir("lidarseg")) / "synthetic"


def data_root(cfg: Any) -> Path:
    """Where the synthetic data set lives (or is generated): ``--root`` / ``dataset.root``; else
    ``$LIDARSEG_DATA/synthetic`` when that variable is set, ``./data/synthetic`` when it exists, and
    otherwise the user data dir (:func:`default_root`)."""
    if cfg.root:
        return Path(cfg.root).expanduser()
    places = default_roots("synthetic")
    existing = [path for _, path in places if path.exists()]
    if existing:
        return existing[0]
    return places[0][1] if os.environ.get(DATA_ENV) else default_root()


def resolve_root(cfg: Any) -> Path:
    """The synthetic data set's root (:func:`data_root`), validated as a SemanticKITTI layout."""
    return check_root(data_root(cfg), "synthetic")


def _manifest(cfg: Any) -> dict[str, Any]:
    syn = SyntheticOptions.of(cfg).synthetic
    return {
        "generator_version": GENERATOR_VERSION, "seed": syn.seed,
        "scans": {"train": syn.train_scans, "val": syn.val_scans, "test": syn.test_scans},
        "sequences": SPLIT_SEQUENCES,
    }  # fmt: skip


def _scan_task(args: tuple[int, str, int, str]) -> None:
    seed, split, index, root = args
    points, raw = generate_scan([seed, _SPLIT_CODE[split], index])
    seq = Path(root) / "sequences" / SPLIT_SEQUENCES[split]
    write_kitti_scan(points, raw, seq / "velodyne" / f"{index:06d}.bin", seq / "labels" / f"{index:06d}.label")


def ensure_synthetic(cfg: Any, *, workers: int = 1, progress: Callable[[str, int], Any] | None = None) -> Path:
    """Generate the synthetic data set under ``cfg.root`` (or the default root) unless it is current.

    Current = its ``synthetic.json`` manifest equals this config (generator version, seed, scan
    counts). Scans are deterministic per (seed, split, index): with the same seed only missing scans are
    written and surplus ones removed; a new seed or generator version rewrites everything. Returns
    the root.
    """
    root = data_root(cfg)
    manifest_path = root / "synthetic.json"
    want = _manifest(cfg)
    have: dict[str, Any] | None = None
    if manifest_path.exists():
        try:
            have = json.loads(manifest_path.read_text())
        except (OSError, ValueError):
            have = None
    if have == want:
        return root
    same_content = (
        bool(have)
        and have.get("generator_version") == GENERATOR_VERSION
        and have.get("seed") == SyntheticOptions.of(cfg).synthetic.seed
    )
    tasks: list[tuple[int, str, int, str]] = []
    for split, count in want["scans"].items():
        seq = root / "sequences" / SPLIT_SEQUENCES[split]
        if count == 0:
            shutil.rmtree(seq, ignore_errors=True)
            continue
        for sub in ("velodyne", "labels"):
            (seq / sub).mkdir(parents=True, exist_ok=True)
        for f in list((seq / "velodyne").glob("*.bin")):
            if not f.stem.isdigit() or int(f.stem) >= count:
                f.unlink()
                (seq / "labels" / f"{f.stem}.label").unlink(missing_ok=True)
        for i in range(count):
            done = (seq / "velodyne" / f"{i:06d}.bin").exists() and (seq / "labels" / f"{i:06d}.label").exists()
            if not (same_content and done):
                tasks.append((SyntheticOptions.of(cfg).synthetic.seed, split, i, str(root)))
    manifest_path.unlink(missing_ok=True)  # the data set is not current while it is being written
    bar = progress("synthetic scans", len(tasks)) if progress and tasks else None
    try:
        if workers > 1 and len(tasks) > 1:
            from lidarseg_cli.datasets.cache import mp_context

            with mp_context().Pool(workers) as pool:
                for _ in pool.imap_unordered(_scan_task, tasks, chunksize=1):
                    if bar:
                        bar.advance(1)
        else:
            for task in tasks:
                _scan_task(task)
                if bar:
                    bar.advance(1)
    finally:
        if bar:
            bar.close()
    with replacing(manifest_path) as tmp:
        tmp.write_text(json.dumps(want, indent=2))
    return root


def list_scans(cfg: Any, split: str) -> list[ScanRef]:
    """The scans of a synthetic split (sequences 00 / 01 / 02 unless ``cfg.splits`` says otherwise)."""
    root = resolve_root(cfg)
    return list_kitti_scans(root, split_sequences(cfg, INFO, split), labels_folder(cfg, split), INFO.name, split)


def _open(cfg: Any, split: str) -> Any:
    from lidarseg_cli.datasets import cache

    ensure_synthetic(cfg)
    return cache.open_split(dataset, cfg, split)


def _prepare(
    cfg: Any, *, workers: int = 1, progress: Callable[[str, int], Any] | None = None, **kw: Any
) -> list[dict[str, Any]]:
    from lidarseg_cli.datasets import cache

    ensure_synthetic(cfg, workers=workers, progress=progress)
    if not kw.get("splits") and not cfg.splits:
        counts = _manifest(cfg)["scans"]
        kw["splits"] = [split for split, n in counts.items() if n > 0]
    return cache.prepare_splits(dataset, cfg, workers=workers, progress=progress, **kw)


INFO = replace(
    KITTI_INFO,
    name="synthetic",
    default_splits={k: (v,) for k, v in SPLIT_SEQUENCES.items()},
    unlabelled_splits=(),
    miou_convention="present",  # 14 of the 19 classes occur; absent ones are no error of the model
)

dataset = DatasetSpec(
    name="synthetic",
    info=INFO,
    resolve_root=resolve_root,
    list_scans=list_scans,
    open=_open,
    prepare=_prepare,
    options=SyntheticOptions,
    command=PrepareCommand(
        help="Generate the synthetic street-scene data set (SemanticKITTI layout and labels) and cache it.\n\n"
        "Deterministic for a seed; an existing data set with the same settings is reused, so this is "
        "cheap to rerun. Training presets on `synthetic` do this step automatically.",
        root_help="Where the scans are written (default: the user data dir, e.g. ~/.local/share/lidarseg/synthetic).",
        splits=False,
        scope=None,
        options=(
            PrepareOption("--scans", "synthetic.train_scans", "Training scans to generate (sequence 00)."),
            PrepareOption("--val-scans", "synthetic.val_scans", "Validation scans (sequence 01)."),
            PrepareOption("--test-scans", "synthetic.test_scans", "Test scans (sequence 02)."),
            PrepareOption("--seed", "synthetic.seed", "Seed of the scenes; val and test derive their own."),
        ),
    ),
    cache_tag=labels_folder,
)
"""The ``synthetic`` dataset plugin: SemanticKITTI's classes and label ids, generated scenes."""
