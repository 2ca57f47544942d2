"""Colored (power-law) Gaussian noise for iCEM action sampling.

Power-law noise has a power spectral density ``S(f) ∝ f^(-beta)`` along the
last (time) axis: ``beta = 0`` is white noise, ``beta = 1`` pink noise and
``beta = 2`` brown (red) noise; larger exponents give smoother action
sequences. The generator follows the Timmer–König method (random Fourier
coefficients with amplitudes ``f^(-beta/2)``, inverse real FFT), generated
directly on the requested device from a ``torch.Generator``.

Normalisation (docs/method.md, "Colored noise"): ``"original"`` divides by the theoretical
standard deviation *without* the DC term, as the CEE-US code (and the
``colorednoise`` package it ports) does; at ``beta = 3.5`` and a horizon of 30
the per-step std is then about 1.2, not 1. ``"unit"`` divides by the exact
per-step std of the generated process (DC and Nyquist terms included), so every
time step has unit variance for every ``beta``.

Examples:
    >>> import torch
    >>> from ceeus_torchrl.planners import colored_noise
    >>> g = torch.Generator().manual_seed(0)
    >>> noise = colored_noise(3.5, (128, 4, 30), generator=g)  # time last
    >>> noise.shape
    torch.Size([128, 4, 30])
    >>> actions = colored_noise_actions(3.5, 128, 30, 4, generator=g)  # [P, H, A]
    >>> actions.shape
    torch.Size([128, 30, 4])
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import torch

NoiseNormalization = Literal["original", "unit"]
_NORMALIZATIONS = ("original", "unit")


def _spectrum_scale(
    beta: float,
    horizon: int,
    device: torch.device | None,
    dtype: torch.dtype,
    normalization: str,
) -> tuple[torch.Tensor, float]:
    """Per-frequency amplitudes ``f^(-beta/2)`` and the normalising std."""
    freqs = torch.fft.rfftfreq(horizon, dtype=torch.float64)
    # The DC term gets the amplitude of the lowest frequency, 1/T.
    freqs[0] = freqs[1]
    amp = freqs.pow(-beta / 2.0)
    even = horizon % 2 == 0
    if normalization == "original":
        # Theoretical std without the DC term; the Nyquist term (even length)
        # is real, so its weight is halved.
        weights = amp[1:].clone()
        if even:
            weights[-1] = weights[-1] / 2.0
        sigma = 2.0 * math.sqrt(float((weights**2).sum())) / horizon
    else:
        # Exact per-step variance of the inverse FFT below: the DC (and for an
        # even length the Nyquist) coefficient is real with variance 2 amp^2,
        # every other one contributes 4 amp^2.
        var = 2.0 * amp[0] ** 2
        inner = amp[1:-1] if even else amp[1:]
        var = var + 4.0 * (inner**2).sum()
        if even:
            var = var + 2.0 * amp[-1] ** 2
        sigma = math.sqrt(float(var)) / horizon
    return amp.to(device=device, dtype=dtype), sigma


def colored_noise(
    beta: float,
    size: Sequence[int] | torch.Size,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
    normalization: NoiseNormalization = "original",
) -> torch.Tensor:
    """Gaussian noise with power spectrum ``∝ f^(-beta)`` along the last axis.

    Args:
        beta: spectral exponent (0 white, 1 pink, 2 brown; CEE-US uses 3.5,
            Throwing 2.0). Must be ``>= 0``.
        size: output shape; the last entry is the number of time steps.
        generator: random generator (its device must match ``device``).
        device: device of the output (defaults to the generator's device).
        dtype: floating dtype of the output.
        normalization: ``"original"`` (CEE-US / ``colorednoise``; per-step std
            about 1.2 at ``beta = 3.5``, ``T = 30``) or ``"unit"`` (per-step std 1).

    Returns:
        A tensor of shape ``size``.

    Raises:
        ValueError: on a negative ``beta``, an empty time axis or an unknown
            normalisation.
    """
    size = tuple(int(s) for s in size)
    if len(size) == 0 or size[-1] < 1:
        raise ValueError(
            f"colored_noise: size must end with a time length >= 1, got {size}"
        )
    if beta < 0:
        raise ValueError(f"colored_noise: beta must be >= 0, got {beta}")
    if normalization not in _NORMALIZATIONS:
        raise ValueError(
            f"colored_noise: unknown normalization {normalization!r}; "
            f"valid ones are {_NORMALIZATIONS}"
        )
    if device is None and generator is not None:
        device = generator.device
    horizon = size[-1]
    if horizon == 1:
        return torch.randn(size, generator=generator, device=device, dtype=dtype)
    amp, sigma = _spectrum_scale(beta, horizon, device, dtype, normalization)
    nfreq = amp.numel()
    coeff_shape = (*size[:-1], nfreq)
    real = torch.randn(coeff_shape, generator=generator, device=device, dtype=dtype)
    imag = torch.randn(coeff_shape, generator=generator, device=device, dtype=dtype)
    # DC (and for an even length, Nyquist) coefficients are real; sqrt(2)
    # restores their power (``colorednoise`` >= 2.2).
    fix = torch.ones(nfreq, device=device, dtype=dtype)
    keep_imag = torch.ones(nfreq, device=device, dtype=dtype)
    fix[0] = math.sqrt(2.0)
    keep_imag[0] = 0.0
    if horizon % 2 == 0:
        fix[-1] = math.sqrt(2.0)
        keep_imag[-1] = 0.0
    spectrum = torch.complex(real * (amp * fix), imag * (amp * keep_imag))
    return torch.fft.irfft(spectrum, n=horizon, dim=-1) / sigma


def colored_noise_actions(
    beta: float,
    num_samples: int | Sequence[int],
    horizon: int,
    action_dim: int,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
    normalization: NoiseNormalization = "original",
) -> torch.Tensor:
    """Colored noise laid out as action sequences ``[*num_samples, H, A]``.

    Every action dimension is an independent colored-noise process along time
    (generated as ``[..., A, H]`` and transposed, as the original does).

    Args:
        beta: spectral exponent.
        num_samples: number of sequences, or a shape of leading dims.
        horizon: time steps H.
        action_dim: action dimensions A.
        generator: random generator.
        device: output device.
        dtype: output dtype.
        normalization: see :func:`colored_noise`.

    Returns:
        A tensor ``[*num_samples, horizon, action_dim]``.
    """
    lead = (num_samples,) if isinstance(num_samples, int) else tuple(num_samples)
    noise = colored_noise(
        beta,
        (*lead, action_dim, horizon),
        generator=generator,
        device=device,
        dtype=dtype,
        normalization=normalization,
    )
    return noise.transpose(-1, -2)


def noise_sampler(config, plan_state, batch: int, action_dim: int, device: torch.device,
                  dtype: torch.dtype):
    """iCEM's sampler: ``rows -> [batch, rows, H, A]`` colored noise (``config.noise_beta``),
    env ``b`` of the batch drawing from its own generator of ``plan_state``."""

    def sample(rows: int) -> torch.Tensor:
        return torch.stack([colored_noise_actions(
            config.noise_beta, rows, config.planning_horizon, action_dim,
            generator=plan_state.generator(b, device), device=device, dtype=dtype,
            normalization=config.noise_normalization) for b in range(batch)], 0)

    return sample


__all__ = ["NoiseNormalization", "colored_noise", "colored_noise_actions", "noise_sampler"]
