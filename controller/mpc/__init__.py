"""The thesis's MPC (Chapter 3): settings, formulation, interior-point and OSQP solvers,
controller."""

from controller.mpc.controller import MpcController, MpcStats, make_mpc
from controller.mpc.formulation import InnerRegion, MpcFormulation, QpData
from controller.mpc.ipm import InteriorPointSolver, SolveResult
from controller.mpc.osqp_solver import OsqpSolver
from controller.mpc.settings import PRESETS, THESIS_SETTINGS, TUNED_SETTINGS, MpcSettings, Weights

__all__ = [
    "PRESETS", "THESIS_SETTINGS", "TUNED_SETTINGS", "InnerRegion", "InteriorPointSolver",
    "MpcController", "MpcFormulation", "MpcSettings", "MpcStats", "OsqpSolver", "QpData",
    "SolveResult", "Weights", "make_mpc",
]
