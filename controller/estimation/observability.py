"""Observability of the estimator's model (PBH test, Hautus 1969).

A mode (eigenvalue lam of A) is unobservable from C iff rank [lam I - A; C] < n. The test
works on the scaled system A_s = S^-1 A S, C_s = W^-1 C S (S: typical state magnitudes, W:
reading noise, so that metres, radians and newtons compare) and takes the smallest singular
value sigma_min of the stacked matrix relative to its largest; below ``tol`` the mode is
unobservable and its null vector (the right singular vector of sigma_min) names it by the
states that carry most of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Mode:
    """One eigenvalue lam (1/s) of A with its PBH margin sigma (relative) and its main states."""

    eigenvalue: complex
    sigma: float
    states: tuple[str, ...]
    weights: tuple[float, ...]

    @property
    def observable(self) -> bool:
        """The PBH margin is above the test's tolerance (sigma > 0)."""
        return self.sigma > 0.0


@dataclass(frozen=True)
class ObservabilityReport:
    """All modes, the unobservable ones; rank = n minus the unobservable modes found."""

    modes: tuple[Mode, ...]
    unobservable: tuple[Mode, ...]
    rank: int
    n: int


def _main_states(v: np.ndarray, names: tuple[str, ...], share: float = 0.9
                 ) -> tuple[tuple[str, ...], tuple[float, ...]]:
    w = np.abs(v) ** 2
    w = w / w.sum()
    order = np.argsort(-w)
    picked, total = [], 0.0
    for i in order:
        picked.append(int(i))
        total += w[i]
        if total >= share:
            break
    return tuple(names[i] for i in picked), tuple(float(w[i]) for i in picked)


def observability(A: np.ndarray, C: np.ndarray, names: tuple[str, ...],
                  state_scale: np.ndarray | None = None, output_scale: np.ndarray | None = None,
                  tol: float = 1e-9) -> ObservabilityReport:
    """PBH test of (A, C) at every distinct eigenvalue.

    Args:
        A: (n, n) continuous state matrix; C: (p, n) output matrix; names: (n,) state names.
        state_scale, output_scale: S (n,) and W (p,) of the module docstring (default ones).
        tol: sigma_min / sigma_max at or below which a mode is unobservable.

    Returns:
        The report: every mode with its margin and main states, the unobservable ones, rank.

    Raises:
        ValueError: the shapes of A, C and names do not match.
    """
    n = A.shape[0]
    if A.shape != (n, n) or C.shape[1] != n or len(names) != n:
        raise ValueError(f"observability: A {A.shape}, C {C.shape}, {len(names)} names")
    S = np.ones(n) if state_scale is None else np.asarray(state_scale, dtype=float)
    W = np.ones(C.shape[0]) if output_scale is None else np.asarray(output_scale, dtype=float)
    As = A * S[None, :] / S[:, None]
    Cs = C * S[None, :] / W[:, None]
    lams = np.linalg.eigvals(As)
    modes, bad = [], []
    seen: list[complex] = []
    for lam in sorted(lams, key=lambda z: (z.real, z.imag)):
        if any(abs(lam - s) <= 1e-8 * max(1.0, abs(s)) for s in seen):
            continue
        seen.append(complex(lam))
        M = np.vstack([lam * np.eye(n) - As, Cs])
        _, sv, vh = np.linalg.svd(M)
        sigma = float(sv[-1] / sv[0])
        states, weights = _main_states(vh[-1].conj(), names)
        mode = Mode(complex(lam), sigma if sigma > tol else 0.0, states, weights)
        modes.append(mode)
        if sigma <= tol:
            bad.append(mode)
    return ObservabilityReport(tuple(modes), tuple(bad), n - len(bad), n)
