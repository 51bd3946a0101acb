"""Geometry, mass matrix and force elements of the tractor-semitrailer plant (pure functions).

Generalised coordinates q (19, SI, from static equilibrium; conventions of plant/state.py:
z up, roll phi left side up, pitch theta nose down):

    0 z12   1 phi12    front axle heave, roll          (axle centre, wheel-radius height)
    2 z34   3 phi34    drive axle heave, roll
    4 zt    5 theta_t  tractor chassis heave, pitch    (chassis CoG)
    6 phi_tf 7 phi_tr  chassis front / rear roll       (two bodies joined by frame torsion)
    8 zc    9 phi_c  10 theta_c   cab heave, roll, pitch (cab CoG, own suspension)
    11 theta_s 12 phi_s           semitrailer pitch, roll (about the kingpin)
    13..18 z_k, phi_k             trailer axles 1..3 heave, roll

The fifth wheel is a pitch pivot that is rigid vertically, longitudinally and laterally: the
trailer's kingpin moves with the tractor's rear chassis, so the trailer has no heave coordinate
of its own and the kingpin force (and the trailer's effect on the tractor) emerges from the
shared coordinates; in roll the fifth wheel is a torsion spring (geometry.fifth_wheel_roll_
stiffness). Kinematics are linear (small angles, thesis simplification 2), but every body's
CoG moves in x, y and z, so the mass matrix holds the horizontal kinetic energy of rotations
(e.g. the trailer swinging about the kingpin) and d'Alembert forces of braking and cornering
act at each CoG height. Axles: vertical through their own heave/roll; longitudinally rigid
with the chassis (braking forces reach the chassis at ground level: no anti-dive geometry);
laterally pinned to the chassis at the roll centre.

Everything here is built once from the parameters; the plant (plant/truck.py) only multiplies.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.params import TruckParams

ND = 19
COORD_NAMES: tuple[str, ...] = (
    "z12", "phi12", "z34", "phi34", "zt", "theta_t", "phi_tf", "phi_tr", "zc", "phi_c",
    "theta_c", "theta_s", "phi_s", "z_a1", "phi_a1", "z_a2", "phi_a2", "z_a3", "phi_a3",
)
I_ = {n: i for i, n in enumerate(COORD_NAMES)}


def _e(name: str, scale: float = 1.0) -> np.ndarray:
    v = np.zeros(ND)
    v[I_[name]] = scale
    return v


@dataclass(frozen=True)
class Body:
    """A rigid body's small-displacement kinematics as rows over q.

    A body point at xb (m behind the front axle), y (m, left), h (m above ground) moves by
        dz = rz - (X - xb) * th_z + y * ph_z
        dx = rx + (h - hx) * th_x
        dy = ry - (h - hy) * ph_y
    (X, hx, hy: reference abscissa / heights of the vertical, longitudinal, lateral kinematics).
    """

    name: str
    mass: float
    roll_inertia: float
    pitch_inertia: float
    x_cg: float
    h_cg: float
    X: float
    rz: np.ndarray
    th_z: np.ndarray
    ph_z: np.ndarray
    hx: float
    rx: np.ndarray
    th_x: np.ndarray
    hy: float
    ry: np.ndarray
    ph_y: np.ndarray
    unit: int  # 0 = tractor, 1 = semitrailer (for the yaw-plane accelerations)

    def point(self, xb: float, y: float, h: float) -> np.ndarray:
        """Jacobian rows (dx, dy, dz) of a body point over q.

        Args:
            xb: m behind the front axle; y: m, left; h: m above ground.

        Returns:
            (3, ND): the point's displacement (m) per unit of each coordinate.
        """
        jz = self.rz - (self.X - xb) * self.th_z + y * self.ph_z
        jx = self.rx + (h - self.hx) * self.th_x
        jy = self.ry - (h - self.hy) * self.ph_y
        return np.stack([jx, jy, jz])

    def cog(self) -> np.ndarray:
        """(3, ND) Jacobian rows (dx, dy, dz) of the body's CoG (point at x_cg, 0, h_cg)."""
        return self.point(self.x_cg, 0.0, self.h_cg)


@dataclass(frozen=True)
class Element:
    """A force element between two bodies acting along d (ND,): Q = d * f.

    For springs/dampers e = d @ q is the extension (upper minus lower point, or relative angle)
    and the element force f = f0 - k * e - c * de/dt pushes the ends apart.
    """

    name: str
    d: np.ndarray
    k: float
    c: float
    group: str  # 'susp', 'rollbar', 'torsion', 'cab', 'fifth', 'trailer', 'trailer_rollbar'


@dataclass(frozen=True)
class TruckGeometry:
    """All state-independent quantities of the vertical/roll/pitch model."""

    bodies: tuple[Body, ...]
    mass: np.ndarray  # (ND, ND)
    gravity_force: np.ndarray  # (ND,) generalised gravity force, N or N*m
    elements: tuple[Element, ...]  # linear springs/dampers (static preloads in element_f0)
    element_f0: np.ndarray  # (n_el,) static preload of each element, N or N*m
    tire_d: np.ndarray  # (10, ND) contact-point vertical rows (tractor FL FR RL RR, trailer)
    tire_k: np.ndarray  # (10,) N/m
    tire_c: np.ndarray  # (10,) N*s/m
    tire_f0: np.ndarray  # (10,) static vertical tire forces, N
    tire_lat_d: np.ndarray  # (5, ND) lateral rows of each axle's ground contact (axle centre line)
    tire_long_d: np.ndarray  # (10, ND) longitudinal rows of each tyre contact
    damper_d: np.ndarray  # (4, ND) suspension deflection y_i at the tractor damper points
    rattle_lo: np.ndarray  # (4,) m, y at which the compression bump stop engages (negative)
    rattle_hi: np.ndarray  # (4,) m, y at which the rebound stop engages
    bump_gain: float  # N/m^2, bump-stop force = bump_gain * penetration^2
    inertial_long: np.ndarray  # (ND,) generalised force per m/s^2 of vehicle acceleration
    inertial_lat: np.ndarray  # (ND, 4) per [a_y1, dr1/dt, a_y2, dr2/dt]
    measure_q: np.ndarray  # (11, ND) rows of x_DoF (plant/state.py) over q
    bpillar: np.ndarray  # (3, ND) Jacobian of the cab b-pillar point
    bpillar_offset: np.ndarray  # (3,) b-pillar position relative to the cab CoG (cab frame), m
    bpillar_xb: float  # m behind the front axle
    x_tractor_cog: float  # m behind the front axle, whole tractor
    x_trailer_cog: float  # m behind the front axle, whole semitrailer (sprung + axles)
    m_tractor: float
    m_trailer: float
    m_total: float

    @property
    def stiffness(self) -> np.ndarray:
        """(ND, ND) generalised stiffness of the linear elements (negative definite part)."""
        return -sum((el.k * np.outer(el.d, el.d) for el in self.elements), np.zeros((ND, ND)))

    @property
    def damping(self) -> np.ndarray:
        """(ND, ND) generalised damping of the linear elements."""
        return -sum((el.c * np.outer(el.d, el.d) for el in self.elements), np.zeros((ND, ND)))


def _chassis_y_at(p: TruckParams, h: float, roll: str) -> np.ndarray:
    """Lateral displacement row of a chassis point at height ``h`` (m) under its half's roll."""
    return -(h - p.chassis.cog_height) * _e(roll)


def _tractor_bodies(p: TruckParams) -> tuple[Body, Body, list[Body], Body]:
    """Chassis front/rear halves (one body in heave/pitch carrying both roll inertias), the two
    axles (rolling about their roll centres) and the cab on its mounts."""
    ch, cab, fa, ra = p.chassis, p.cab, p.front_axle, p.rear_axle
    ht, xt, z0 = ch.cog_height, ch.cog_x, np.zeros(ND)
    chassis_f = Body("chassis_front", ch.mass, ch.front_roll_inertia, ch.pitch_inertia, xt, ht,
                     xt, _e("zt"), _e("theta_t"), _e("phi_tf"), ht, z0, _e("theta_t"),
                     ht, z0, _e("phi_tf"), 0)
    chassis_r = Body("chassis_rear", 0.0, ch.rear_roll_inertia, 0.0, xt, ht,
                     xt, _e("zt"), _e("theta_t"), _e("phi_tr"), ht, z0, _e("theta_t"),
                     ht, z0, _e("phi_tr"), 0)
    rc = {"front": ch.roll_center_height_front, "rear": ch.roll_center_height_rear}
    axles = []
    for tag, ax, x_ax, zn, pn, roll in (("front", fa, 0.0, "z12", "phi12", "phi_tf"),
                                         ("rear", ra, p.geometry.wheelbase, "z34", "phi34",
                                          "phi_tr")):
        axles.append(Body(f"{tag}_axle", ax.mass, ax.roll_inertia, 0.0, x_ax, ax.wheel_radius,
                          x_ax, _e(zn), z0, _e(pn), ht, z0, _e("theta_t"),
                          rc[tag], _chassis_y_at(p, rc[tag], roll), _e(pn), 0))
    hcm = cab.mount_height
    cab_b = Body("cab", cab.mass, cab.roll_inertia, cab.pitch_inertia, cab.cog_x, cab.cog_height,
                 cab.cog_x, _e("zc"), _e("theta_c"), _e("phi_c"),
                 hcm, (hcm - ht) * _e("theta_t"), _e("theta_c"),
                 hcm, _chassis_y_at(p, hcm, "phi_tf"), _e("phi_c"), 0)
    return chassis_f, chassis_r, axles, cab_b


def _trailer_bodies(p: TruckParams, chassis_f: Body) -> tuple[Body, list[Body], np.ndarray]:
    """The semitrailer on the fifth wheel and its three axles; also the axles' x (m)."""
    tr, ht = p.trailer, p.chassis.cog_height
    h5, x5 = p.geometry.fifth_wheel_height, p.geometry.fifth_wheel_x
    kp_z = chassis_f.point(x5, 0.0, h5)[2]
    kp_x = (h5 - ht) * _e("theta_t")
    kp_y = _chassis_y_at(p, h5, "phi_tr")
    trailer = Body("semitrailer", tr.sprung_mass, tr.roll_inertia, tr.pitch_inertia,
                   x5 + tr.kingpin_to_cog, tr.cog_height,
                   x5, kp_z, _e("theta_s"), _e("phi_s"), h5, kp_x, _e("theta_s"),
                   h5, kp_y, _e("phi_s"), 1)
    hrs = tr.roll_center_height
    x_taxles = x5 + tr.kingpin_to_axles + tr.axle_spacing * np.array([-1.0, 0.0, 1.0])
    t_axles = []
    for k, xk in enumerate(x_taxles):
        ry = trailer.point(xk, 0.0, hrs)[1]
        t_axles.append(Body(f"trailer_axle_{k + 1}", tr.axle_mass, tr.axle_roll_inertia, 0.0, xk,
                            p.front_axle.wheel_radius, xk, _e(f"z_a{k + 1}"), np.zeros(ND),
                            _e(f"phi_a{k + 1}"), h5, kp_x, _e("theta_s"),
                            hrs, ry, _e(f"phi_a{k + 1}"), 1))
    return trailer, t_axles, x_taxles


def _mass_and_gravity(bodies: list[Body], g: float) -> tuple[np.ndarray, np.ndarray]:
    """Mass matrix (translational energy of every CoG in x, y, z plus rotational energy) and
    the generalised gravity force, N."""
    M = np.zeros((ND, ND))
    G = np.zeros(ND)
    for b in bodies:
        J = b.cog()
        M += b.mass * J.T @ J
        M += b.roll_inertia * np.outer(b.ph_z, b.ph_z) + b.pitch_inertia * np.outer(b.th_z, b.th_z)
        G += -g * b.mass * J[2]
    return M, G


def _tractor_elements(p: TruckParams, chassis_f: Body, chassis_r: Body,
                      axles: list[Body]) -> list[Element]:
    """Axle springs (per side) and anti-roll bars, the frame's torsion, the cab mounts and the
    fifth wheel's roll stiffness."""
    ch, cab, sh = p.chassis, p.cab, p.suspension
    ht, L = ch.cog_height, p.geometry.wheelbase
    els: list[Element] = []
    for tag, ax, b, x_ax, roll, kk, kroll in (
            ("front", p.front_axle, axles[0], 0.0, "phi_tf", sh.front_stiffness,
             sh.front_roll_stiffness),
            ("rear", p.rear_axle, axles[1], L, "phi_tr", sh.rear_stiffness,
             sh.rear_roll_stiffness)):
        chassis = chassis_f if roll == "phi_tf" else chassis_r
        for side, y in (("l", ax.spring_spacing / 2), ("r", -ax.spring_spacing / 2)):
            d = chassis.point(x_ax, y, ht)[2] - b.point(x_ax, y, ax.wheel_radius)[2]
            els.append(Element(f"{tag}_spring_{side}", d, kk / 2, 0.0, "susp"))
        k_bar = kroll - kk / 2 * 2 * (ax.spring_spacing / 2) ** 2
        if k_bar < 0:
            raise ValueError(f"{p.source_file}: suspension.{tag}_roll_stiffness = {kroll:g} "
                             f"N*m/rad is below the springs' own roll stiffness {kroll - k_bar:g}")
        c_bar = 2.0 * sh.roll_damping_ratio * np.sqrt(kroll * ax.roll_inertia)
        els.append(Element(f"{tag}_rollbar", _e(roll) - b.ph_z, k_bar, c_bar, "rollbar"))
    els.append(Element("frame_torsion", _e("phi_tf") - _e("phi_tr"), ch.torsion_stiffness,
                       ch.torsion_damping, "torsion"))
    cab_under = chassis_f.point(cab.cog_x, 0.0, cab.mount_height)[2]
    els.append(Element("cab_heave", _e("zc") - cab_under, cab.heave_stiffness, cab.heave_damping,
                       "cab"))
    els.append(Element("cab_roll", _e("phi_c") - _e("phi_tf"), cab.roll_stiffness,
                       cab.roll_damping, "cab"))
    els.append(Element("cab_pitch", _e("theta_c") - _e("theta_t"), cab.pitch_stiffness,
                       cab.pitch_damping, "cab"))
    els.append(Element("fifth_wheel_roll", _e("phi_s") - _e("phi_tr"),
                       p.geometry.fifth_wheel_roll_stiffness, 0.0, "fifth"))
    return els


def _trailer_elements(p: TruckParams, trailer: Body, t_axles: list[Body],
                      x_taxles: np.ndarray) -> list[Element]:
    """The trailer axles' air springs (per side) and anti-roll bars."""
    tr, sh = p.trailer, p.suspension
    hrs = tr.roll_center_height
    els: list[Element] = []
    for k, (b, xk) in enumerate(zip(t_axles, x_taxles, strict=True)):
        for side, y in (("l", tr.spring_spacing / 2), ("r", -tr.spring_spacing / 2)):
            d = trailer.point(xk, y, hrs)[2] - b.point(xk, y, p.front_axle.wheel_radius)[2]
            els.append(Element(f"trailer{k + 1}_spring_{side}", d, tr.suspension_stiffness / 2,
                               tr.suspension_damping / 2, "trailer"))
        k_bar = tr.roll_stiffness - tr.suspension_stiffness / 2 * 2 * (tr.spring_spacing / 2) ** 2
        if k_bar < 0:
            raise ValueError(f"{p.source_file}: trailer.roll_stiffness below the springs' own")
        c_bar = 2.0 * sh.roll_damping_ratio * np.sqrt(tr.roll_stiffness * tr.axle_roll_inertia)
        els.append(Element(f"trailer{k + 1}_rollbar", _e("phi_s") - b.ph_z, k_bar, c_bar,
                           "trailer_rollbar"))
    return els


@dataclass(frozen=True)
class _Tyres:
    d: np.ndarray  # (10, ND) vertical rows at the wheel centre lines
    k: np.ndarray  # (10,) N/m
    c: np.ndarray  # (10,) N*s/m
    long_d: np.ndarray  # (10, ND) longitudinal rows
    lat_d: np.ndarray  # (5, ND) lateral rows, one per axle


def _tyres(p: TruckParams, axles: list[Body], t_axles: list[Body]) -> _Tyres:
    """The vertical (one-sided) tyres at the wheel centre lines, left then right per axle."""
    t, tr = p.tires, p.trailer
    groups = [(axles[0], p.front_axle.track_width, t.front_stiffness, t.front_damping),
              (axles[1], p.rear_axle.track_width, t.rear_stiffness, t.rear_damping)]
    groups += [(b, tr.track_width, t.trailer_stiffness, t.trailer_damping) for b in t_axles]
    rows, ks, cs, longs, lats = [], [], [], [], []
    for b, track, kt, ct in groups:
        for y in (track / 2, -track / 2):
            J = b.point(b.x_cg, y, 0.0)
            rows.append(J[2])
            longs.append(J[0])
            ks.append(kt)
            cs.append(ct)
        lats.append(b.point(b.x_cg, 0.0, 0.0)[1])
    return _Tyres(np.array(rows), np.array(ks), np.array(cs), np.array(longs), np.array(lats))


def _static_preloads(els: list[Element], tire_d: np.ndarray,
                     G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Element and tyre preloads (N) of the static equilibrium G + sum_e d_e f0_e + sum_t d_t
    f_t = 0, with the trailer axle group load-equalising (interconnected air springs: equal
    spring force on each axle per side)."""
    D = np.column_stack([el.d for el in els] + list(tire_d))
    names = [el.name for el in els]
    eq_rows = []
    for side in ("l", "r"):
        for a, b2 in ((1, 2), (2, 3)):
            row = np.zeros(D.shape[1])
            row[names.index(f"trailer{a}_spring_{side}")] = 1.0
            row[names.index(f"trailer{b2}_spring_{side}")] = -1.0
            eq_rows.append(row)
    A = np.vstack([D, np.array(eq_rows)])
    rhs = np.concatenate([-G, np.zeros(len(eq_rows))])
    f0, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    resid = A @ f0 - rhs
    if np.max(np.abs(resid)) > 1e-6 * np.max(np.abs(G)):
        raise ValueError("static equilibrium has no solution (check the geometry parameters)")
    return f0[: len(els)], f0[len(els):]


def _damper_rows(p: TruckParams, chassis_f: Body, chassis_r: Body,
                 axles: list[Body]) -> np.ndarray:
    """(4, ND) deflection rows of the tractor dampers FL, FR, RL, RR (chassis minus axle)."""
    rows = []
    for b, ax, x_ax, chassis in ((axles[0], p.front_axle, 0.0, chassis_f),
                                 (axles[1], p.rear_axle, p.geometry.wheelbase, chassis_r)):
        for y in (ax.damper_spacing / 2, -ax.damper_spacing / 2):
            rows.append(chassis.point(x_ax, y, p.chassis.cog_height)[2]
                        - b.point(x_ax, y, ax.wheel_radius)[2])
    return np.array(rows)


def _unit_masses(bodies: list[Body]) -> tuple[float, float, float, float]:
    """Tractor and trailer masses (kg) and CoG x (m behind the front axle), yaw plane."""
    tractor = [b for b in bodies if b.unit == 0]
    trailer = [b for b in bodies if b.unit == 1]
    m1 = sum(b.mass for b in tractor)
    m2 = sum(b.mass for b in trailer)
    x1 = sum(b.mass * b.x_cg for b in tractor) / m1
    x2 = sum(b.mass * b.x_cg for b in trailer) / m2
    return m1, m2, x1, x2


def _inertial_forces(bodies: list[Body], x1: float, x2: float) -> tuple[np.ndarray, np.ndarray]:
    """d'Alembert forces: -m a_x at each CoG (x rows); -m a_y(x_b) at each CoG (y rows) with
    a_y(x_b) = a_unit + dr_unit/dt * (x_unit - x_b) (x_b behind the front axle); the lateral
    columns are (a_1, dr_1/dt, a_2, dr_2/dt)."""
    inertial_long = np.zeros(ND)
    inertial_lat = np.zeros((ND, 4))
    for b in bodies:
        J = b.cog()
        inertial_long += -b.mass * J[0]
        xu = x1 if b.unit == 0 else x2
        col = 2 * b.unit
        inertial_lat[:, col] += -b.mass * J[1]
        inertial_lat[:, col + 1] += -b.mass * J[1] * (xu - b.x_cg)
    return inertial_long, inertial_lat


def _measure_rows(p: TruckParams, damper_d: np.ndarray) -> np.ndarray:
    """Rows of the measured displacements: the four damper deflections, cab heave, roll and
    pitch relative to the chassis, frame twist, front-axle heave and roll, rear-axle heave."""
    lc = p.chassis.cog_x - p.cab.cog_x
    return np.array([
        *damper_d,
        _e("zt") - lc * _e("theta_t") - _e("zc"),
        _e("phi_c") - _e("phi_tf"),
        _e("theta_c") - _e("theta_t"),
        _e("phi_tf") - _e("phi_tr"),
        _e("z12"), _e("phi12"), _e("z34"),
    ])


def build_geometry(p: TruckParams) -> TruckGeometry:
    """Assemble bodies, mass matrix, elements and static preloads from the parameters p.

    Raises:
        ValueError: a roll stiffness below its springs' own, or no static equilibrium.
    """
    cab, sh = p.cab, p.suspension
    chassis_f, chassis_r, axles, cab_b = _tractor_bodies(p)
    trailer, t_axles, x_taxles = _trailer_bodies(p, chassis_f)
    bodies = [chassis_f, chassis_r, *axles, cab_b, trailer, *t_axles]
    M, G = _mass_and_gravity(bodies, p.gravity)
    els = (_tractor_elements(p, chassis_f, chassis_r, axles)
           + _trailer_elements(p, trailer, t_axles, x_taxles))
    tyres = _tyres(p, axles, t_axles)
    element_f0, tire_f0 = _static_preloads(els, tyres.d, G)
    damper_d = _damper_rows(p, chassis_f, chassis_r, axles)
    rattle_lo = -np.array([sh.rattle_compression_front] * 2 + [sh.rattle_compression_rear] * 2)
    rattle_hi = np.full(4, sh.rattle_extension)
    m1, m2, x1, x2 = _unit_masses(bodies)
    inertial_long, inertial_lat = _inertial_forces(bodies, x1, x2)
    off = np.array([cab.bpillar_dx, cab.bpillar_dy, cab.bpillar_dz])
    bp_xb = cab.cog_x - cab.bpillar_dx
    bpillar = cab_b.point(bp_xb, cab.bpillar_dy, cab.cog_height + cab.bpillar_dz)
    return TruckGeometry(
        bodies=tuple(bodies), mass=M, gravity_force=G, elements=tuple(els),
        element_f0=element_f0, tire_d=tyres.d, tire_k=tyres.k, tire_c=tyres.c,
        tire_f0=tire_f0, tire_lat_d=tyres.lat_d, tire_long_d=tyres.long_d,
        damper_d=damper_d, rattle_lo=rattle_lo, rattle_hi=rattle_hi,
        bump_gain=sh.bumpstop_stiffness / (2.0 * sh.bumpstop_engagement),
        inertial_long=inertial_long, inertial_lat=inertial_lat,
        measure_q=_measure_rows(p, damper_d), bpillar=bpillar, bpillar_offset=off,
        bpillar_xb=bp_xb, x_tractor_cog=x1, x_trailer_cog=x2, m_tractor=m1, m_trailer=m2,
        m_total=m1 + m2)
