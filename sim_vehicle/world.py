"""The simulator's own seafloor: "the world is not the map".

Measuring the sonar against the very grid the autopilot's filter uses is an inverse crime: the
map is then perfect and terrain navigation looks better than it can be. The simulator therefore
measures against a *world*, a :class:`~mission.bathymetry.BathymetryMap` in the map's local frame
that differs from the map:

- :func:`make_world`: the map, bilinearly refined onto a finer lattice, plus a stationary Gaussian
  random field (standard deviation ``error_sigma_m``, correlation ``exp(-r^2 / (2 L^2))``), i.e.
  what a survey with smooth, correlated errors would have left out;
- :func:`load_world`: another grid as the truth (e.g. a finer survey of the same area), resampled
  into the map's frame when its georeference differs.

:func:`world_difference_m` summarises world - map for logs and tests.

Pure numerics: no I/O except the explicit loader :func:`load_world`; all randomness comes from the
``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy import fft

from mission.bathymetry import BathymetryMap, MapError
from mission.map_io import MAX_NODES
from mission.maps import load_map

log = logging.getLogger(__name__)

DEFAULT_LENGTH_CELLS = 2.0  # error_length_m None = this many map cells
AUTO_CELLS_PER_LENGTH = 4.0  # automatic refinement: at least this many world cells per L ...
MAX_AUTO_REFINE = 4  # ... but never more than this factor
# Padding of the FFT grid: the circular convolution correlates the field with itself across the
# wrap at the padded distance, exp(-pad^2 / (2 L^2)): 4 L gives exp(-8) = 3e-4 (3 L would be 0.011).
PAD_LENGTHS = 4.0
# The padded FFT grid's size limit (float64: 64 MiB per array): an L far longer than the map would
# otherwise ask for gigabytes of padding. Such a field is nearly a constant offset over the map.
MAX_FIELD_NODES = 2**23
MIN_OVERLAP_FRACTION = 0.5  # a loaded world must cover at least this share of the map's valid cells


@dataclass(frozen=True, kw_only=True)
class WorldParams:
    """How the world differs from the map (:func:`make_world`)."""

    error_sigma_m: float = 0.0  # std of the smooth error field added to the map
    error_length_m: float | None = None  # correlation length L; None = DEFAULT_LENGTH_CELLS map cells
    refine: int | None = None  # world cell = map cell / refine; None = automatic (see refine_for)

    def __post_init__(self) -> None:
        sigma = self.error_sigma_m
        if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not math.isfinite(sigma) or sigma < 0:
            raise ValueError(f"WorldParams.error_sigma_m must be a finite number >= 0, got {sigma!r}")
        length = self.error_length_m
        if length is not None and (
            isinstance(length, bool) or not isinstance(length, (int, float)) or not math.isfinite(length) or length <= 0
        ):
            raise ValueError(f"WorldParams.error_length_m must be a finite number > 0 (or None), got {length!r}")
        refine = self.refine
        if refine is not None and (isinstance(refine, bool) or not isinstance(refine, int) or refine < 1):
            raise ValueError(f"WorldParams.refine must be an integer >= 1 (or None), got {refine!r}")

    def length_m(self, map_cell_m: float) -> float:
        """The correlation length L for a map with ``map_cell_m`` cells."""
        return float(self.error_length_m) if self.error_length_m is not None else DEFAULT_LENGTH_CELLS * map_cell_m

    def refine_for(self, map_cell_m: float) -> int:
        """The refinement factor for a map with ``map_cell_m`` cells.

        Automatic: 1 without an error field (the map's own lattice is then exact), else the smallest
        factor that puts AUTO_CELLS_PER_LENGTH world cells in one L (so the field is resolved and
        its discrete correlation is the continuous one), capped at MAX_AUTO_REFINE.
        """
        if self.refine is not None:
            return self.refine
        if self.error_sigma_m == 0:
            return 1
        # The 1e-9 keeps an exact ratio (e.g. L = 2 cells -> 2) from rounding up.
        wanted = math.ceil(AUTO_CELLS_PER_LENGTH * map_cell_m / self.length_m(map_cell_m) - 1e-9)
        return min(max(wanted, 1), MAX_AUTO_REFINE)


def make_world(bathymetry: BathymetryMap, params: WorldParams, rng: np.random.Generator) -> BathymetryMap:
    """The map refined by ``params.refine_for`` plus a Gaussian error field (module docstring).

    Same georeference and origin; cell = map cell / refine, so the world's lattice contains the
    map's nodes and spans the same extent. Depths are the map bilinearly interpolated (exact at the
    map's nodes) plus the field; the map's no-data (NaN) cells stay NaN. With ``error_sigma_m`` 0
    nothing is drawn from ``rng``.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    k = params.refine_for(bathymetry.cell_m)
    length_m = params.length_m(bathymetry.cell_m)
    rows, cols = bathymetry.shape
    shape = ((rows - 1) * k + 1, (cols - 1) * k + 1)
    if shape[0] * shape[1] > MAX_NODES:
        raise ValueError(
            f"WorldParams.refine: {k} gives map {bathymetry.name!r} a {shape[0]} x {shape[1]} world "
            f"(limit {MAX_NODES} nodes)"
        )
    cell_m = bathymetry.cell_m / k
    # Interpolate in index units (a unit-cell copy of the map at the origin): j / k is then exact at
    # the map's nodes and lines, so those stay exactly the map's values and a no-data neighbour is
    # never given a round-off weight; metre coordinates would be off by an ulp there.
    index_map = dataclasses.replace(bathymetry, cell_m=1.0, east0_m=0.0, north0_m=0.0)
    col_f = np.arange(shape[1]) / k
    row_f = np.arange(shape[0]) / k
    depth = index_map.depth_at(col_f[None, :], row_f[:, None])
    sigma = float(params.error_sigma_m)
    if sigma > 0:
        depth = depth + sigma * gaussian_field(shape, cell_m=cell_m, length_m=length_m, rng=rng)
    return BathymetryMap(
        depth_m=depth,
        cell_m=cell_m,
        georef=bathymetry.georef,
        east0_m=bathymetry.east0_m,
        north0_m=bathymetry.north0_m,
        name=f"{bathymetry.name}+world({sigma:g} m, {length_m:g} m)",
        source=bathymetry.source,
    )


def gaussian_field(shape: tuple[int, int], *, cell_m: float, length_m: float, rng: np.random.Generator) -> np.ndarray:
    """A stationary zero-mean, unit-variance Gaussian field with correlation exp(-r^2 / (2 L^2)).

    White noise filtered (by FFT, on a grid padded by PAD_LENGTHS * L against wrap-around) with the
    kernel g(r) = exp(-r^2 / L^2), whose autocorrelation is proportional to exp(-r^2 / (2 L^2)).
    The result is divided by the kernel's own norm sqrt(sum g^2), the std of the filtered unit
    white noise, so the variance is 1 in expectation; it is never rescaled by the sample's std
    (that would bias small grids and hide a wrong filter).
    """
    rows, cols = shape
    pad = math.ceil(PAD_LENGTHS * length_m / cell_m)
    padded = (fft.next_fast_len(rows + pad, real=True), fft.next_fast_len(cols + pad, real=True))
    if padded[0] * padded[1] > MAX_FIELD_NODES:
        raise ValueError(
            f"WorldParams.error_length_m: {length_m:g} m needs a {padded[0]} x {padded[1]} FFT grid of "
            f"{cell_m:g} m cells (limit {MAX_FIELD_NODES} nodes); use a shorter correlation length"
        )
    # The kernel is separable: exp(-(a^2 + b^2) / L^2) = exp(-a^2 / L^2) exp(-b^2 / L^2), centred on
    # lag 0 with the shortest (circular) lag, so the filter does not shift the field.
    axes = []
    for n in padded:
        lag_m = np.minimum(np.arange(n), n - np.arange(n)) * cell_m
        axes.append(np.exp(-((lag_m / length_m) ** 2)))
    kernel_norm = math.sqrt(float(np.sum(axes[0] ** 2)) * float(np.sum(axes[1] ** 2)))
    transfer = np.outer(fft.fft(axes[0]).real, fft.rfft(axes[1]).real)  # real: the kernel is even
    noise = rng.standard_normal(padded)
    field = fft.irfft2(fft.rfft2(noise) * transfer, s=padded)
    return field[:rows, :cols] / kernel_norm


def load_world(spec: str, bathymetry: BathymetryMap) -> BathymetryMap:
    """Another grid (any ``mission.maps.load_map`` spec) as the truth, in ``bathymetry``'s frame.

    A grid with the map's georeference is used as it is. Any other is resampled (bilinearly, through
    geodetic coordinates) onto a lattice of its own cell size in the map's local frame, aligned with
    the map's origin and covering the part of the map's extent that it covers. It must hold data at
    no fewer than MIN_OVERLAP_FRACTION of the map's valid nodes, else MapError naming the file
    and the fraction.
    """
    world = load_map(spec)
    if world.georef != bathymetry.georef:
        world = _resample_into_frame(world, bathymetry, where=str(spec))
    fraction = 0.0 if world is None else coverage_fraction(world, bathymetry)
    if fraction < MIN_OVERLAP_FRACTION:
        raise MapError(
            f"{spec}: the world covers only {fraction:.1%} of the valid cells of map {bathymetry.name!r} "
            f"(at least {MIN_OVERLAP_FRACTION:.0%} needed); is it a grid of the same area?"
        )
    log.debug("%s: world %r, %dx%d cells of %g m, covers %.1f%% of map %r",
             spec, world.name, *world.shape, world.cell_m, 100 * fraction, bathymetry.name)
    return world


def _resample_into_frame(world: BathymetryMap, bathymetry: BathymetryMap, *, where: str) -> BathymetryMap | None:
    """``world`` on a lattice in ``bathymetry``'s frame (see :func:`load_world`); None if disjoint."""
    # The world's outline, in the map's frame, bounds where it can have data.
    rows, cols = world.shape
    edge_r = np.concatenate([np.arange(rows), np.arange(rows), np.zeros(cols), np.full(cols, rows - 1)])
    edge_c = np.concatenate([np.zeros(rows), np.full(rows, cols - 1), np.arange(cols), np.arange(cols)])
    edge_e, edge_n = bathymetry.to_local(*world.to_geodetic(*world.cell_center(edge_r, edge_c)))
    if not (np.isfinite(edge_e).all() and np.isfinite(edge_n).all()):
        raise MapError(f"{where}: the world's outline cannot be projected into map {bathymetry.name!r}'s frame")
    e0, e1, n0, n1 = bathymetry.extent_m
    e_lo, e_hi = max(e0, float(edge_e.min())), min(e1, float(edge_e.max()))
    n_lo, n_hi = max(n0, float(edge_n.min())), min(n1, float(edge_n.max()))
    if e_lo > e_hi or n_lo > n_hi:
        return None
    cell = world.cell_m
    # Whole cells from the map's origin, so a world cell that divides the map's puts nodes on its nodes.
    c0 = math.floor((e_lo - bathymetry.east0_m) / cell + 1e-9)
    c1 = max(math.ceil((e_hi - bathymetry.east0_m) / cell - 1e-9), c0 + 1)
    r0 = math.floor((n_lo - bathymetry.north0_m) / cell + 1e-9)
    r1 = max(math.ceil((n_hi - bathymetry.north0_m) / cell - 1e-9), r0 + 1)
    if (r1 - r0 + 1) * (c1 - c0 + 1) > MAX_NODES:
        raise MapError(
            f"{where}: resampling onto {cell:g} m cells over map {bathymetry.name!r} gives "
            f"{r1 - r0 + 1} x {c1 - c0 + 1} nodes (limit {MAX_NODES}); use a coarser world grid"
        )
    east0 = bathymetry.east0_m + c0 * cell
    north0 = bathymetry.north0_m + r0 * cell
    east = east0 + np.arange(c1 - c0 + 1)[None, :] * cell
    north = north0 + np.arange(r1 - r0 + 1)[:, None] * cell
    east, north = np.broadcast_arrays(east, north)
    depth = world.depth_at(*world.to_local(*bathymetry.to_geodetic(east, north)))
    if not np.isfinite(depth).any():
        return None
    log.debug("%s: resampled the world from its own georeference into map %r's frame", where, bathymetry.name)
    return BathymetryMap(
        depth_m=depth, cell_m=cell, georef=bathymetry.georef, east0_m=east0, north0_m=north0,
        name=world.name, source=world.source or where,
    )


def coverage_fraction(world: BathymetryMap, bathymetry: BathymetryMap) -> float:
    """Share of ``bathymetry``'s valid nodes where ``world`` (same frame) has data."""
    _check_same_frame(world, bathymetry)
    rows, cols = np.nonzero(np.isfinite(bathymetry.depth_m))
    east, north = bathymetry.cell_center(rows, cols)
    return float(np.isfinite(world.depth_at(east, north)).mean())


def world_difference_m(world: BathymetryMap, bathymetry: BathymetryMap) -> dict[str, float]:
    """Statistics of world - map at the world's nodes where both have data.

    Keys: ``rms_m``, ``max_m`` (largest absolute difference), ``std_m``, ``mean_m`` and ``nodes``
    (how many nodes were compared; the statistics are NaN when none).
    """
    _check_same_frame(world, bathymetry)
    rows, cols = world.shape
    east, north = world.cell_center(np.arange(rows)[:, None], np.arange(cols)[None, :])
    diff = world.depth_m - bathymetry.depth_at(east, north)
    diff = diff[np.isfinite(diff)]
    if diff.size == 0:
        return {"rms_m": math.nan, "max_m": math.nan, "std_m": math.nan, "mean_m": math.nan, "nodes": 0}
    return {
        "rms_m": float(np.sqrt(np.mean(diff**2))),
        "max_m": float(np.max(np.abs(diff))),
        "std_m": float(np.std(diff)),
        "mean_m": float(np.mean(diff)),
        "nodes": int(diff.size),
    }


def _check_same_frame(world: BathymetryMap, bathymetry: BathymetryMap) -> None:
    if world.georef != bathymetry.georef:
        raise ValueError(
            f"world {world.name!r} and map {bathymetry.name!r} are in different frames; "
            "use load_world to resample a grid into the map's frame"
        )


def compass_deviation_rad(sigma_deg: float, seed: int) -> float:
    """The simulated compass's constant deviation for a run: N(0, sigma_deg), drawn from its own
    stream of ``seed`` (so the sensors' and the world's streams do not move). ``lauv-sitl`` and
    ``lauv-reproduce`` both draw it here: the same seed has the same compass in both.
    """
    if not (math.isfinite(sigma_deg) and sigma_deg >= 0):
        raise ValueError(f"compass deviation sigma must be finite and >= 0, got {sigma_deg!r}")
    if sigma_deg == 0:
        return 0.0
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0xC0, 0x4A)))
    return math.radians(sigma_deg) * float(rng.standard_normal())
