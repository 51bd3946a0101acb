"""Frequency responses of the design model and of the linearised plant (thesis Fig. 2.7-2.10).

Pairs (thesis Section 2.2.7): inputs road height under the front-left / rear-left wheel (r1, r3)
and damper force FL / RL (u1, u3); outputs suspension deflection and dynamic tyre force at the
same wheel, and the cab's vertical acceleration (at the cab CoG). Both models are taken with the
passive dampers in place (c_b = 1) and the damper force acting on top of them, which is how an
actuator force is added to the passive truck; road inputs include the tyre-damping road-rate
term (c * r').

The plant (plant/truck.py) is linear around static equilibrium while every tyre is in contact
and no bump stop is engaged; :func:`plant_linear_system` rebuilds that linear part from the
plant's own matrices, and tests check it against finite differences of the plant's force
function.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.design_model import Y_CAB_ACC, Y_DEFL, Y_TIRE, DesignModel

INPUTS = ("road_fl", "road_rl", "force_fl", "force_rl")
OUTPUTS = ("defl", "tire", "cab_acc")  # deflection/tyre force at the input's wheel; cab z''


@dataclass(frozen=True)
class LinearRoadSystem:
    """x' = A x + B_u u + B_r r + B_rd r',  y = C x + D_u u + D_r r + D_rd r' (SI)."""

    A: np.ndarray
    Bu: np.ndarray
    Br: np.ndarray
    Brd: np.ndarray
    C: np.ndarray  # rows: defl FL..RR (4), tyre FL..RR (4), cab z'' (1)
    Du: np.ndarray
    Dr: np.ndarray
    Drd: np.ndarray

    def frf(self, f_hz: np.ndarray) -> np.ndarray:
        """Frequency responses OUTPUTS x INPUTS (defl and tyre at the input's wheel).

        Args:
            f_hz: (k,) frequencies, Hz.

        Returns:
            (k, 3, 4) complex: m, N or m/s^2 per m of road height or per N of damper force.
        """
        n = self.A.shape[0]
        out = np.empty((len(f_hz), 3, 4), dtype=complex)
        wheel = (0, 2, 0, 2)
        for i, f in enumerate(np.asarray(f_hz, dtype=float)):
            s = 2j * np.pi * f
            Bin = np.hstack([self.Br[:, [0, 2]] + s * self.Brd[:, [0, 2]], self.Bu[:, [0, 2]]])
            Din = np.hstack([self.Dr[:, [0, 2]] + s * self.Drd[:, [0, 2]], self.Du[:, [0, 2]]])
            H = self.C @ np.linalg.solve(s * np.eye(n) - self.A, Bin) + Din  # (9, 4)
            for j, w in enumerate(wheel):
                out[i, 0, j] = H[w, j]
                out[i, 1, j] = H[4 + w, j]
                out[i, 2, j] = H[8, j]
        return out


def design_linear_system(model: DesignModel, cb: float = 1.0) -> LinearRoadSystem:
    """The design model (Eq. 2.8-2.9, relative states) as a LinearRoadSystem.

    Args:
        cb: passive-damper scale c_b (1: passive dampers in place, the FRF comparison's case).
    """
    sys = model.relative(cb)
    Br, Brd = model.relative_road(cb)
    Dr, Drd = model.road_feedthrough(cb)
    rows = list(range(Y_DEFL.start, Y_DEFL.stop)) + list(range(Y_TIRE.start, Y_TIRE.stop)) \
        + [Y_CAB_ACC]
    return LinearRoadSystem(A=sys.A, Bu=sys.B, Br=Br, Brd=Brd, C=sys.C[rows], Du=sys.D[rows],
                            Dr=Dr[rows], Drd=Drd[rows])


def plant_linear_system(plant) -> LinearRoadSystem:
    """Linear part of a passive-mode plant.truck.TruckPlant around static equilibrium.

    q'' = M^-1 [(K - T^T k T) q + (C - T^T c T) q' + T^T (k r + c r') + D^T u] with T the tyre
    contact rows and D the damper rows (plant/truck_model.py); outputs y = D q, tyre force
    k (r - T q) + c (r' - T q'), and the cab CoG heave acceleration.

    Raises:
        ValueError: the plant's dampers are not passive.
    """
    if plant.mode != "passive":
        raise ValueError("plant_linear_system: build the plant with dampers='passive'")
    from plant.truck_model import I_ as COORD  # the plant's coordinate index (zc)

    g = plant.geo
    nd = g.mass.shape[0]
    Minv = np.linalg.inv(g.mass)
    T, k, c = g.tire_d, g.tire_k, g.tire_c
    Kq = plant.K_total - T.T @ (k[:, None] * T)
    Cq = plant.C_total - T.T @ (c[:, None] * T)
    A = np.block([[np.zeros((nd, nd)), np.eye(nd)], [Minv @ Kq, Minv @ Cq]])
    Z = np.zeros((nd, 4))
    Bu = np.vstack([Z, Minv @ g.damper_d.T])
    Br = np.vstack([Z, Minv @ T[:4].T * k[:4]])
    Brd = np.vstack([Z, Minv @ T[:4].T * c[:4]])
    C = np.zeros((9, 2 * nd))
    C[:4, :nd] = g.damper_d
    C[4:8, :nd] = -k[:4, None] * T[:4]
    C[4:8, nd:] = -c[:4, None] * T[:4]
    zc = COORD["zc"]
    C[8] = A[nd + zc]
    Du = np.zeros((9, 4))
    Du[8] = Bu[nd + zc]
    Dr, Drd = np.zeros((9, 4)), np.zeros((9, 4))
    Dr[4:8] = np.diag(k[:4])
    Drd[4:8] = np.diag(c[:4])
    Dr[8], Drd[8] = Br[nd + zc], Brd[nd + zc]
    return LinearRoadSystem(A=A, Bu=Bu, Br=Br, Brd=Brd, C=C, Du=Du, Dr=Dr, Drd=Drd)


def band_log_error(H_ref: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Median |log10 |H| - log10 |H_ref|| over the frequency axis.

    Args:
        H_ref, H: (k, 3, 4) responses (LinearRoadSystem.frf).

    Returns:
        (3, 4) decades.
    """
    return np.median(np.abs(np.log10(np.abs(H) + 1e-300) - np.log10(np.abs(H_ref) + 1e-300)),
                     axis=0)


def plot_frf(f_hz: np.ndarray, curves: dict[str, np.ndarray], path: str) -> None:
    """Save a 3x4 grid of magnitude plots (rows OUTPUTS, columns INPUTS) as a PNG.

    Args:
        f_hz: (k,) frequencies, Hz.
        curves: label -> (k, 3, 4) response (LinearRoadSystem.frf).
        path: the PNG file.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    units_out = {"defl": "m", "tire": "N", "cab_acc": "m/s^2"}
    units_in = {"road": "m", "force": "N"}
    fig, axes = plt.subplots(3, 4, figsize=(15, 9), sharex=True)
    for i, o in enumerate(OUTPUTS):
        for j, u in enumerate(INPUTS):
            ax = axes[i, j]
            for label, H in curves.items():
                ax.loglog(f_hz, np.abs(H[:, i, j]), label=label)
            ax.axvspan(2, 20, color="0.92", zorder=0)
            ax.grid(True, which="both", lw=0.3)
            if i == 0:
                ax.set_title(f"from {u}")
            if j == 0:
                ax.set_ylabel(f"{o} [{units_out[o]}/{units_in[u.split('_')[0]]}]")
            if i == 2:
                ax.set_xlabel("frequency [Hz]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Design model vs linearised plant (thesis Fig. 2.7-2.10; grey: 2-20 Hz)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    """Regenerate docs/img/frf_design_vs_plant.png (loaded truck, design model = loaded)."""
    from controller.design_model import build_design_model
    from plant.params import UNLOADED_PARAMS, load_params
    from plant.truck import TruckPlant

    f = np.logspace(np.log10(0.5), np.log10(30.0), 160)
    loaded, unloaded = load_params(), load_params(UNLOADED_PARAMS)
    design = design_linear_system(build_design_model(loaded)).frf(f)
    curves = {
        "plant (loaded)": plant_linear_system(TruckPlant(loaded, "passive")).frf(f),
        "design model (loaded)": design,
        "plant (unloaded)": plant_linear_system(TruckPlant(unloaded, "passive")).frf(f),
    }
    plot_frf(f, curves, "docs/img/frf_design_vs_plant.png")


if __name__ == "__main__":
    main()
