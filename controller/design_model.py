"""The controller's 11-DoF linear design model of the tractor (thesis Section 2.2).

Built from a TruckParams file (``--design-params``; default the loaded truck) and derived here
independently of the plant's code. Conventions are those of plant/state.py (x forward, y left,
z up; roll positive = left side up; pitch positive = nose down; u_i positive = expanding;
deflection y_i positive = extension), which differ in places from the thesis's figures.

Readings of the garbled equations (PDF text extraction lost the layout):

* Eq. 2.2  x~_DoF = [z12, phi12, z34, phi34, z_t, phi_tf, phi_tr, theta_t, z_c, phi_c, theta_c],
  u = [u1..u4] damper forces (FL, FR, RL, RR), r = [r1..r4] road heights under the tractor wheels.
* Eq. 2.3  s = k_pars = [k1, k2, k3, k4, k_t12, k_t12phi, k_t34, k_t34phi, k_tphi, k_cz, k_cphi,
  k_ctheta] (tyres, front axle heave/roll, rear axle heave/roll, frame torsion, cab heave/roll/
  pitch); b_pars the same order with damping coefficients.
* Eq. 2.4  w_s = sqrt(b_t34phi / b_t34): two dampers b/2 at +-w_s give heave damping b and roll
  damping b*w_s^2. We take w_s = damper_spacing/2 from the parameter file (where the dampers, and
  the plant's deflection sensors, really are) and build the passive roll damping of the c_b = 1
  system as 2*b_pass*w_s^2, so Eq. 2.4 holds by construction.
* Eq. 2.5  S_kb(s) is symmetric; upper triangle (w = half track of the axle concerned):
  (1,1) -s1-s2-s5, (1,2) w(s2-s1), (1,5) s5, (1,8) -l_t1 s5;
  (2,2) -(s1+s2)w^2-s6, (2,6) s6;  (3,3) -s3-s4-s7, (3,4) w(s4-s3), (3,5) s7, (3,8) l_t2 s7;
  (4,4) -(s3+s4)w^2-s8, (4,7) s8;  (5,5) -s5-s7-s10, (5,8) l_c s10 + l_t1 s5 - l_t2 s7, (5,9) s10;
  (6,6) -s6-s9-s11, (6,7) s9, (6,10) s11;  (7,7) -s8-s9;
  (8,8) -l_t1^2 s5 - l_t2^2 s7 - l_c^2 s10 - s12, (8,9) -l_c s10, (8,11) s12;
  (9,9) -s10; (10,10) -s11; (11,11) -s12.
  This is exactly what our signs give (front axle at -l_t1*theta_t, rear at +l_t2*theta_t, cab
  at -l_c*theta_t), i.e. the thesis's figure uses the same pitch sign as we do.
* Eq. 2.6  G_u rows: z12 [-1,-1,0,0], phi12 [-w_s,w_s,0,0], z34 [0,0,-1,-1], phi34 [0,0,-w_s,w_s],
  z_t [1,1,1,1], phi_tf [w_s,-w_s,0,0], phi_tr [0,0,w_s,-w_s], theta_t [-l_t1,-l_t1,l_t2,l_t2];
  G_r rows: z12 [k1,k2,0,0], phi12 [k1 w,-k2 w,0,0], z34 [0,0,k3,k4], phi34 [0,0,k3 w,-k4 w].
* Eq. 2.7-2.8  M x~'' = S_kb(k) x~ + S_kb(b) x~' + G_u u + G_r r, first-order form as printed.
  Tyre damping (in S_kb(b) s1..s4) needs the road rate r' as well; we keep it in a separate
  input matrix ``B_rdot`` (the thesis's G_r has stiffness only). The MPC assumes r = r' = 0.
* Eq. 2.9  outputs: y1-4 deflections at the dampers, y5-8 their rates, y9-12 dynamic tyre forces
  k_i (r_i - z_axle -+ w phi_axle) (+ tyre damping), y13-15 z_c, z_c', z_c'', y16-17 phi_c,
  theta_c; we append y18 phi_tf'' and y19 theta_t'' (Table B.1 weights them) and y20-21 the
  vertical and longitudinal acceleration of the cab b-pillar point (weight 0 by default).
* Eq. 2.10-2.11  x = T x~ with the relative state of plant/state.py; A <- T A T^-1, B <- T B,
  C <- C T^-1.
* Eq. 2.12  B <- B S_u, C <- S_y^-1 C, D <- S_y^-1 D S_u with the maxima of Table B.2.
* Eq. 2.13-2.17  see :func:`trailer_projection`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg

from plant.params import TruckParams
from plant.state import N_DAMPERS, N_STATES, STATE_NAMES

ABS_DOF_NAMES: tuple[str, ...] = (
    "z12", "phi12", "z34", "phi34", "z_t", "phi_tf", "phi_tr", "theta_t", "z_c", "phi_c",
    "theta_c",
)
N_DOF = len(ABS_DOF_NAMES)  # 11
ABS_STATE_NAMES = ABS_DOF_NAMES + tuple(n + "_rate" for n in ABS_DOF_NAMES)
INPUT_NAMES = ("u_fl", "u_fr", "u_rl", "u_rr")
ROAD_NAMES = ("r_fl", "r_fr", "r_rl", "r_rr")
OUTPUT_NAMES: tuple[str, ...] = (
    "defl_fl", "defl_fr", "defl_rl", "defl_rr",  # y1-4, m
    "dvel_fl", "dvel_fr", "dvel_rl", "dvel_rr",  # y5-8, m/s
    "tire_fl", "tire_fr", "tire_rl", "tire_rr",  # y9-12, N (positive = more load)
    "cab_z", "cab_z_rate", "cab_z_acc",  # y13-15, m, m/s, m/s^2
    "cab_roll", "cab_pitch",  # y16-17, rad
    "chassis_front_roll_acc", "chassis_pitch_acc",  # y18-19, rad/s^2
    "bpillar_z_acc", "bpillar_x_acc",  # y20-21, m/s^2 (our extension; weight 0 in Table B.1)
)
N_OUTPUTS = len(OUTPUT_NAMES)  # 21
Y_DEFL = slice(0, 4)
Y_DVEL = slice(4, 8)
Y_TIRE = slice(8, 12)
Y_CAB_ACC = 14

# Index of each DoF in x~_DoF (Eq. 2.2).
_Z12, _P12, _Z34, _P34, _ZT, _PTF, _PTR, _TT, _ZC, _PC, _TC = range(N_DOF)


@dataclass(frozen=True)
class StateSpace:
    """Continuous LTI system x' = A x + B u, y = C x + D u (python-control-like, SI units)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]

    def __post_init__(self) -> None:
        n, m, p = self.A.shape[0], self.B.shape[1], self.C.shape[0]
        if self.A.shape != (n, n) or self.B.shape != (n, m) or self.C.shape != (p, n) \
                or self.D.shape != (p, m):
            raise ValueError(f"StateSpace: inconsistent shapes A{self.A.shape} B{self.B.shape} "
                             f"C{self.C.shape} D{self.D.shape}")
        for names, size, what in ((self.state_names, n, "state"), (self.input_names, m, "input"),
                                  (self.output_names, p, "output")):
            if len(names) != size:
                raise ValueError(f"StateSpace: {len(names)} {what} names for {size} {what}s")

    def discretise(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Zero-order-hold discretisation via the augmented matrix exponential.

        Args:
            dt: sample time, s.

        Returns:
            (Ad (n, n), Bd (n, m)).
        """
        n, m = self.B.shape
        aug = np.zeros((n + m, n + m))
        aug[:n, :n] = self.A
        aug[:n, n:] = self.B
        e = scipy.linalg.expm(aug * dt)
        return e[:n, :n], e[:n, n:]

    def frequency_response(self, f_hz: np.ndarray) -> np.ndarray:
        """Transfer matrix C (jw I - A)^-1 B + D, w = 2 pi f.

        Args:
            f_hz: (k,) frequencies, Hz.

        Returns:
            (k, p, m) complex, output units per input unit.
        """
        n = self.A.shape[0]
        out = np.empty((len(f_hz), self.C.shape[0], self.B.shape[1]), dtype=complex)
        for i, f in enumerate(np.asarray(f_hz, dtype=float)):
            s = 2j * np.pi * f
            out[i] = self.C @ np.linalg.solve(s * np.eye(n) - self.A, self.B) + self.D
        return out


@dataclass(frozen=True)
class TrailerProjection:
    """Result of Eq. 2.13-2.17: the trailer seen by the tractor chassis in heave and pitch.

    m_eff: mass the trailer adds at the fifth wheel (kg); delta_l: rearward shift of the chassis
    reference point (m); mass, pitch_inertia: apparent chassis mass (kg) and pitch inertia about
    the shifted point (kg*m^2).
    """

    m_eff: float
    delta_l: float
    mass: float
    pitch_inertia: float


def trailer_projection(m_t: float, i_t: float, m_s: float, i_s: float, l2: float,
                       l3: float) -> TrailerProjection:
    """Thesis Eq. 2.13-2.17: project a semitrailer body pinned at the fifth wheel onto the chassis.

    Reading of the garbled equations: m_t z_t'' = F - R, I_t theta_t'' = M - l2 R,
    m_s z_s'' = R, I_s theta_s'' = -l3 R, and the pin (2.13) z_t'' + l2 theta_t'' = z_s'' - l3
    theta_s''. Eliminating R gives R = m_e (z_t'' + l2 theta_t'') with
    m_e = I_s m_s / (m_s l3^2 + I_s) (Eq. 2.14). With z_t = z~_t - dl theta_t and (Eq. 2.16)
    dl = I_s l2 m_s / (m_t (m_s l3^2 + I_s) + I_s m_s) = m_e l2 / (m_t + m_e) the heave row
    decouples (Eq. 2.15) and Eq. 2.17 reads m_t <- m_t + m_e,
    I_t <- I_t + I_s m_s m_t l2^2 / (m_s m_t l3^2 + I_s (m_s + m_t)) = I_t + m_e m_t l2^2/(m_t+m_e),
    l_t1 <- l_t1 + dl. That is a point mass m_e at the fifth wheel; l3 = 0 gives m_e = m_s.

    Args:
        m_t, i_t: tractor chassis mass, kg, and pitch inertia, kg*m^2.
        m_s, i_s: trailer body mass, kg, and pitch inertia, kg*m^2.
        l2: fifth wheel behind the chassis CoG, m.
        l3: trailer CoG behind the kingpin, m.
    """
    if i_s <= 0 and l3 != 0:
        raise ValueError("trailer_projection: i_s must be positive when l3 != 0")
    m_e = m_s if l3 == 0 else i_s * m_s / (m_s * l3**2 + i_s)
    dl = m_e * l2 / (m_t + m_e)
    return TrailerProjection(m_eff=m_e, delta_l=dl, mass=m_t + m_e,
                             pitch_inertia=i_t + m_e * m_t * l2**2 / (m_t + m_e))


@dataclass(frozen=True)
class Geometry:
    """Lengths of the design model (m), Table B.4, measured from the (apparent) chassis CoG."""

    lt1: float  # CoG to front axle (front axle ahead)
    lt2: float  # CoG to rear axle (behind)
    lc: float  # CoG to cab CoG (cab ahead)
    w12: float  # half track, front (tyre contact)
    w34: float  # half track, rear
    ws12: float  # damper half spacing, front (Eq. 2.4)
    ws34: float  # damper half spacing, rear


@dataclass(frozen=True)
class Maxima:
    """Normalisation maxima of Table B.2 (Eq. 2.12), SI units."""

    u: float = 2250.0  # N, damper force
    r: float = 0.05  # m, road height
    defl: float = 0.15  # m
    dvel: float = 1.0  # m/s
    tire: float = 5000.0  # N
    cab_z: float = 0.05  # m
    cab_z_rate: float = 0.3  # m/s
    cab_z_acc: float = 1.0  # m/s^2
    cab_roll: float = 0.05  # rad
    cab_pitch: float = 0.05  # rad
    chassis_roll_acc: float = 2.0  # rad/s^2
    chassis_pitch_acc: float = 2.0  # rad/s^2
    bpillar_acc: float = 1.0  # m/s^2 (not in Table B.2: our extension)

    def outputs(self) -> np.ndarray:
        """(21,) maxima in OUTPUT_NAMES order."""
        return np.array([self.defl] * 4 + [self.dvel] * 4 + [self.tire] * 4
                        + [self.cab_z, self.cab_z_rate, self.cab_z_acc, self.cab_roll,
                           self.cab_pitch, self.chassis_roll_acc, self.chassis_pitch_acc,
                           self.bpillar_acc, self.bpillar_acc])


@dataclass(frozen=True)
class DesignOptions:
    """How the design model reads the parameter file (documented choices, see docs/control.md).

    trailer: "kingpin" (default) puts the trailer's static kingpin share as a point mass on the
    fifth wheel (Eq. 2.17 with m_s = kingpin load, l3 = 0: keeps the tractor's static axle loads
    exact); "free" is the thesis's literal free trailer body pinned at the kingpin (m_s = trailer
    sprung mass, l3 = kingpin-to-CoG, I_s = trailer pitch inertia); "none" ignores the trailer.
    trailer_roll_share: fraction of the trailer's kingpin share of roll inertia added to the rear
    chassis body (Section 2.2.1: the trailer's front body inertia is lumped into the rear chassis).
    """

    trailer: str = "kingpin"
    trailer_roll_share: float = 1.0


def skb_matrix(s: np.ndarray, g: Geometry) -> np.ndarray:
    """Thesis Eq. 2.5: the stiffness (s = k_pars) or damping (s = b_pars) matrix S_kb(s).

    Args:
        s: (12,) in Eq. 2.3 order: N/m and N*m/rad (or N*s/m and N*m*s/rad).
        g: lengths of the design model.

    Returns:
        (11, 11) symmetric, over x~_DoF of Eq. 2.2.
    """
    s1, s2, s3, s4, s5, s6, s7, s8, s9, s10, s11, s12 = np.asarray(s, dtype=float)
    w, v = g.w12, g.w34
    S = np.zeros((N_DOF, N_DOF))
    S[0, 0], S[0, 1], S[0, 4], S[0, 7] = -s1 - s2 - s5, w * (s2 - s1), s5, -g.lt1 * s5
    S[1, 1], S[1, 5] = -(s1 + s2) * w**2 - s6, s6
    S[2, 2], S[2, 3], S[2, 4], S[2, 7] = -s3 - s4 - s7, v * (s4 - s3), s7, g.lt2 * s7
    S[3, 3], S[3, 6] = -(s3 + s4) * v**2 - s8, s8
    S[4, 4], S[4, 7], S[4, 8] = -s5 - s7 - s10, g.lc * s10 + g.lt1 * s5 - g.lt2 * s7, s10
    S[5, 5], S[5, 6], S[5, 9] = -s6 - s9 - s11, s9, s11
    S[6, 6] = -s8 - s9
    S[7, 7] = -g.lt1**2 * s5 - g.lt2**2 * s7 - g.lc**2 * s10 - s12
    S[7, 8], S[7, 10] = -g.lc * s10, s12
    S[8, 8], S[9, 9], S[10, 10] = -s10, -s11, -s12
    return np.triu(S) + np.triu(S, 1).T


def gu_matrix(g: Geometry) -> np.ndarray:
    """Thesis Eq. 2.6: G_u, the generalised forces of the four damper forces.

    Returns:
        (11, 4): force (N) or moment (N*m) on x~_DoF per N of u, FL FR RL RR.
    """
    G = np.zeros((N_DOF, 4))
    G[_Z12, :2] = -1.0
    G[_P12, :2] = [-g.ws12, g.ws12]
    G[_Z34, 2:] = -1.0
    G[_P34, 2:] = [-g.ws34, g.ws34]
    G[_ZT, :] = 1.0
    G[_PTF, :2] = [g.ws12, -g.ws12]
    G[_PTR, 2:] = [g.ws34, -g.ws34]
    G[_TT, :] = [-g.lt1, -g.lt1, g.lt2, g.lt2]
    return G


def gr_matrix(k: np.ndarray, g: Geometry) -> np.ndarray:
    """Thesis Eq. 2.6: G_r, the generalised forces of the road heights under the tractor wheels.

    Args:
        k: (>= 4,) tyre stiffnesses FL FR RL RR first, N/m (k_pars); with the tyre damping
            (N*s/m) in place of k the result is the road-rate matrix.

    Returns:
        (11, 4): force (N) or moment (N*m) per m of road height (per m/s of road rate).
    """
    k1, k2, k3, k4 = np.asarray(k, dtype=float)[:4]
    G = np.zeros((N_DOF, 4))
    G[_Z12, :2] = [k1, k2]
    G[_P12, :2] = [k1 * g.w12, -k2 * g.w12]
    G[_Z34, 2:] = [k3, k4]
    G[_P34, 2:] = [k3 * g.w34, -k4 * g.w34]
    return G


def transformation_matrix(g: Geometry) -> np.ndarray:
    """Thesis Eq. 2.10: T with x = T x~ (the plant/state.py relative state from Eq. 2.2's x~).

    Returns:
        (22, 22) block-diagonal: the 11x11 Td for the positions and for the rates.
    """
    Td = np.zeros((N_DOF, N_DOF))
    # y_i = chassis point - axle point at damper i (left dampers at +w_s).
    Td[0, [_ZT, _PTF, _TT, _Z12, _P12]] = [1, g.ws12, -g.lt1, -1, -g.ws12]
    Td[1, [_ZT, _PTF, _TT, _Z12, _P12]] = [1, -g.ws12, -g.lt1, -1, g.ws12]
    Td[2, [_ZT, _PTR, _TT, _Z34, _P34]] = [1, g.ws34, g.lt2, -1, -g.ws34]
    Td[3, [_ZT, _PTR, _TT, _Z34, _P34]] = [1, -g.ws34, g.lt2, -1, g.ws34]
    Td[4, [_ZT, _TT, _ZC]] = [1, -g.lc, -1]  # cab mount deflection z_t - l_c theta_t - z_c
    Td[5, [_PC, _PTF]] = [1, -1]
    Td[6, [_TC, _TT]] = [1, -1]
    Td[7, [_PTF, _PTR]] = [1, -1]
    Td[8, _Z12] = 1
    Td[9, _P12] = 1
    Td[10, _Z34] = 1
    return scipy.linalg.block_diag(Td, Td)


@dataclass(frozen=True)
class DesignModel:
    """The design model of one truck: parameters as the model reads them, and its systems."""

    params: TruckParams
    options: DesignOptions
    geometry: Geometry
    projection: TrailerProjection
    k_pars: np.ndarray  # (12,) Eq. 2.3
    b_fixed: np.ndarray  # (12,) damping present with c_b = 0 (tyres, frame, cab, non-damper roll)
    b_damper: np.ndarray  # (12,) passive damper share, scaled by c_b
    b_pass: np.ndarray  # (4,) passive damper coefficient per damper, N*s/m (thesis b_pass)
    mass_matrix: np.ndarray  # (11, 11) Eq. 2.7 M
    maxima: Maxima = field(default_factory=Maxima)

    # -- Eq. 2.7-2.9 in absolute coordinates ----------------------------------------------
    def b_pars(self, cb: float) -> np.ndarray:
        """Damping vector b_pars (Eq. 2.3 order) for passive-damper scale c_b.

        Args:
            cb: c_b; 0: semi-active (the dampers are the input), 1: passive dampers in place.

        Returns:
            (12,) N*s/m and N*m*s/rad.
        """
        return self.b_fixed + cb * self.b_damper

    def absolute(self, cb: float = 0.0) -> tuple[StateSpace, np.ndarray, np.ndarray]:
        """Eq. 2.8 in x~ with inputs u, plus the road-height and road-rate input matrices.

        Outputs Eq. 2.9 in SI units; road feedthroughs via :meth:`road_feedthrough`.

        Args:
            cb: passive-damper scale c_b (b_pars).

        Returns:
            (sys, B_r, B_rdot): sys with 22 states, inputs u (4,) N and the 21 OUTPUT_NAMES;
            B_r (22, 4) per m of road height, B_rdot (22, 4) per m/s of road rate.
        """
        g = self.geometry
        Minv = np.linalg.inv(self.mass_matrix)
        K = skb_matrix(self.k_pars, g)
        Bm = skb_matrix(self.b_pars(cb), g)
        A = np.block([[np.zeros((N_DOF, N_DOF)), np.eye(N_DOF)], [Minv @ K, Minv @ Bm]])
        Bu = np.vstack([np.zeros((N_DOF, 4)), Minv @ gu_matrix(g)])
        Br = np.vstack([np.zeros((N_DOF, 4)), Minv @ gr_matrix(self.k_pars, g)])
        Brd = np.vstack([np.zeros((N_DOF, 4)), Minv @ gr_matrix(self.b_pars(cb), g)])
        T = transformation_matrix(g)
        C = np.zeros((N_OUTPUTS, 2 * N_DOF))
        D = np.zeros((N_OUTPUTS, 4))
        C[Y_DEFL] = T[:4]
        C[Y_DVEL] = T[N_DOF:N_DOF + 4]
        tire_rows = self._tire_rows()
        k, c = self.k_pars[:4], self.b_pars(cb)[:4]
        C[Y_TIRE, :N_DOF] = -k[:, None] * tire_rows
        C[Y_TIRE, N_DOF:] = -c[:, None] * tire_rows
        C[12, _ZC] = 1.0
        C[13, N_DOF + _ZC] = 1.0
        for row, dof in ((Y_CAB_ACC, _ZC), (17, _PTF), (18, _TT)):  # accelerations = rows of A
            C[row] = A[N_DOF + dof]
            D[row] = Bu[N_DOF + dof]
        C[15, _PC] = 1.0
        C[16, _TC] = 1.0
        # b-pillar point (cab frame offset dx forward, dy left, dz up from the cab CoG), where the
        # comfort metrics are evaluated: z'' = z_c'' + dy phi_c'' - dx theta_c'',
        # x'' = h theta_c'' with h the point's height above the cab's pitch links
        # (cab.mount_height; rotation part only, the model has no longitudinal DoF).
        cab = self.params.cab
        h_x = cab.cog_height + cab.bpillar_dz - cab.mount_height
        acc = {dof: (A[N_DOF + dof], Bu[N_DOF + dof]) for dof in (_ZC, _PC, _TC)}
        C[19] = acc[_ZC][0] + cab.bpillar_dy * acc[_PC][0] - cab.bpillar_dx * acc[_TC][0]
        D[19] = acc[_ZC][1] + cab.bpillar_dy * acc[_PC][1] - cab.bpillar_dx * acc[_TC][1]
        C[20], D[20] = h_x * acc[_TC][0], h_x * acc[_TC][1]
        sys = StateSpace(A, Bu, C, D, ABS_STATE_NAMES, INPUT_NAMES, OUTPUT_NAMES)
        return sys, Br, Brd

    def _tire_rows(self) -> np.ndarray:
        """(4, 11) vertical displacement of each tyre contact point of the axles."""
        g = self.geometry
        R = np.zeros((4, N_DOF))
        R[0, [_Z12, _P12]] = [1, g.w12]
        R[1, [_Z12, _P12]] = [1, -g.w12]
        R[2, [_Z34, _P34]] = [1, g.w34]
        R[3, [_Z34, _P34]] = [1, -g.w34]
        return R

    def road_feedthrough(self, cb: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Direct road-height and road-rate terms of the outputs (Eq. 2.9).

        Args:
            cb: passive-damper scale c_b (b_pars).

        Returns:
            (D_r, D_rdot), each (21, 4): per m of road height and per m/s of road rate.
        """
        _, Br, Brd = self.absolute(cb)
        Dr, Drd = np.zeros((N_OUTPUTS, 4)), np.zeros((N_OUTPUTS, 4))
        Dr[Y_TIRE] = np.diag(self.k_pars[:4])
        Drd[Y_TIRE] = np.diag(self.b_pars(cb)[:4])
        for row, dof in ((17, _PTF), (18, _TT)):
            Dr[row], Drd[row] = Br[N_DOF + dof], Brd[N_DOF + dof]
        return Dr, Drd

    # -- Eq. 2.10-2.12 ----------------------------------------------------------------------
    def transformation(self) -> np.ndarray:
        """T of Eq. 2.10 (22x22)."""
        return transformation_matrix(self.geometry)

    def relative(self, cb: float = 0.0) -> StateSpace:
        """Eq. 2.11: the system in the relative state x = T x~ of plant/state.py (SI units).

        Args:
            cb: passive-damper scale c_b (b_pars).
        """
        sys, _, _ = self.absolute(cb)
        T = self.transformation()
        Ti = np.linalg.inv(T)
        return StateSpace(T @ sys.A @ Ti, T @ sys.B, sys.C @ Ti, sys.D, STATE_NAMES,
                          INPUT_NAMES, OUTPUT_NAMES)

    def relative_road(self, cb: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Road-height and road-rate input matrices in the relative state.

        Args:
            cb: passive-damper scale c_b (b_pars).

        Returns:
            (B_r, B_rdot), each (22, 4): per m of road height and per m/s of road rate.
        """
        _, Br, Brd = self.absolute(cb)
        T = self.transformation()
        return T @ Br, T @ Brd

    def normalised(self, cb: float = 0.0) -> StateSpace:
        """Eq. 2.12: relative system with inputs u/u_max and outputs y/y_max (states in SI).

        Args:
            cb: passive-damper scale c_b (b_pars).
        """
        sys = self.relative(cb)
        su = self.maxima.u * np.ones(4)
        sy = self.maxima.outputs()
        return replace(sys, B=sys.B * su, C=sys.C / sy[:, None],
                       D=sys.D / sy[:, None] * su)


def build_design_model(params: TruckParams, options: DesignOptions | None = None,
                       maxima: Maxima | None = None) -> DesignModel:
    """Read a parameter file into the design model (units SI, positions per Table B.4).

    Args:
        params: the truck the model describes (``--design-params``).
        options: how the trailer is read (default DesignOptions()).
        maxima: normalisation maxima of Eq. 2.12 (default Table B.2).

    Raises:
        ValueError: options.trailer is not kingpin, free or none.
    """
    o = options or DesignOptions()
    p, s, t, ch = params, params.suspension, params.trailer, params.chassis
    L = p.geometry.wheelbase
    l2 = p.geometry.fifth_wheel_x - ch.cog_x  # fifth wheel behind the chassis CoG
    if o.trailer == "kingpin":
        proj = trailer_projection(ch.mass, ch.pitch_inertia, p.kingpin_load(), 0.0, l2, 0.0)
    elif o.trailer == "free":
        proj = trailer_projection(ch.mass, ch.pitch_inertia, t.sprung_mass, t.pitch_inertia,
                                  l2, t.kingpin_to_cog)
    elif o.trailer == "none":
        proj = trailer_projection(ch.mass, ch.pitch_inertia, 0.0, 0.0, l2, 0.0)
    else:
        raise ValueError(f"DesignOptions.trailer: expected kingpin/free/none, got {o.trailer!r}")
    dl = proj.delta_l
    geom = Geometry(lt1=ch.cog_x + dl, lt2=L - ch.cog_x - dl, lc=ch.cog_x - p.cab.cog_x + dl,
                    w12=p.front_axle.track_width / 2, w34=p.rear_axle.track_width / 2,
                    ws12=p.front_axle.damper_spacing / 2, ws34=p.rear_axle.damper_spacing / 2)
    tr = p.tires
    k_pars = np.array([tr.front_stiffness, tr.front_stiffness, tr.rear_stiffness,
                       tr.rear_stiffness, s.front_stiffness, s.front_roll_stiffness,
                       s.rear_stiffness, s.rear_roll_stiffness, ch.torsion_stiffness,
                       p.cab.heave_stiffness, p.cab.roll_stiffness, p.cab.pitch_stiffness])
    # Non-damper axle roll damping: roll_damping_ratio read as a damping ratio of the axle's
    # roll spring against the axle roll inertia (0 in both shipped files).
    z = s.roll_damping_ratio
    roll_f = 2 * z * np.sqrt(s.front_roll_stiffness * p.front_axle.roll_inertia)
    roll_r = 2 * z * np.sqrt(s.rear_roll_stiffness * p.rear_axle.roll_inertia)
    b_fixed = np.array([tr.front_damping, tr.front_damping, tr.rear_damping, tr.rear_damping,
                        0.0, roll_f, 0.0, roll_r, ch.torsion_damping, p.cab.heave_damping,
                        p.cab.roll_damping, p.cab.pitch_damping])
    bf, br = s.front_damping, s.rear_damping
    b_damper = np.zeros(12)
    b_damper[[4, 5, 6, 7]] = [2 * bf, 2 * bf * geom.ws12**2, 2 * br, 2 * br * geom.ws34**2]
    share = p.kingpin_load() / t.sprung_mass
    rear_roll = ch.rear_roll_inertia + o.trailer_roll_share * share * t.roll_inertia \
        if o.trailer != "none" else ch.rear_roll_inertia
    M = np.diag([p.front_axle.mass, p.front_axle.roll_inertia, p.rear_axle.mass,
                 p.rear_axle.roll_inertia, proj.mass, ch.front_roll_inertia, rear_roll,
                 proj.pitch_inertia, p.cab.mass, p.cab.roll_inertia, p.cab.pitch_inertia])
    return DesignModel(params=p, options=o, geometry=geom, projection=proj, k_pars=k_pars,
                       b_fixed=b_fixed, b_damper=b_damper, b_pass=np.array([bf, bf, br, br]),
                       mass_matrix=M, maxima=maxima or Maxima())


def gravity_forces(model: DesignModel) -> np.ndarray:
    """Generalised gravity forces on x~_DoF of the model.

    Returns:
        (11,) N on the heave DoFs; 0 on the rotations (pitch about the apparent CoG is 0).
    """
    g = model.params.gravity
    m = np.diag(model.mass_matrix)
    f = np.zeros(N_DOF)
    for dof in (_Z12, _Z34, _ZT, _ZC):
        f[dof] = -g * m[dof]
    return f


def static_deflection(model: DesignModel) -> np.ndarray:
    """Static displacement x~_DoF of the model under gravity from the unloaded springs.

    Returns:
        (11,) m (heave) and rad (roll, pitch).
    """
    K = skb_matrix(model.k_pars, model.geometry)
    return np.linalg.solve(K, -gravity_forces(model))


def natural_frequencies(model: DesignModel) -> np.ndarray:
    """Undamped natural frequencies of the design model.

    Returns:
        (11,) Hz, ascending.
    """
    K = skb_matrix(model.k_pars, model.geometry)
    w2 = scipy.linalg.eigvalsh(-K, model.mass_matrix)
    return np.sqrt(np.maximum(w2, 0.0)) / (2 * np.pi)


assert N_STATES == 2 * N_DOF and N_DAMPERS == 4
