"""Whitening helpers: square-root information matrices from covariances or informations."""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["sqrt_information_from_covariance", "sqrt_information_from_information"]


def sqrt_information_from_information(info):
    """Upper-triangular ``W`` with ``W^T W = info`` (``info`` symmetric positive definite)."""
    return jnp.swapaxes(jnp.linalg.cholesky(info), -1, -2)


def sqrt_information_from_covariance(cov):
    """Upper-triangular ``W`` with ``W^T W = cov^-1``: ``W e`` has unit covariance."""
    return sqrt_information_from_information(jnp.linalg.inv(cov))
