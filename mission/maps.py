"""One entry point for every map: ``load_map("toy")``, ``load_map("survey.tif", values="depth")``.

A spec is a built-in name (``BUILTIN_MAPS``) or a file path, dispatched by extension; keyword
arguments go to the loader and any it does not take are refused with a MapError.
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Callable
from pathlib import Path

from mission import map_io
from mission.bathymetry import BathymetryMap, MapError
from mission.builtin_maps import BUILDERS, builtin_map

BUILTIN_MAPS: tuple[str, ...] = tuple(BUILDERS)

LOADERS: dict[str, Callable[..., BathymetryMap]] = {
    ".npz": map_io.load_npz,
    ".nc": map_io.load_netcdf,
    ".nc4": map_io.load_netcdf,
    ".grd": map_io.load_netcdf,  # GMT grids are NetCDF with x/y/z
    ".tif": map_io.load_geotiff,
    ".tiff": map_io.load_geotiff,
    ".xyz": map_io.load_xyz,
    ".csv": map_io.load_xyz,
    ".txt": map_io.load_xyz,
}


def load_map(spec: str | os.PathLike[str], **kw) -> BathymetryMap:
    """A built-in map by name, or a map file by path (see ``LOADERS`` for the extensions)."""
    if isinstance(spec, str) and spec.strip().lower() in BUILDERS:
        name = spec.strip().lower()
        if kw:
            raise MapError(f"{name}: built-in maps take no options (got {', '.join(sorted(kw))})")
        return builtin_map(name)
    if not isinstance(spec, (str, os.PathLike)):
        raise MapError(f"{spec!r}: a map spec must be a built-in name or a file path")
    path = Path(spec)
    suffix = path.suffix.lower()
    loader = LOADERS.get(suffix)
    if loader is None:
        if not suffix:
            raise MapError(
                f"{spec}: not a built-in map ({', '.join(BUILTIN_MAPS)}) nor a file with a known "
                f"extension ({', '.join(sorted(LOADERS))})"
            )
        raise MapError(f"{spec}: unsupported map format {suffix!r} (supported: {', '.join(sorted(LOADERS))})")
    accepted = [n for n, p in inspect.signature(loader).parameters.items() if p.kind is p.KEYWORD_ONLY]
    unknown = sorted(set(kw) - set(accepted))
    if unknown:
        raise MapError(
            f"{spec}: option(s) {', '.join(unknown)} not accepted for {suffix} files "
            f"(accepted: {', '.join(accepted) or 'none'})"
        )
    return loader(spec, **kw)
