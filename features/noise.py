"""Noise policies: which covariance a back end gets for a line.

The values of :class:`NoisePolicy` are the CLI's ``--noise`` choices.

- ``naive``: ``cov = cov_random``, eq. 11 only; systematic errors are ignored.
- ``inflated`` (the paper-faithful default): the worst-case bound of sec. 2.2 is read as a
  one-sigma error and added as a diagonal,
  ``cov = cov_random + diag(bound_alpha^2, bound_d^2)``.
- ``inflated-sources``: each systematic source adds its own rank-one term,
  ``cov = cov_random + sum_s v_s v_s^T`` with ``v_s = (d alpha_s, d d_s)`` for the constant,
  range, incidence (and tilt) sources, and ``Q Q^T`` for quantization, whose error
  ``Q (cos eps, sin eps)`` sweeps an ellipse as the unknown phase eps varies (eq. 30); ``Q Q^T``
  has that ellipse as its one-sigma contour. This keeps the alpha-d correlation that each source
  induces instead of discarding it.
- ``bias-state``: the scanner's global range slope ``k`` (``dr = k r``) and incidence
  coefficient ``w`` are not noise but states of the estimator (random constants, one value for
  every line of every scan; see :data:`features.systematic.BIAS_PARAMETERS` and
  ``LineFeature.sensitivity``). The line's covariance keeps, as rank-one terms like
  ``inflated-sources``, what the states do not model: ``cov = cov_random + v_c v_c^T + v_k
  v_k^T (+ v_t v_t^T) + Q Q^T`` — the constant offset r_b (absorbed into the map, hence not
  observable and not a state: as a state the EKF grew spurious confidence in it), the range
  source of eq. 20 (``k (r - r_min)``: a PLS's slope resets at every signal band, a sawtooth that
  no single global slope describes), the tilt and quantization. With a bias-free scanner (all
  bounds zero) it is ``cov_random``: the naive policy.
- ``correlated``: the systematic error of each landmark's lines is a state of the estimator, a
  unit Gauss-Markov process ``u_j`` per landmark scaled by the line's own bound, ``L u_j``
  with ``L = diag(bound_alpha, bound_d)`` over the constant, range, incidence (and tilt)
  sources, correlated between two observations of the landmark by the change of their
  geometry (:mod:`features.correlated_bias`). The line's covariance keeps what changes from
  scan to scan: ``cov = cov_random + Q Q^T``.
- ``correlated-consider``: the same process, tracked in the covariance but never estimated
  (a Schmidt-Kalman *consider* filter): the update's gain for ``u_j`` is zero.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np

from features.errors import FeatureError


class NoisePolicy(StrEnum):
    NAIVE = "naive"
    INFLATED = "inflated"
    INFLATED_SOURCES = "inflated-sources"
    BIAS_STATE = "bias-state"
    CORRELATED = "correlated"
    CORRELATED_CONSIDER = "correlated-consider"

    @property
    def correlated(self) -> bool:
        """Whether the policy carries each landmark's systematic error as a correlated
        process (``L`` and the observation geometry on every line)."""
        return self in (NoisePolicy.CORRELATED, NoisePolicy.CORRELATED_CONSIDER)

    @classmethod
    def parse(cls, value) -> NoisePolicy:
        """Accept a policy or its name; a clear error lists the choices otherwise."""
        if isinstance(value, cls):
            return value
        try:
            return cls(str(value))
        except ValueError:
            choices = ", ".join(p.value for p in cls)
            raise FeatureError(
                f"unknown noise policy {value!r}; choose one of: {choices}"
            ) from None


#: the policies ``lineslam demo`` and ``lineslam compare`` run side by side by default
COMPARED_POLICIES = ("naive", "inflated", "bias-state", "correlated")


def line_covariances(
    cov_random: np.ndarray,
    worst: np.ndarray,
    sources: np.ndarray,
    quantization: np.ndarray,
    policy: NoisePolicy,
) -> np.ndarray:
    """Covariances of many lines under ``policy``.

    Parameters
    ----------
    cov_random : (m, 2, 2)
        eq. 11 covariances.
    worst : (m, 2)
        worst-case bound ``(bound_alpha, bound_d)``.
    sources : (m, S, 2)
        signed deterministic per-source errors (quantization excluded), in the order constant,
        range, incidence (and tilt).
    quantization : (m, 2, 2)
        quantization matrices Q.
    """
    policy = NoisePolicy.parse(policy)
    if policy is NoisePolicy.NAIVE:
        return cov_random.copy()
    if policy is NoisePolicy.INFLATED:
        out = cov_random.copy()
        out[:, 0, 0] += worst[:, 0] ** 2
        out[:, 1, 1] += worst[:, 1] ** 2
        return out
    if policy.correlated:  # the systematic error is the estimator's process; quantization stays
        return cov_random + quantization @ np.swapaxes(quantization, 1, 2)
    if policy is NoisePolicy.BIAS_STATE:  # the incidence error is the estimator's state
        sources = sources[:, [0, 1] + list(range(3, sources.shape[1])), :]
    rank_one = np.einsum("msi,msj->mij", sources, sources)
    return cov_random + rank_one + quantization @ np.swapaxes(quantization, 1, 2)
