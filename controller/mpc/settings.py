"""The MPC's parameters: penalty weights (Table B.1, ``Weights``), controller settings
(Appendix B defaults and our implementation choices, ``MpcSettings``) and the named presets
(``PRESETS``: thesis, tuned, preview, preview-sensor). controller/mpc/formulation.py builds the
QP from them; docs/control.md says how each preset was tuned."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from controller.mpc.prediction import TAILS, RoadSettings
from dbc.timing import ACTUATION_DELAY, CYCLE

U0_REGIONS = ("inner", "exact")


@dataclass(frozen=True)
class Weights:
    """Penalty weights of Table B.1 (applied to the normalised outputs, squared in Eq. 3.7)."""

    u: float = 1.0
    defl: float = 0.0
    dvel: float = 0.0
    tire: tuple[float, float, float, float] = (2.5, 2.5, 1.0, 1.0)
    cab_z: float = 0.3
    cab_z_rate: float = 1.0
    cab_z_acc: float = 18.0
    cab_roll: float = 10.0
    cab_pitch: float = 1.0
    chassis_roll_acc: float = 1.0
    chassis_pitch_acc: float = 1.0
    bpillar_z_acc: float = 0.0  # our extension (b-pillar point, where comfort is measured)
    bpillar_x_acc: float = 0.0
    bpillar_z_wk: float = 0.0  # ISO 2631 Wk-weighted b-pillar z acc. (needs iso_filters)
    bpillar_x_wd: float = 0.0  # ISO 2631 Wd-weighted b-pillar x acc. (needs iso_filters)

    def outputs(self) -> np.ndarray:
        """(21,) weights in design_model.OUTPUT_NAMES order."""
        return np.array([self.defl] * 4 + [self.dvel] * 4 + list(self.tire)
                        + [self.cab_z, self.cab_z_rate, self.cab_z_acc, self.cab_roll,
                           self.cab_pitch, self.chassis_roll_acc, self.chassis_pitch_acc,
                           self.bpillar_z_acc, self.bpillar_x_acc])

    def iso_outputs(self) -> np.ndarray:
        """(2,) weights of the ISO-filtered b-pillar outputs (MpcSettings.iso_filters)."""
        return np.array([self.bpillar_z_wk, self.bpillar_x_wd])


@dataclass(frozen=True)
class MpcSettings:
    """Controller parameters (Appendix B defaults) and our implementation choices."""

    ts: float = CYCLE  # s, sampling time
    tau_c: float = ACTUATION_DELAY  # s, computational (actuation) delay, Eq. 3.1
    nu: int = 7  # input horizon
    ny: int = 400  # output horizon
    mu: float = 0.1  # barrier weight (Eq. 3.11), fixed
    eta: float = 0.95  # fraction to the boundary (Eq. 3.21, 3.25)
    n_max: int = 8  # Newton iterations
    kappa: float = 0.9  # rattle-space inclusion threshold (Section 3.2.4)
    weights: Weights = field(default_factory=Weights)
    chord_fractions: tuple[float, ...] = (0.6, 0.9)  # upper-limit chord nodes, F(v_j)/f_max
    overlap: float = 0.005  # eps, normalised force (x u_max N) for steps k >= 1
    rs_rows_max: int = 16  # most rattle-space rows in one QP
    rs_margin: float = 0.0  # m, subtracted from the rattle space (bump-stop onset)
    min_box_width: float = 1e-4  # normalised; narrower u_0 boxes are widened (then clipped)
    # The sent input u_0's box (Eq. 3.6 at k = 0, where the velocity does not depend on U):
    # 'inner' (the thesis: the inner region's chords and cap) or 'exact' (the region's own
    # upper limit f_max tanh(c_max |v| / f_max) less u0_margin N; the chords of steps k >= 1
    # stay, where the velocity is affine in U).
    u0_region: str = "inner"
    u0_margin: float = 20.0  # N below the exact upper limit ('exact')
    damper_lag: bool = True  # model the damper's first-order force lag (dampers.time_constant)
    # What the passivity rows of steps k >= 1 constrain (Eq. 3.6): 'demand' (the thesis: the
    # optimised input u_k at v_k) or 'force' (ours, needs damper_lag: the lagged force w_k,
    # the force the damper really applies, at v_k, for k = 1..Nu; see _passivity_rows).
    passivity_on: str = "demand"
    iso_filters: bool = False  # append ISO 2631 Wk/Wd filters of the b-pillar accelerations
    # Beyond-thesis prediction (controller/mpc/prediction.py): the law assumed for k > Nu
    # ('passive': Eq. 3.2, c_b = 1; 'lq': the unconstrained LQ of these weights, Eq. T.1) with
    # its input-weight factor and stand-in weight of the ISO b-pillar terms; road-force states.
    tail: str = "passive"
    tail_r_scale: float = 10.0
    tail_bpillar_scale: float = 0.5
    road: RoadSettings | None = None
    preview_s: float = 0.0  # s, road-force preview over the horizon (0: none; preview.py)
    # Lift-off rows (ours; MpcFormulation.liftoff_rows): the predicted dynamic tyre force
    # y9-12 of steps 1..liftoff_steps stays above -liftoff[i] x tyre i's static load (the tyre
    # keeps contact in the linear prediction) where the passive emulation's prediction comes
    # within kappa of that bound, at most liftoff_rows_max rows per tyre (the deepest);
    # 0: none for that tyre (FL, FR, RL, RR).
    liftoff: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    liftoff_steps: int = 60
    liftoff_rows_max: int = 1

    def __post_init__(self) -> None:
        if self.passivity_on not in ("demand", "force") or (
                self.passivity_on == "force" and not self.damper_lag):
            raise ValueError(f"MpcSettings: passivity_on must be 'demand' or 'force' (the "
                             f"latter with damper_lag), got {self.passivity_on!r}, "
                             f"damper_lag={self.damper_lag}")
        if self.tail not in TAILS or self.tail_r_scale <= 0 or self.tail_bpillar_scale < 0:
            raise ValueError(f"MpcSettings: tail must be one of {', '.join(TAILS)} with "
                             f"tail_r_scale > 0, tail_bpillar_scale >= 0; got {self.tail!r}, "
                             f"{self.tail_r_scale}, {self.tail_bpillar_scale}")
        if not (0 < self.ts and 0 <= self.tau_c and self.nu >= 1 and self.ny > self.nu):
            raise ValueError(f"MpcSettings: need ts > 0, tau_c >= 0, 1 <= nu < ny; got {self}")
        if not (0 < self.eta < 1 and 0 < self.kappa <= 1 and self.mu > 0 and self.n_max >= 0):
            raise ValueError("MpcSettings: need 0 < eta < 1, 0 < kappa <= 1, mu > 0, n_max >= 0")
        if self.u0_region not in U0_REGIONS or not 0 <= self.u0_margin < 1e4:
            raise ValueError(f"MpcSettings: u0_region must be one of {', '.join(U0_REGIONS)} "
                             f"with 0 <= u0_margin < 1e4 N; got {self.u0_region!r}, "
                             f"{self.u0_margin!r}")
        lift = np.asarray(self.liftoff, dtype=float)
        if (lift.shape != (4,) or not np.all((lift >= 0) & (lift <= 2))
                or self.liftoff_steps < 1 or self.liftoff_rows_max < 1):
            raise ValueError(f"MpcSettings: liftoff must be 4 fractions of the static tyre load "
                             f"in [0, 2], liftoff_steps and liftoff_rows_max >= 1; got "
                             f"{self.liftoff!r}, {self.liftoff_steps!r}, "
                             f"{self.liftoff_rows_max!r}")
        fr = np.asarray(self.chord_fractions)
        if fr.size == 0 or np.any(np.diff(fr) <= 0) or fr[0] <= 0 or fr[-1] >= 1:
            raise ValueError(f"MpcSettings.chord_fractions must increase in (0, 1): {fr}")


# Appendix B exactly (no damper lag, no ISO filters, Table B.1 weights).
THESIS_SETTINGS = MpcSettings(damper_lag=False, iso_filters=False)
# Our tuning on the random road (docs/control.md): damper lag and ISO-weighted b-pillar
# accelerations in the objective, cab z'' weight reduced; Table B.1 otherwise; the LQ tail law
# beyond the input horizon (controller/mpc/prediction.py, Eq. T.1) instead of the passive truck,
# barrier weight mu = 0.05 (Appendix B: 0.1).
TUNED_WEIGHTS = Weights(cab_z_acc=5.0, bpillar_z_wk=30.0, bpillar_x_wd=18.0)
# Chord nodes up to 0.99 f_max (the inner region's cap; (0.6, 0.9) caps at 0.9 f_max), and
# the sent input's box at the exact region (the chords lie up to 420 N under it).
FULL_RANGE_CHORDS = (0.5, 0.8, 0.93, 0.99)
TUNED_SETTINGS = MpcSettings(damper_lag=True, iso_filters=True, weights=TUNED_WEIGHTS,
                             tail="lq", tail_r_scale=10.0, tail_bpillar_scale=0.5, mu=0.05,
                             chord_fractions=FULL_RANGE_CHORDS, u0_region="exact")
# The MPC with 0.3 s of road preview (controller/mpc/preview.py; mpc-oracle, mpc-preview,
# mpc-preview-wheelbase): 0.3 s covers the wheelbase at 70 km/h (0.2 s) and what the preview
# sensor still sees after its worst-case age (docs/preview.md). With the road known, lower
# b-pillar weights (Wk 20, Wd 9) do better on the random road (docs/control.md, "Headroom").
PREVIEW_WEIGHTS = replace(TUNED_WEIGHTS, bpillar_z_wk=20.0, bpillar_x_wd=9.0)
PREVIEW_SETTINGS = replace(TUNED_SETTINGS, weights=PREVIEW_WEIGHTS, preview_s=0.3)
# mpc-preview's weights: the sensor's road (the MAP road of controller/mpc/road_estimate.py)
# keeps the preview preset's Wd 9 and asks for tyre weights x1.8 of the tuned ones
# (4.5, 4.5, 1.8, 1.8), to hold the front tyre force (docs/control.md, tuned on seeds 10-11
# at the default tau_c = 5 ms; at tau_c = 2.5 ms x1.4 is the choice: "The actuation delay").
PREVIEW_SENSOR_WEIGHTS = replace(PREVIEW_WEIGHTS, tire=(4.5, 4.5, 1.8, 1.8))
PREVIEW_SENSOR_SETTINGS = replace(PREVIEW_SETTINGS, weights=PREVIEW_SENSOR_WEIGHTS)
# mpc-preview with lift-off rows on the rear tyres at 0.95 of their static load: the rear
# tyre's landing after a wheel hop sets the truck's largest tyre force on the bumps
# (docs/control.md, "Lift-off rows"); the random road never reaches the rows.
PREVIEW_LIFTOFF_SETTINGS = replace(PREVIEW_SENSOR_SETTINGS, liftoff=(0.0, 0.0, 0.95, 0.95))
PRESETS = {"thesis": THESIS_SETTINGS, "tuned": TUNED_SETTINGS, "preview": PREVIEW_SETTINGS,
           "preview-sensor": PREVIEW_SENSOR_SETTINGS,
           "preview-sensor-liftoff": PREVIEW_LIFTOFF_SETTINGS}
