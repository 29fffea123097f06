"""The global initial guess of a registration: where, and turned how far, a candidate's view
lies in the query's, from bird's-eye-view (BEV) images.

A scan's BEV image is the square root of its point count per cell (`bev_cell_m`) of the points
clearly above its ground, the sensor at the centre. For each yaw hypothesis the query's points
are turned, imaged, and correlated with the candidate's image at every planar shift at once
(FFT); the spectra are partly whitened (divided by |F|**w, half on each side), which sharpens
the peak of repeated façades without the noise of full phase correlation. The best
(yaw, shift) starts the registration: a basin of metres and tens of degrees that the local
registration alone does not have (from no rotation it recovered 22-65% of the development
pair's revisits, from this guess 79-96%).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ualpr.verification.options import VerifyOptions


def bev_image(xy: np.ndarray, options: VerifyOptions) -> np.ndarray:
    """sqrt(points per cell) of planar points (N, 2) in a `bev_size`-square image centred on
    the sensor."""
    size, cell = options.bev_size, options.bev_cell_m
    ij = np.floor(np.asarray(xy, np.float64) / cell).astype(np.int64) + size // 2
    inside = (ij >= 0).all(axis=1) & (ij < size).all(axis=1)
    counts = np.bincount(ij[inside, 0] * size + ij[inside, 1], minlength=size * size)
    return np.sqrt(counts.reshape(size, size).astype(np.float32))


def whitened_spectrum(image: np.ndarray, options: VerifyOptions) -> np.ndarray:
    """The image's rfft2 divided by |F|**(whiten): one side's half of the whitening."""
    f = np.fft.rfft2(image.astype(np.float32))
    if options.bev_whiten > 0:
        f = f / (np.abs(f) ** np.float32(options.bev_whiten) + np.float32(1e-6))
    return f.astype(np.complex64)


def yaw_rotation(yaw: float) -> np.ndarray:
    """The 3 x 3 rotation about z by `yaw` radians."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class BirdsEye:
    """A scan's above-ground points in the plane and its own spectrum (its role as a
    candidate), plus the spectra of its turned images, made as a query needs them."""

    xy: np.ndarray  # (N, 2)
    spectrum: np.ndarray  # (S, S // 2 + 1) complex64
    _turned: dict[int, np.ndarray] = field(default_factory=dict)

    @classmethod
    def of(cls, xy: np.ndarray, options: VerifyOptions) -> BirdsEye:
        xy = np.asarray(xy, np.float64)
        if len(xy) > options.bev_max_points:  # dense scans: the density image is only rescaled
            xy = xy[np.linspace(0, len(xy) - 1, options.bev_max_points).astype(np.int64)]
        return cls(xy, whitened_spectrum(bev_image(xy, options), options))

    def turned(self, step: int, options: VerifyOptions) -> np.ndarray:
        """The spectrum of the image turned by -step * yaw_step (a candidate turned by +that
        relative yaw lines up with it); cached per step."""
        f = self._turned.get(step)
        if f is None:
            a = -step * math.radians(options.yaw_step_deg)
            c, s = math.cos(a), math.sin(a)
            xy = self.xy @ np.array([[c, s], [-s, c]])  # each row turned by a
            f = self._turned[step] = whitened_spectrum(bev_image(xy, options), options)
        return f

    def forget_turned(self) -> None:
        """Drop the turned spectra and the points they are made of once the scan has been a
        query: a candidate needs only its own spectrum (the memory of a long map)."""
        self._turned.clear()
        self.xy = np.zeros((0, 2))


@dataclass(frozen=True)
class Guess:
    """The initial guess of T_query_from_candidate in the levelled frames (4, 4), with the
    correlation's peak and its ratio to the best peak more than 2 m away (how unambiguous)."""

    transform: np.ndarray
    peak: float
    sharpness: float


def yaw_steps(init_yaws: list[float], options: VerifyOptions) -> list[int]:
    """The yaw hypotheses, in steps of `yaw_step_deg`: each suggested yaw +- `yaw_span_deg`."""
    step = math.radians(options.yaw_step_deg)
    span = int(round(options.yaw_span_deg / options.yaw_step_deg))
    turn = int(round(360.0 / options.yaw_step_deg))
    keys = {(int(round(y / step)) + j) % turn for y in init_yaws for j in range(-span, span + 1)}
    return sorted(keys)


def best_guess(query: BirdsEye, candidate: BirdsEye, init_yaws: list[float],
               options: VerifyOptions) -> Guess:
    """The (yaw, shift) maximising the correlation of the query's turned image with the
    candidate's, over the yaw hypotheses and shifts up to `max_shift_m` per axis.

    With the query turned by -yaw, Rz(-yaw) p_q = p_c + s, so p_q = Rz(yaw) (p_c + s):
    T = [Rz(yaw), Rz(yaw) s]."""
    steps = yaw_steps(init_yaws, options)
    spectra = np.stack([query.turned(k, options) for k in steps])
    size = options.bev_size
    corr = np.fft.irfft2(spectra * np.conj(candidate.spectrum)[None], s=(size, size))
    shifts = np.fft.fftfreq(size, 1.0 / size).astype(np.int64)  # index -> signed cells
    keep = np.abs(shifts) <= int(options.max_shift_m / options.bev_cell_m)
    corr = corr[:, keep][:, :, keep]
    cells = shifts[keep]
    flat = corr.reshape(len(steps), -1)
    k, i = np.unravel_index(int(np.argmax(flat)), flat.shape)
    a, b = np.unravel_index(int(i), corr.shape[1:])
    peak = float(flat[k, i])
    window = int(round(2.0 / options.bev_cell_m))
    others = corr[k].copy()
    others[max(0, a - window):a + window + 1, max(0, b - window):b + window + 1] = -np.inf
    second = float(others.max()) if np.isfinite(others).any() else 0.0
    sharpness = peak / second if second > 0 else math.inf
    yaw = steps[k] * math.radians(options.yaw_step_deg)
    shift = np.array([cells[a], cells[b], 0.0]) * options.bev_cell_m
    transform = np.eye(4)
    transform[:3, :3] = yaw_rotation(yaw)
    transform[:3, 3] = yaw_rotation(yaw) @ shift
    return Guess(transform, peak, sharpness)
