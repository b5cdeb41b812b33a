"""Rail irregularity: FRA class 4 vertical profile from its power spectral density (§2.2, [39]).

The one-sided PSD of the FRA track classes, in the spatial angular frequency ``Omega`` [rad/m]:

    S(Omega) = k A_v Omega_c^2 / (Omega^2 (Omega^2 + Omega_c^2))      [cm^2 / (rad/m)]

with ``k = 0.25``, and for class 4 ``A_v = 0.5376 cm^2 rad/m``, ``Omega_c = 0.8245 rad/m``,
between the wavelengths 1.524 m and 304.8 m (Omega = 2 pi / wavelength). The profile is a sum of
cosines with random phases (spectral representation), evaluated with one inverse FFT on a fine
uniform grid; between grid points it is interpolated linearly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from simulator.errors import ScenarioError

FloatArray = NDArray[np.float64]

CM2_TO_M2 = 1e-4


@dataclass(frozen=True)
class FraClass:
    """Parameters of one FRA track class (vertical profile).

    Attributes
    ----------
    roughness_cm2_rad_m : A_v. [cm^2 rad/m]
    cutoff_rad_m : Omega_c. [rad/m]
    k : dimensionless factor (0.25 in [39]).
    min_wavelength_m, max_wavelength_m : band of wavelengths generated. [m]
    """

    roughness_cm2_rad_m: float = 0.5376
    cutoff_rad_m: float = 0.8245
    k: float = 0.25
    min_wavelength_m: float = 1.524
    max_wavelength_m: float = 304.8


FRA_CLASS_4 = FraClass()


def fra_psd_m2_per_rad_m(omega_rad_m: FloatArray, *, fra: FraClass = FRA_CLASS_4) -> FloatArray:
    """One-sided vertical-profile PSD of an FRA class. [m^2/(rad/m)]

    Parameters
    ----------
    omega_rad_m : ndarray, any shape
        Spatial angular frequency (2 pi / wavelength), > 0. [rad/m]
    """
    om = np.asarray(omega_rad_m, dtype=np.float64)
    oc2 = fra.cutoff_rad_m**2
    s_cm2 = fra.k * fra.roughness_cm2_rad_m * oc2 / (om**2 * (om**2 + oc2))
    return s_cm2 * CM2_TO_M2


@dataclass(frozen=True)
class Profile:
    """A rail profile sampled on a uniform grid ``x0_m + dx_m * i``.

    Attributes
    ----------
    x0_m : float [m]
    dx_m : float [m]
    elevation_m : ndarray, shape (n,)
        Profile elevation, positive upwards. [m]
    """

    x0_m: float
    dx_m: float
    elevation_m: FloatArray

    @property
    def x_end_m(self) -> float:
        return self.x0_m + self.dx_m * (self.elevation_m.size - 1)

    def at(self, x_m: FloatArray | float) -> FloatArray:
        """Linearly interpolated elevation at ``x_m`` [m]."""
        x = np.asarray(x_m, dtype=np.float64)
        if np.any(x < self.x0_m) or np.any(x > self.x_end_m):
            raise ScenarioError("profile", "position outside the generated rail profile")
        grid = self.x0_m + self.dx_m * np.arange(self.elevation_m.size)
        return np.interp(x, grid, self.elevation_m)


def generate_profile(
    *,
    rng: np.random.Generator,
    x0_m: float = -1000.0,
    dx_m: float = 0.05,
    n_points: int = 2**16,
    fra: FraClass = FRA_CLASS_4,
) -> Profile:
    """Generate one random FRA profile (spectral representation with random phases).

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of the random phases (seeded by the caller).
    x0_m : float
        Position of the first grid point. [m]
    dx_m : float
        Grid spacing; must resolve the shortest wavelength (<= 1/8 of it). [m]
    n_points : int
        Number of grid points; the profile repeats after ``n_points * dx_m``, which must exceed
        the longest wavelength. [-]
    """
    if dx_m > fra.min_wavelength_m / 8:
        raise ScenarioError("dx_m", "the grid must resolve the shortest wavelength (<= 1/8)")
    if n_points * dx_m < fra.max_wavelength_m:
        raise ScenarioError("n_points", "the profile must be longer than the longest wavelength")
    d_omega = 2 * np.pi / (n_points * dx_m)
    k = np.arange(n_points // 2 + 1)
    omega = k * d_omega
    band = (omega >= 2 * np.pi / fra.max_wavelength_m) & (omega <= 2 * np.pi / fra.min_wavelength_m)
    amp = np.zeros(omega.size)
    amp[band] = np.sqrt(
        2.0 * fra_psd_m2_per_rad_m(np.asarray(omega[band], dtype=np.float64), fra=fra) * d_omega
    )
    phase = rng.uniform(0.0, 2 * np.pi, size=omega.size)
    coeff = amp * np.exp(1j * phase)
    # sum_k amp_k cos(omega_k x_j + phi_k) = Re(sum_k coeff_k exp(i 2 pi k j / N))
    elevation = np.fft.irfft(coeff, n=n_points) * n_points / 2.0
    # irfft doubles every bin but 0 and Nyquist: sum = N/2 * irfft(...) for the interior bins
    return Profile(x0_m=float(x0_m), dx_m=float(dx_m), elevation_m=elevation)


def zero_profile(*, x0_m: float = -1000.0, dx_m: float = 0.05, n_points: int = 2**16) -> Profile:
    """A perfectly smooth rail."""
    return Profile(x0_m=float(x0_m), dx_m=float(dx_m), elevation_m=np.zeros(n_points))
