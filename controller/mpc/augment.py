"""Augmentations of the design model's normalised system for the MPC's prediction: the damper
lag states and the ISO 2631 Wk / Wd filters of the b-pillar accelerations (MpcSettings
damper_lag, iso_filters), or the two zero output rows in place of the filtered outputs."""

from __future__ import annotations

import numpy as np

from controller.design_model import StateSpace


def with_lag(sys: StateSpace, tau: float) -> StateSpace:
    """Append the dampers' first-order lag w' = (u - w)/tau to ``sys``.

    The force acting is w (a state), the input is the demand. Outputs' direct force terms move
    onto w.

    Args:
        sys: n states, m inputs (the forces).
        tau: the lag's time constant, s (> 0).

    Returns:
        The system with n + m states (lag states ``lag_<input>`` last) and D = 0.
    """
    n, m = sys.B.shape
    A = np.block([[sys.A, sys.B], [np.zeros((m, n)), -np.eye(m) / tau]])
    B = np.vstack([np.zeros((n, m)), np.eye(m) / tau])
    C = np.hstack([sys.C, sys.D])
    names = sys.state_names + tuple(f"lag_{i}" for i in sys.input_names)
    return StateSpace(A, B, C, np.zeros_like(sys.D), names, sys.input_names, sys.output_names)


# Low-order fits of the ISO 2631-1 weightings (notes 2.5, within 3 % of the standard 0.5-16 Hz).
WK_FIT = ([87.72, 1138.0, 11336.0, 5452.0, 5509.0],
          [1.0, 92.6854, 2549.83, 25969.0, 81057.0, 79783.0])
WD_FIT = ([12.66, 163.7, 60.04, 12.79], [1.0, 23.77, 236.1, 692.8, 983.4])
Y_BP_Z, Y_BP_X = 19, 20  # b-pillar acceleration rows of the design model's outputs


def tf2ss(num, den) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Controllable canonical form of a proper SISO transfer function num/den.

    Local, because importing scipy.signal takes seconds.

    Args:
        num: numerator coefficients, highest power first (degree <= that of den).
        den: denominator coefficients, highest power first (order n).

    Returns:
        (A (n, n), B (n,), C (n,), D scalar).
    """
    den = np.asarray(den, dtype=float)
    num = np.asarray(num, dtype=float)
    den, num = den / den[0], num / den[0]
    n = den.size - 1
    b = np.concatenate([np.zeros(n + 1 - num.size), num])
    d = float(b[0])
    A = np.zeros((n, n))
    A[0] = -den[1:]
    A[1:, :-1] = np.eye(n - 1)
    B = np.zeros(n)
    B[0] = 1.0
    C = b[1:] - d * den[1:]
    return A, B, C, d


def with_iso_filters(sys: StateSpace) -> StateSpace:
    """Append Wk (b-pillar z'') and Wd (b-pillar x'') filter states and their two outputs.

    Filter f: x_f' = A_f x_f + B_f y_in, y_f = C_f x_f + D_f y_in with y_in = C_in x + D_in u,
    so the cascade stays linear in (x, x_f) and u (the filter input is a model output).

    Args:
        sys: the normalised system with the 21 design-model outputs (rows Y_BP_Z, Y_BP_X).

    Returns:
        The system with the filter states ``iso_<q>`` last and 23 outputs (+ bpillar_z_wk,
        bpillar_x_wd).
    """
    A, B, C, D = sys.A, sys.B, sys.C, sys.D
    blocks = []
    for row, (num, den) in ((Y_BP_Z, WK_FIT), (Y_BP_X, WD_FIT)):
        blocks.append((row, *tf2ss(num, den)))
    n, m = B.shape
    nf = sum(b[1].shape[0] for b in blocks)
    Aa = np.zeros((n + nf, n + nf))
    Aa[:n, :n] = A
    Ba = np.vstack([B, np.zeros((nf, m))])
    Ca = np.vstack([np.hstack([C, np.zeros((C.shape[0], nf))]), np.zeros((2, n + nf))])
    Da = np.vstack([D, np.zeros((2, m))])
    i = n
    for j, (row, Af, Bf, Cf, Df) in enumerate(blocks):
        k = Af.shape[0]
        Aa[i:i + k, i:i + k] = Af
        Aa[i:i + k, :n] = np.outer(Bf, C[row])
        Ba[i:i + k] = np.outer(Bf, D[row])
        Ca[C.shape[0] + j, :n] = Df * C[row]
        Ca[C.shape[0] + j, i:i + k] = Cf
        Da[C.shape[0] + j] = Df * D[row]
        i += k
    names = sys.state_names + tuple(f"iso_{q}" for q in range(nf))
    return StateSpace(Aa, Ba, Ca, Da, names, sys.input_names,
                      sys.output_names + ("bpillar_z_wk", "bpillar_x_wd"))


def pad_outputs(sys: StateSpace) -> StateSpace:
    """``sys`` with two zero output rows in place of the ISO-filtered ones (iso_filters off)."""
    z = np.zeros((2, sys.A.shape[0]))
    return StateSpace(sys.A, sys.B, np.vstack([sys.C, z]), np.vstack([sys.D, z[:, :4] * 0]),
                      sys.state_names, sys.input_names,
                      sys.output_names + ("bpillar_z_wk", "bpillar_x_wd"))
