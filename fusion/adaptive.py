"""Innovation-based adaptation of the measurement noise R (windowed covariance matching).

Over the last ``window`` accepted updates, the innovations ``z`` should satisfy
``E[z z^T] = H P- H^T + R``. Per block (position, orientation), the registration-derived R is
rescaled by ``lambda = (tr mean(z z^T) - tr mean(H P- H^T)) / tr mean(R)``, clamped to
``[min_scale, max_scale]``: the shape of R (its degenerate directions) still comes from the
registration, its size from what the filter actually sees (Mehra 1970; Mohamed & Schwarz 1999).
"""

from __future__ import annotations

from collections import deque

import numpy as np

_BLOCKS = (slice(0, 3), slice(3, 6))


class WindowedNoiseAdapter:
    def __init__(self, window: int = 30, min_samples: int = 10, min_scale: float = 1.0, max_scale: float = 20.0):
        self.window = window
        self.min_samples = min_samples
        self.min_scale, self.max_scale = min_scale, max_scale
        self._zz: deque[np.ndarray] = deque(maxlen=window)
        self._hph: deque[np.ndarray] = deque(maxlen=window)
        self._r: deque[np.ndarray] = deque(maxlen=window)

    def observe(self, z: np.ndarray, HPHt: np.ndarray, R: np.ndarray) -> None:
        """Record an accepted update's innovation, predicted covariance and nominal R."""
        self._zz.append(np.outer(z, z))
        self._hph.append(HPHt)
        self._r.append(R)

    def scales(self) -> np.ndarray:
        """(position, orientation) multipliers of R; ones until the window has enough samples."""
        if len(self._zz) < self.min_samples:
            return np.ones(2)
        zz, hph, r = (np.mean(np.array(q), axis=0) for q in (self._zz, self._hph, self._r))
        out = np.ones(2)
        for k, b in enumerate(_BLOCKS):
            out[k] = (np.trace(zz[b, b]) - np.trace(hph[b, b])) / max(np.trace(r[b, b]), 1e-30)
        return np.clip(out, self.min_scale, self.max_scale)

    def adapt(self, R: np.ndarray) -> np.ndarray:
        lam = self.scales()
        d = np.sqrt(np.repeat(lam, 3))
        return R * np.outer(d, d)  # scales each block by its lambda, cross terms by sqrt of both
