"""Makes examples/data/hills.npy, the small raster the example scenarios and tests use: a
64 x 64 ridged height map (metres, float16, 8 KB) from the project's spectral terrain, so
that it can be made again bit for bit:

    python examples/make_hills.py
"""

from pathlib import Path

import numpy as np

from belief_service.core.procedural import fractal_terrain

if __name__ == "__main__":
    z = fractal_terrain(np.random.default_rng(20251218), cells=64, beta=3.2)
    ridged = 1.0 - np.abs(np.tanh(z))  # sharp crests where the terrain crosses its mean
    heights = 120.0 + 380.0 * ridged ** 2 + 40.0 * z  # metres above sea level
    out = Path(__file__).parent / "data" / "hills.npy"
    np.save(out, heights.astype(np.float16))
    print(f"wrote {out}: {heights.shape}, {heights.min():.0f}-{heights.max():.0f} m")
