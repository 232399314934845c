"""Synthetic but realistic bathymetry for the benchmarks (deterministic, no data files).

Fractal seafloor by spectral synthesis (power spectrum ~ 1/f^beta, beta = 3.2, the range reported
for real multibeam surveys), scaled to a 20-80 m deep shelf with a few shoals that rise above the
vehicle's depth + clearance (obstacles for the planner) and a gentle regional slope.
"""

from __future__ import annotations

import numpy as np

from mission.bathymetry import BathymetryMap
from mission.geodesy import Georeference

GEOREF = Georeference.local_tangent(41.15, -8.75)


def fractal_depth(n: int, *, seed: int = 0, beta: float = 3.2) -> np.ndarray:
    """[n, n] depth in metres, positive down."""
    rng = np.random.default_rng(seed)
    fy = np.fft.fftfreq(n)[:, None]
    fx = np.fft.rfftfreq(n)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    amp = f ** (-beta / 2.0)
    amp[0, 0] = 0.0
    spectrum = amp * (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape))
    z = np.fft.irfft2(spectrum, s=(n, n))
    z = (z - z.mean()) / z.std()
    rows = np.linspace(0.0, 1.0, n)[:, None]
    depth = 50.0 + 12.0 * z + 10.0 * (rows - 0.5)
    return np.clip(depth, 1.0, None)


def fractal_map(n: int, *, seed: int = 0, cell_m: float = 1.0) -> BathymetryMap:
    return BathymetryMap(depth_m=fractal_depth(n, seed=seed), cell_m=cell_m, georef=GEOREF, name=f"fractal-{n}")
