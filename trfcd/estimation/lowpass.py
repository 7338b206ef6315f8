"""The paper's unit-gain 5 Hz low-pass on the TDNN inputs (section 4), streaming one sample per cycle.

Design: a Butterworth low-pass from scipy.signal (default order 2, cut-off 5 Hz at fs = 100 Hz) as second-order
sections; unit gain at DC by construction. The state carries across steps and is initialised from the first
sample with ``scipy.signal.sosfilt_zi`` (the steady state for a constant input), so there is no start-up transient.

Why the per-sample recursion is hand-written: ``scipy.signal.sosfilt`` on one (1, 12) sample costs about 31 us per
call on this machine (argument checks and dispatch), a large share of the 100 Hz budget; the same transposed
direct-form II update written with in-place numpy ops on the (channels,) vector costs a few us. The coefficients
are scipy's and the output equals ``sosfilt`` to rounding (tests/test_lowpass.py).
"""

from __future__ import annotations

import numpy as np
import scipy.signal

FS_HZ = 100.0
CUTOFF_HZ = 5.0


def design_sos(cutoff_hz: float = CUTOFF_HZ, fs_hz: float = FS_HZ, order: int = 2) -> np.ndarray:
    """Butterworth low-pass as second-order sections (n_sections, 6), scipy.signal.butter."""
    return scipy.signal.butter(order, cutoff_hz, btype="low", fs=fs_hz, output="sos")


class LowPass:
    """A streaming SOS low-pass over a vector of `n_channels` independent channels.

    ``step(x)`` filters one sample (n_channels,) and returns the filtered sample (a view of an internal buffer
    that the next call overwrites; copy it to keep it). The first sample after construction or `reset` sets the
    state to the steady state of that input. A non-finite channel value is replaced by that channel's last
    output (the filter holds), so one bad sample never poisons the state.
    """

    def __init__(self, n_channels: int, cutoff_hz: float = CUTOFF_HZ, fs_hz: float = FS_HZ, order: int = 2) -> None:
        self.sos = design_sos(cutoff_hz, fs_hz, order)
        self.n_channels = int(n_channels)
        n_sec = self.sos.shape[0]
        self._zi_unit = scipy.signal.sosfilt_zi(self.sos)  # (n_sec, 2), steady state for a unit step
        # per-section coefficients as python floats: scalar * array is the cheapest numpy op
        self._coef = [tuple(float(c) for c in row) for row in self.sos]
        self._z = np.zeros((n_sec, 2, self.n_channels))
        self._y = np.zeros(self.n_channels)
        self._tmp = np.empty(self.n_channels)
        self._x = np.empty(self.n_channels)
        self.initialised = False

    def reset(self) -> None:
        """Forget the state; the next sample re-initialises it."""
        self._z[...] = 0.0
        self._y[...] = 0.0
        self.initialised = False

    @property
    def state(self) -> np.ndarray:
        """The filter state (n_sections, 2, n_channels), as scipy's ``zi`` with the channel axis last."""
        return self._z

    @property
    def output(self) -> np.ndarray:
        """The last output (n_channels,)."""
        return self._y

    def step(self, x: np.ndarray) -> np.ndarray:
        """Filter one sample (n_channels,); returns the filtered sample (internal buffer, see class doc)."""
        xin = self._x
        xin[...] = x
        if not np.isfinite(xin).all():
            bad = ~np.isfinite(xin)
            if not self.initialised:
                xin[bad] = 0.0
            else:
                xin[bad] = self._y[bad]
        if not self.initialised:
            self._z[...] = self._zi_unit[:, :, None] * xin[None, None, :]
            self.initialised = True
        tmp = self._tmp
        y = self._y
        for k, (b0, b1, b2, _a0, a1, a2) in enumerate(self._coef):
            z0 = self._z[k, 0]
            z1 = self._z[k, 1]
            # transposed direct form II, as scipy's sosfilt: y = b0 x + z0; z0 = b1 x - a1 y + z1; z1 = b2 x - a2 y
            np.multiply(xin, b0, out=y)
            y += z0
            np.multiply(xin, b1, out=z0)
            z0 += z1
            np.multiply(y, a1, out=tmp)
            z0 -= tmp
            np.multiply(xin, b2, out=z1)
            np.multiply(y, a2, out=tmp)
            z1 -= tmp
            if k + 1 < len(self._coef):
                xin[...] = y
        return y

    def filter_batch(self, x: np.ndarray) -> np.ndarray:
        """Filter a block (N, n_channels) sample by sample through `step` (the streaming path, state carried)."""
        x = np.asarray(x, dtype=float)
        out = np.empty_like(x)
        for k in range(x.shape[0]):
            out[k] = self.step(x[k])
        return out
