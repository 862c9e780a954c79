"""Opening geometry and the base path that pulls the door open (paper III.B).

During the pull J2 and J3 are held, J1, J4 and J5 are passive, so in the
horizontal plane the arm is a rod of fixed length d15 from J1 (the base's
centre of rotation, O's origin) to J5, and J5 is rigidly tied to the door
leaf: J5(phi) = r u(phi) + l_g n(phi), on a circle of radius dw about the
hinge (eq. 27). The base path must keep |J1 - J5(phi)| = d15 (eq. 28) for
every door angle phi. The paper prescribes an ellipse (eq. 26, 29-31); that
closed form is inconsistent (see docs/planning.md), so every planner here
builds J1(phi) on the circle of radius d15 about J5(phi), which satisfies
eq. 28 exactly:

* ``"ellipse"``: the point of that circle closest to the paper's ellipse
  (eq. 26, 29, 30, with h_e solved so that the ellipse passes through the
  start, which is what eq. 31 was meant to do).
* ``"arc"`` (default): the rod along the leaf's normal, J1 on a circle about
  the hinge, so the base pulls square to the door and q5 ~ 0. If the arm
  starts more than SQUARE_UP_MIN off that normal, the path begins with a
  swing of J1 about J5 at the start angle (the door standing still).
* ``"shortest"``: the cheaper (travel + turn_weight * turning) of
  two feasible candidates, both keeping q1, q5 within limits and the base
  clear of the leaf: the best straight path through the start (one turn in
  place, then no steering at all), and the pulled cable (J1 is the circle
  point nearest the previous J1, so the base moves along the rod and q1 stays
  ~0; the nearest feasible point when that one is not).

Frames: everything is in the door frame G (origin on the hinge axis at the
floor, axes parallel to O at the start of the estimation). SI units.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq, minimize_scalar

from mrr_hil.robot.robot_description import RobotDescription
from mrr_hil.robot.angles import wrap_angle

PLANNERS = ("arc", "shortest", "ellipse")
# The base can drive the door only while the rod (J1 to J5) has a component along J5's
# motion: |cos| of the angle between them is the transmission quality, 0 at a toggle
# position, where the door stops following the base and may swing to the other branch.
MIN_TRANSMISSION = 0.35
ARC_BLEND = np.radians(20.0)      # the arc planner squares the arm to the leaf over this much opening
# ... unless the rod starts further than this off the leaf's normal: then the base first
# swings the arm square about J5 with the door standing still. A rod in tension that is
# off the normal by delta pushes the knob radially with sin(delta) of the pull, and the
# pull peaks when the door breaks away from its hinge friction, at the very start.
SQUARE_UP_MIN = np.radians(3.0)
# Over the pull the arc planner turns the rod off the leaf's normal by this much, one way, in
# proportion to the opening, away from the hinge (positive in the leaf's frame for a left door):
# J5 and J1 then turn steadily through the pull, in the kinetic friction their compensation
# knows the sign of, where square to the leaf all the way they stood still and stuck and slipped
# at +-3 mrad/s. The tilt costs sin(ARC_ROD_DRIFT) of the pull radially at the end. 12 random
# doors, friction identified, whole-grasp radial peak median / pull peak median: 0 rad 1.85 /
# 1.81 N; 0.10: 1.61 / 1.51; 0.15: 1.49 / 1.37; 0.20: 1.52 / 1.40; 0.25: 1.56 / 1.44 (the
# pull's peak at its end, the tilt's); -0.15: 1.63 / 1.48; -0.25: 1.79 / 1.56.
ARC_ROD_DRIFT = 0.15
_SQUARE_UP_STEP = np.radians(0.5)

#: How far the leaf extends beyond the grasp point (m): the knob sits a few
#: centimetres from the free edge; this also serves as a collision margin.
LEAF_MARGIN = 0.10
#: Joint-limit margin the planners keep and check_plan demands (rad).
JOINT_MARGIN = 0.05
#: How far the start base position may be off the circle |J1 - J5| = d15 (m).
START_TOLERANCE = 0.02
#: Circle samples used to search J1(phi) (0.5 deg apart).
_N_CIRCLE = 720


class PlanError(ValueError):
    """A plan that must not be executed; says what fails, where and by how much."""

    def __init__(self, message: str, what: str = "", phi: float | None = None,
                 excess: float | None = None) -> None:
        super().__init__(message)
        self.what = what
        self.phi = phi
        self.excess = excess


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _angle(v: np.ndarray) -> np.ndarray:
    return np.arctan2(v[..., 1], v[..., 0])


def _rot(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


# ----------------------------------------------------------------------------
# geometry
# ----------------------------------------------------------------------------

@dataclass(frozen=True)
class OpeningGeometry:
    """Everything the pull depends on (m, rad).

    radius: r, hinge axis to grasp point. knob_height: h above the floor.
    side: "left" (hinge on the robot's left) or "right".
    gripper_length: l_g, J5 axis to grasp point. upper_arm: l2 (J2 to J3).
    forearm: l3 (J3 to J4/J5). shoulder_height: J2's axis above the floor.
    door_yaw: rotation of the closed leaf about the hinge relative to the
        nominal (leaf along G's y axis); 0 when the robot squarely faces it.
    base_radius: radius of the disc that covers the base's footprint.
    """

    radius: float
    knob_height: float
    side: str
    gripper_length: float
    upper_arm: float
    forearm: float
    shoulder_height: float
    door_yaw: float = 0.0
    base_radius: float = 0.45
    #: (q2, q3) that J2, J3 hold when they are not eq. 24's (q2d, -q2d): the grasp put them there.
    held_arm: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', got {self.side!r}")
        if not self.radius > 0 or not np.isfinite(self.radius):
            raise ValueError(f"door radius must be positive and finite, got {self.radius} m")
        if min(self.upper_arm, self.forearm) <= 0 or self.gripper_length < 0:
            raise ValueError("arm lengths must be positive (m)")
        rise = self.knob_height - self.shoulder_height
        if not abs(rise) <= self.upper_arm:
            raise PlanError(
                f"knob at {self.knob_height:.3f} m is out of reach: it is {rise:+.3f} m from the "
                f"shoulder, the upper arm is {self.upper_arm:.3f} m", what="reach", excess=abs(rise) - self.upper_arm)

    @classmethod
    def from_robot(cls, robot: RobotDescription, radius: float, knob_height: float,
                   side: str, door_yaw: float = 0.0,
                   held_arm: tuple[float, float] | None = None) -> "OpeningGeometry":
        """Geometry of a door of radius r (m) and knob height h (m) for ``robot``."""
        return cls(radius=float(radius), knob_height=float(knob_height), side=side,
                   gripper_length=robot.gripper.length,
                   upper_arm=robot.joints[2].offset[0], forearm=robot.joints[3].offset[0],
                   shoulder_height=robot.shoulder_height, door_yaw=float(door_yaw),
                   base_radius=0.5 * float(np.hypot(robot.base.length, robot.base.width)),
                   held_arm=None if held_arm is None else (float(held_arm[0]), float(held_arm[1])))

    @classmethod
    def from_estimate(cls, robot: RobotDescription, estimate, side: str | None = None,
                      align: bool = True, held_arm: tuple[float, float] | None = None) -> "OpeningGeometry":
        """Geometry from a mrr_hil.door.estimation.DoorEstimate.

        side: the known opening side (paper assumption i); the estimate's
        inferred side when None. align: take door_yaw from the bearing of the
        first (closed-door) sample instead of assuming the robot faces the door squarely.
        held_arm: (q2, q3) J2 and J3 hold, when not eq. 24's.
        """
        side = side or estimate.side
        nominal = -np.pi / 2 if side == "left" else np.pi / 2
        door_yaw = float(wrap_angle(estimate.closed_bearing - nominal)) if align else 0.0
        return cls.from_robot(robot, estimate.radius, estimate.knob_height, side, door_yaw, held_arm)

    @property
    def sign(self) -> float:
        """+1 for a left door, -1 for a right one (the y mirror)."""
        return 1.0 if self.side == "left" else -1.0

    @property
    def dw(self) -> float:
        """Distance hinge axis to J5, eq. 27 (m)."""
        return float(np.hypot(self.radius, self.gripper_length))

    @property
    def q2d(self) -> float:
        """J2 angle that lifts the upper arm to the knob height (rad); replaces eq. 24."""
        return float(np.arcsin((self.knob_height - self.shoulder_height) / self.upper_arm))

    @property
    def arm(self) -> tuple[float, float]:
        """(q2, q3) J2 and J3 hold through the pull: the grasp's, else eq. 24's (q2d, -q2d)."""
        return self.held_arm if self.held_arm is not None else (self.q2d, -self.q2d)

    @property
    def d15(self) -> float:
        """Horizontal distance J1 to J5 in the opening configuration, eq. 25 (m), for the held arm."""
        q2, q3 = self.arm
        return float(self.upper_arm * np.cos(q2) + self.forearm * np.cos(q2 + q3))


def door_directions(geometry: OpeningGeometry, phi: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors u(phi) (hinge to knob) and n(phi) (leaf normal toward the robot) in G."""
    phi = np.asarray(phi, dtype=float)
    s = geometry.sign
    u = np.stack([-np.sin(phi), -s * np.cos(phi)], axis=-1)
    n = np.stack([-np.cos(phi), s * np.sin(phi)], axis=-1)
    if geometry.door_yaw:
        R = _rot(geometry.door_yaw)
        u, n = u @ R.T, n @ R.T
    return u, n


def knob_position(geometry: OpeningGeometry, phi: np.ndarray | float) -> np.ndarray:
    """Grasp point in G at door angle phi (rad), (..., 2) in m."""
    u, _ = door_directions(geometry, phi)
    return geometry.radius * u


def j5_position(geometry: OpeningGeometry, phi: np.ndarray | float) -> np.ndarray:
    """J5's axis in G at door angle phi (rad): r u + l_g n, (..., 2) in m."""
    u, n = door_directions(geometry, phi)
    return geometry.radius * u + geometry.gripper_length * n


def path_constraint_errors(geometry: OpeningGeometry, phi: np.ndarray, base_xy: np.ndarray,
                           start_base_xy: np.ndarray) -> dict[str, float]:
    """How far a base path is from what the pull requires (m), worst case over phi.

    "j5_circle": | |J5(phi)| - dw | (eq. 27); "rod_length": | |J1 - J5(phi)| - d15 |
    (eq. 28, in the horizontal plane); "start": |J1(phi_0) - start|.
    """
    phi = np.asarray(phi, dtype=float)
    xy = np.asarray(base_xy, dtype=float)
    if xy.shape != (len(phi), 2):
        raise ValueError(f"base_xy must be ({len(phi)}, 2) like phi, got {xy.shape}")
    j5 = j5_position(geometry, phi)
    return {
        "j5_circle": float(np.max(np.abs(np.linalg.norm(j5, axis=1) - geometry.dw))),
        "rod_length": float(np.max(np.abs(np.linalg.norm(xy - j5, axis=1) - geometry.d15))),
        "start": float(np.linalg.norm(xy[0] - np.asarray(start_base_xy, dtype=float))),
    }


# ----------------------------------------------------------------------------
# the paper's ellipse, in the paper's frame P: X = distance in front of the
# closed leaf, Y = distance from the hinge along the closed leaf toward the
# knob, so the start lies in the first quadrant for either side.
# ----------------------------------------------------------------------------

def _to_paper(geometry: OpeningGeometry, xy: np.ndarray) -> np.ndarray:
    d = np.asarray(xy, dtype=float) @ _rot(-geometry.door_yaw).T
    return np.stack([-d[..., 0], -geometry.sign * d[..., 1]], axis=-1)


def _from_paper(geometry: OpeningGeometry, XY: np.ndarray) -> np.ndarray:
    d = np.stack([-XY[..., 0], -geometry.sign * XY[..., 1]], axis=-1)
    return d @ _rot(geometry.door_yaw).T


@dataclass(frozen=True)
class PaperEllipse:
    """Eq. 26 in the paper frame P (m): ((X-h_e)/a)^2 + ((Y-v_e)/b)^2 = 1.

    a = dw + h_e (eq. 29), b = dw - h_e (eq. 30), v_e = h_e. closed_form: h_e
    from eq. 31 (True) or solved so that the ellipse passes through the start.
    start_residual: left side of eq. 26 minus 1 at the start position.
    theta: eq. 31's angle arctan(x1/y1) (rad).
    """

    a: float
    b: float
    h_e: float
    theta: float
    closed_form: bool
    start_residual: float

    def implicit(self, XY: np.ndarray) -> np.ndarray:
        """Eq. 26's left side minus 1 at paper-frame points (dimensionless)."""
        return ((XY[..., 0] - self.h_e) / self.a) ** 2 + ((XY[..., 1] - self.h_e) / self.b) ** 2 - 1.0

    def sampson_distance(self, XY: np.ndarray) -> np.ndarray:
        """First-order geometric distance |F| / |grad F| to the ellipse (m)."""
        gx = 2.0 * (XY[..., 0] - self.h_e) / self.a**2
        gy = 2.0 * (XY[..., 1] - self.h_e) / self.b**2
        return np.abs(self.implicit(XY)) / np.maximum(np.hypot(gx, gy), 1e-12)

    def points(self, n: int = 2000) -> np.ndarray:
        """n points on the ellipse in P (m)."""
        t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        return np.column_stack([self.h_e + self.a * np.cos(t), self.h_e + self.b * np.sin(t)])


def _ellipse_residual(X1: float, Y1: float, dw: float, h: float) -> float:
    return ((X1 - h) / (dw + h)) ** 2 + ((Y1 - h) / (dw - h)) ** 2 - 1.0


def _h_through_start(X1: float, Y1: float, dw: float) -> float:
    """h_e in (-dw, dw) that puts the start on eq. 26's ellipse; smallest |h_e|."""
    grid = np.linspace(-dw, dw, 4001)[1:-1]
    f = np.array([_ellipse_residual(X1, Y1, dw, h) for h in grid])
    roots = [brentq(lambda h: _ellipse_residual(X1, Y1, dw, h), grid[i], grid[i + 1])
             for i in np.flatnonzero(np.sign(f[:-1]) != np.sign(f[1:]))]
    if not roots:
        raise PlanError("no ellipse of the paper's family (eq. 26, 29, 30) passes through the start",
                        what="ellipse")
    return float(min(roots, key=abs))


def paper_ellipse(geometry: OpeningGeometry, start_base_xy: np.ndarray,
                  closed_form: bool = False) -> PaperEllipse:
    """The paper's elliptical base path for a start base position in G (m).

    closed_form=True evaluates eq. 29-31 literally (h_e = v_e from eq. 31,
    theta = arctan(x1/y1)); False keeps eq. 26, 29, 30 but solves eq. 26 for
    h_e at the start, which eq. 31 fails to do.
    """
    X1, Y1 = _to_paper(geometry, np.asarray(start_base_xy, dtype=float))
    dw = geometry.dw
    theta = float(np.arctan2(X1, Y1))
    if closed_form:
        c, s = np.cos(theta), np.sin(theta)
        if abs(c - s) < 1e-9:
            raise PlanError("eq. 31 is singular at theta = 45 deg", what="ellipse")
        h = float((X1 + Y1 - dw * c - dw * s) / (c - s))
    else:
        h = _h_through_start(float(X1), float(Y1), dw)
    return PaperEllipse(a=dw + h, b=dw - h, h_e=h, theta=theta, closed_form=closed_form,
                        start_residual=float(_ellipse_residual(X1, Y1, dw, h)))


def ellipse_constraint_violation(geometry: OpeningGeometry, ellipse: PaperEllipse,
                                 phi: np.ndarray) -> np.ndarray:
    """For each door angle: how far eq. 28 is from holding anywhere on the ellipse (m).

    min over ellipse points p of | |p - J5(phi)| - d15 |; zero where the
    ellipse meets the circle of radius d15 about J5(phi).
    """
    E = ellipse.points(4000)
    J5 = _to_paper(geometry, j5_position(geometry, phi))
    dist = np.linalg.norm(E[None, :, :] - J5[:, None, :], axis=-1)
    gaps = np.abs(dist - geometry.d15)
    crossing = (dist.min(axis=1) <= geometry.d15) & (dist.max(axis=1) >= geometry.d15)
    return np.where(crossing, 0.0, gaps.min(axis=1))


# ----------------------------------------------------------------------------
# planners: each returns J1 (N, 2) in G with |J1 - J5(phi)| = d15
# ----------------------------------------------------------------------------

def _on_circle(j5: np.ndarray, toward: np.ndarray, d15: float) -> np.ndarray:
    """The point of the circle (j5, d15) in the direction of ``toward``."""
    return j5 + d15 * _unit(toward - j5)


def _circle_points(j5: np.ndarray, d15: float) -> tuple[np.ndarray, np.ndarray]:
    beta = np.linspace(-np.pi, np.pi, _N_CIRCLE, endpoint=False)
    return beta, j5 + d15 * np.column_stack([np.cos(beta), np.sin(beta)])


def _gripper_angle(geometry: OpeningGeometry, phi: np.ndarray | float) -> np.ndarray:
    """Heading of the gripper (J5 to grasp point = -n) in G (rad)."""
    _, n = door_directions(geometry, phi)
    return _angle(-n)


def _leaf_clearance(geometry: OpeningGeometry, phi: np.ndarray | float, xy: np.ndarray) -> np.ndarray:
    """Distance from base discs centred at xy (..., 2) to the leaf at phi, minus the disc radius (m).

    phi broadcasts against xy's leading dimensions (one angle, or one per point).
    """
    u, _ = door_directions(geometry, phi)
    length = geometry.radius + LEAF_MARGIN
    t = np.clip(np.sum(xy * u, axis=-1), 0.0, length)
    nearest = t[..., None] * u
    return np.linalg.norm(xy - nearest, axis=-1) - geometry.base_radius


def sweep_clearance(geometry: OpeningGeometry, phi: np.ndarray, base_xy: np.ndarray) -> np.ndarray:
    """Base disc to the sector the leaf has still to sweep, minus the disc radius (m), per node.

    At node k the sector spans door angles phi[k]..phi[-1] and radius
    r + LEAF_MARGIN; a negative value means the base would be hit if it stopped
    there while the door kept opening. Informative: the door is held by the arm.
    """
    angles = np.linspace(phi[0], phi[-1], max(2, int(np.degrees(phi[-1] - phi[0])) + 1))
    out = np.empty(len(phi))
    for k, (p, xy) in enumerate(zip(phi, base_xy)):
        ahead = np.r_[p, angles[angles > p]]
        out[k] = float(np.min(_leaf_clearance(geometry, ahead, np.broadcast_to(xy, (len(ahead), 2)))))
    return out


def _feasible(geometry: OpeningGeometry, phi: float, j5: np.ndarray, cand: np.ndarray,
              q5_limit: float) -> np.ndarray:
    rod = _angle(j5 - cand)
    q5 = wrap_angle(_gripper_angle(geometry, phi) - rod)
    return (np.abs(q5) <= q5_limit) & (_leaf_clearance(geometry, phi, cand) >= 0.0)


def _cable_path(geometry: OpeningGeometry, phi: np.ndarray, j1_start: np.ndarray,
                   q5_limit: float) -> np.ndarray:
    """Pulled cable: J1(phi_k) is the circle point nearest J1(phi_{k-1}), among feasible ones."""
    d15 = geometry.d15
    J5 = j5_position(geometry, phi)
    J1 = np.empty_like(J5)
    J1[0] = j1_start
    for k in range(1, len(phi)):
        cable = _on_circle(J5[k], J1[k - 1], d15)
        if _feasible(geometry, phi[k], J5[k], cable[None], q5_limit)[0]:
            J1[k] = cable
            continue
        _, cand = _circle_points(J5[k], d15)
        ok = _feasible(geometry, phi[k], J5[k], cand, q5_limit)
        # Nothing feasible: keep the cable point and let check_plan say why.
        pool = cand[ok] if ok.any() else cable[None]
        J1[k] = pool[np.argmin(np.linalg.norm(pool - J1[k - 1], axis=1))]
    return J1


def _ellipse_path(geometry: OpeningGeometry, phi: np.ndarray, j1_start: np.ndarray,
                  ellipse: PaperEllipse) -> np.ndarray:
    """J1(phi_k): the circle point closest to the ellipse near the previous J1.

    Only circle points within a few J5 steps of the previous J1 are searched
    (continuous minimisation over the circle angle): the globally closest
    point may sit on the far side of the circle and the base cannot jump there.
    """
    d15 = geometry.d15
    J5 = j5_position(geometry, phi)
    J1 = np.empty_like(J5)
    J1[0] = j1_start

    def dist(beta: float, k: int) -> float:
        p = J5[k] + d15 * np.array([np.cos(beta), np.sin(beta)])
        return float(ellipse.sampson_distance(_to_paper(geometry, p)))

    for k in range(1, len(phi)):
        beta0 = float(_angle(J1[k - 1] - J5[k]))
        window = (3.0 * np.linalg.norm(J5[k] - J5[k - 1]) + 1e-3) / d15
        sol = minimize_scalar(dist, bounds=(beta0 - window, beta0 + window), args=(k,),
                              method="bounded", options={"xatol": 1e-10})
        J1[k] = J5[k] + d15 * np.array([np.cos(sol.x), np.sin(sol.x)])
    return J1


def _line_candidates(geometry: OpeningGeometry, phi: np.ndarray, j1_start: np.ndarray,
                     headings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Straight base paths through the start: J1 = start + s d(psi) on |J1 - J5(phi)| = d15.

    For each line heading psi (rad, (M,)) solves the quadratic in s at every
    door angle, following the root that is continuous from s = 0. Returns
    s (M, N) in m and valid (M,): False where the line misses the circle at
    some door angle (those rows of s are meaningless).
    """
    d = np.column_stack([np.cos(headings), np.sin(headings)])          # (M, 2)
    rel = j1_start[None, :] - j5_position(geometry, phi)               # (N, 2)
    B = d @ rel.T                                                      # (M, N)
    C = np.sum(rel**2, axis=1)[None, :] - geometry.d15**2
    disc = B**2 - C
    valid = np.all(disc >= 0.0, axis=1)
    root = np.sqrt(np.maximum(disc, 0.0))
    s = np.empty_like(B)
    s_prev = np.zeros(len(headings))
    for k in range(len(phi)):
        lo, hi = -B[:, k] - root[:, k], -B[:, k] + root[:, k]
        s[:, k] = np.where(np.abs(lo - s_prev) <= np.abs(hi - s_prev), lo, hi)
        s_prev = s[:, k]
    return s, valid


def _plan_cost(J1: np.ndarray, yaw: np.ndarray, initial_turn: float, turn_weight: float) -> float:
    length = float(np.sum(np.linalg.norm(np.diff(J1, axis=0), axis=1)))
    return length + turn_weight * (abs(initial_turn) + float(np.sum(np.abs(np.diff(yaw)))))


def _violations(geometry: OpeningGeometry, phi: np.ndarray, J1: np.ndarray, yaw: np.ndarray,
                q1_start: float, q1_limit: float, q5_limit: float) -> bool:
    """Whether a candidate path breaks a joint limit (less margin) or hits the leaf."""
    q = joint_angles(geometry, phi, J1, yaw)
    q1 = q[:, 0] + 2 * np.pi * np.round((q1_start - q[0, 0]) / (2 * np.pi))
    clearance = float(np.min(_leaf_clearance(geometry, phi, J1)))
    return bool(np.any(np.abs(q1) > q1_limit) or np.any(np.abs(q[:, 4]) > q5_limit) or clearance < 0)


def _best_line(geometry: OpeningGeometry, phi: np.ndarray, j1_start: np.ndarray, start_yaw: float,
               q1_limit: float, q5_limit: float, turn_weight: float) -> np.ndarray | None:
    """The cheapest feasible straight path through the start, or None."""
    psi = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    s, valid = _line_candidates(geometry, phi, j1_start, psi)
    length = np.sum(np.abs(np.diff(s, axis=1)), axis=1)
    # Either driving direction along the line: turn the short way to the nearer one.
    turn = np.abs(wrap_angle(psi - start_yaw))
    turn = np.minimum(turn, np.pi - turn)
    cost = np.where(valid, length + turn_weight * turn, np.inf)
    for i in np.argsort(cost):
        if not np.isfinite(cost[i]):
            return None
        J1 = j1_start + s[i][:, None] * np.array([np.cos(psi[i]), np.sin(psi[i])])
        J1 = _on_circle(j5_position(geometry, phi), J1, geometry.d15)  # round-off only
        yaw, _ = base_headings(J1, _angle(j5_position(geometry, phi) - J1))
        yaw = yaw - yaw[0] + start_yaw + wrap_angle(yaw[0] - start_yaw)
        q1_start = float(wrap_angle(_angle(j5_position(geometry, phi[0]) - j1_start) - start_yaw))
        if not _violations(geometry, phi, J1, yaw, q1_start, q1_limit, q5_limit):
            return J1
    return None


def _shortest(geometry: OpeningGeometry, phi: np.ndarray, j1_0: np.ndarray, start_yaw: float,
              joint_limits: tuple[float, float], turn_weight: float) -> np.ndarray:
    """The cheaper feasible of the best straight path and the pulled cable."""
    q1_lim, q5_lim = joint_limits[0] - JOINT_MARGIN, joint_limits[1] - JOINT_MARGIN
    J5 = j5_position(geometry, phi)
    options = [J1 for J1 in (_best_line(geometry, phi, j1_0, start_yaw, q1_lim, q5_lim, turn_weight),
                             _cable_path(geometry, phi, j1_0, q5_lim)) if J1 is not None]

    def cost(J1: np.ndarray) -> float:
        yaw, _ = base_headings(J1, _angle(J5 - J1))
        turn0 = float(wrap_angle(yaw[0] - start_yaw))
        q1_start = float(wrap_angle(_angle(J5[0] - j1_0) - start_yaw))
        yaw = yaw - yaw[0] + start_yaw + turn0
        bad = _violations(geometry, phi, J1, yaw, q1_start, q1_lim, q5_lim)
        return (1e6 if bad else 0.0) + _plan_cost(J1, yaw, turn0, turn_weight)

    return min(options, key=cost)


# ----------------------------------------------------------------------------
# headings and joint angles along the path
# ----------------------------------------------------------------------------

def _segment_tangents(xy: np.ndarray) -> np.ndarray:
    """Heading of each node's outgoing segment (rad); carried over on zero-length steps."""
    d = np.diff(xy, axis=0)
    ang = _angle(d)
    moving = np.linalg.norm(d, axis=1) > 1e-9
    if not moving.any():
        return np.zeros(len(xy))
    first = int(np.flatnonzero(moving)[0])
    for i in range(len(ang)):
        if not moving[i]:
            ang[i] = ang[i - 1] if i > first else ang[first]
    return np.r_[ang, ang[-1]]


def base_headings(xy: np.ndarray, rod_angle: np.ndarray,
                  prefer: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Heading along a path for a non-holonomic base (rad, unwrapped) and the driving direction.

    The heading is the path tangent or its reverse: at the start, whichever is
    closer to ``prefer`` (default: the rod, so q1 starts small and the base
    backs away from the door if that is the way the path goes); afterwards
    whichever changes the heading least (a cusp then becomes a change of
    driving direction). direction[k] is +1 (forward) or -1 (reverse) on the
    segment leaving node k.
    """
    tangent = _segment_tangents(xy)
    yaw = np.empty_like(tangent)
    fwd = tangent[0]
    ref = rod_angle[0] if prefer is None else prefer
    yaw[0] = fwd if abs(wrap_angle(fwd - ref)) <= np.pi / 2 else fwd + np.pi
    for k in range(1, len(tangent)):
        delta = wrap_angle(tangent[k] - yaw[k - 1])
        if abs(delta) > np.pi / 2:
            delta = wrap_angle(delta + np.pi)
        yaw[k] = yaw[k - 1] + delta
    direction = np.where(np.abs(wrap_angle(yaw - tangent)) < np.pi / 2, 1.0, -1.0)
    return yaw, direction


def joint_angles(geometry: OpeningGeometry, phi: np.ndarray, base_xy: np.ndarray,
                 base_yaw: np.ndarray) -> np.ndarray:
    """Offline IK of paper section IV along a path: (N, 5) joint angles (rad).

    q2, q3 are held (geometry.arm: eq. 24's q2d, -q2d unless the grasp held others), q4 keeps the
    gripper level; q1 is the rod's (J1 to J5) heading relative to the base, q5 the gripper's relative
    to the rod. q1 and q5 are unwrapped along the path: a passive joint cannot jump by 2 pi.
    """
    J5 = j5_position(geometry, phi)
    rod = _angle(J5 - base_xy)
    q1 = np.unwrap(wrap_angle(rod - base_yaw))
    q5 = np.unwrap(wrap_angle(_gripper_angle(geometry, phi) - rod))
    q = np.zeros((len(phi), 5))
    q[:, 0] = q1
    q2, q3 = geometry.arm
    q[:, 1] = q2
    q[:, 2] = q3
    q[:, 3] = -(q2 + q3)
    q[:, 4] = q5
    return q


# ----------------------------------------------------------------------------
# the plan
# ----------------------------------------------------------------------------

@dataclass(frozen=True)
class OpeningPlan:
    """A base path that pulls the door from start_angle to target_angle.

    phi (N,) door angles (rad); base_xy (N, 2) J1 = O's origin in G (m);
    base_yaw (N,) base heading in G (rad, unwrapped); direction (N,) +1/-1
    driving direction on the segment leaving each node; q (N, 5) joint angles
    (rad); j5_xy (N, 2) J5 in G (m); clearance (N,) base disc to the leaf (m);
    sweep_clearance (N,) base disc to the sector the leaf has still to sweep (m,
    informative, see sweep_clearance).
    start_xy / start_yaw: the base pose before the initial turn in place.
    initial_turn: heading change done in place before the pull (rad).
    square_up: how far the arc planner swings the rod about J5 before the door
    moves (rad); n_square: the nodes before the pull proper (they share phi[0]).
    path_length (m), total_turning (rad, initial turn included).
    """

    planner: str
    geometry: OpeningGeometry
    phi: np.ndarray
    base_xy: np.ndarray
    base_yaw: np.ndarray
    direction: np.ndarray
    q: np.ndarray
    j5_xy: np.ndarray
    clearance: np.ndarray
    sweep_clearance: np.ndarray
    start_xy: np.ndarray
    start_yaw: float
    start_offset: float
    initial_turn: float
    path_length: float
    total_turning: float
    ellipse: PaperEllipse | None = field(default=None)
    square_up: float = 0.0
    n_square: int = 0

    @property
    def q1_start(self) -> float:
        """q1 at the start pose, before the turn in place (rad)."""
        return float(self.q[0, 0] + self.initial_turn)


def _check_plan_inputs(start_base_xy: np.ndarray, start_yaw: float, start_angle: float,
                       target_angle: float, n_steps: int, planner: str) -> np.ndarray:
    start = np.asarray(start_base_xy, dtype=float)
    if start.shape != (2,) or not np.all(np.isfinite(start)):
        raise ValueError(f"start_base_xy must be a finite (2,) position in m, got {start_base_xy!r}")
    if not np.isfinite(start_yaw):
        raise ValueError(f"start_yaw must be finite (rad), got {start_yaw!r}")
    if not 0.0 <= start_angle < target_angle <= np.pi:
        raise ValueError(f"need 0 <= start_angle < target_angle <= pi (rad), got "
                         f"{start_angle}, {target_angle}")
    if n_steps < 2:
        raise ValueError(f"n_steps must be at least 2, got {n_steps}")
    if planner not in PLANNERS:
        raise ValueError(f"unknown planner {planner!r}; use one of {PLANNERS}")
    return start


def plan_opening(geometry: OpeningGeometry, start_base_xy: np.ndarray, start_yaw: float,
                 target_angle: float = np.pi / 2, planner: str = "arc",
                 start_angle: float = 0.0, n_steps: int | None = None,
                 joint_limits: tuple[float, float] = (2.6, 2.0),
                 turn_weight: float = 0.4) -> OpeningPlan:
    """Plan the base path in G that opens the door from start_angle to target_angle (rad).

    start_base_xy: J1 (O's origin) in G at the start (m), e.g. DoorEstimate.base_xy.
    start_yaw: base heading in G at the start (rad); 0 when G is parallel to O.
    planner: "arc" (default), "shortest" or "ellipse", the paper's (module
    docstring; its plans break J5's limit, see docs/planning.md). n_steps: number of
    door angles (default one per 0.5 deg). joint_limits: |q1|, |q5| limits
    (rad) the "shortest" planner keeps clear of by JOINT_MARGIN.
    turn_weight: m/rad, the "shortest" planner's cost is travel + turn_weight *
    turning; the default is max_speed / max_yaw_rate of the nominal base, so
    the cost is the drive time at full speed (in metres).

    The start is projected radially onto the circle |J1 - J5| = d15; how far
    it was off is ``start_offset`` (check_plan refuses more than START_TOLERANCE).
    """
    if n_steps is None:
        n_steps = max(2, int(np.ceil(np.degrees(target_angle - start_angle) * 2)) + 1)
    start = _check_plan_inputs(start_base_xy, start_yaw, start_angle, target_angle, n_steps, planner)
    phi = np.linspace(start_angle, target_angle, n_steps)
    J5 = j5_position(geometry, phi)
    j1_0 = _on_circle(J5[0], start, geometry.d15)
    ellipse = None
    n_square = 0
    if planner == "arc":
        square = _square_up(geometry, phi[0], j1_0)
        n_square = len(square) - 1
        J1 = np.vstack([square[:-1], _arc_path(geometry, phi, square[-1])])
        phi = np.r_[np.full(n_square, phi[0]), phi]
        J5 = j5_position(geometry, phi)
    elif planner == "shortest":
        J1 = _shortest(geometry, phi, j1_0, start_yaw, joint_limits, turn_weight)
    else:
        ellipse = paper_ellipse(geometry, j1_0)
        J1 = _ellipse_path(geometry, phi, j1_0, ellipse)
    rod = _angle(J5 - J1)
    if n_square:
        yaw, direction = _swing_then_pull_headings(J1, rod, n_square)
    else:
        yaw, direction = base_headings(J1, rod)
    # Turn in place to the path's heading, the short way, before pulling.
    initial_turn = float(wrap_angle(yaw[0] - start_yaw))
    yaw = yaw - yaw[0] + start_yaw + initial_turn
    q = joint_angles(geometry, phi, J1, yaw)
    clearance = _leaf_clearance(geometry, phi, J1)
    return OpeningPlan(
        planner=planner, geometry=geometry, phi=phi, base_xy=J1, base_yaw=yaw,
        direction=direction, q=q, j5_xy=J5, clearance=clearance,
        sweep_clearance=sweep_clearance(geometry, phi, J1), start_xy=start,
        start_yaw=float(start_yaw), start_offset=float(np.linalg.norm(start - j1_0)),
        initial_turn=initial_turn,
        path_length=float(np.sum(np.linalg.norm(np.diff(J1, axis=0), axis=1))),
        total_turning=float(abs(initial_turn) + np.sum(np.abs(np.diff(yaw)))),
        ellipse=ellipse,
        square_up=float(wrap_angle(rod[n_square] - rod[0])) if n_square else 0.0, n_square=n_square,
    )


def _square_up(geometry: OpeningGeometry, phi0: float, j1_0: np.ndarray) -> np.ndarray:
    """J1 (M, 2) swung about J5(phi0) from j1_0 onto the leaf's normal; just j1_0 if nearly there.

    J5 stands still, so the door does too: the base drives on the circle of
    radius d15 about J5 (heading across the rod, q1 held) and only J5 turns.
    """
    j5 = j5_position(geometry, phi0)
    _, n = door_directions(geometry, phi0)
    normal = float(_angle(n))
    delta = float(wrap_angle(_angle(j1_0 - j5) - normal))
    if abs(delta) < SQUARE_UP_MIN:
        return j1_0[None, :]
    m = int(np.ceil(abs(delta) / _SQUARE_UP_STEP)) + 1
    ang = normal + delta * np.linspace(1.0, 0.0, m)
    d = float(np.linalg.norm(j1_0 - j5))
    return j5 + d * np.column_stack([np.cos(ang), np.sin(ang)])


def _swing_then_pull_headings(J1: np.ndarray, rod: np.ndarray, n_square: int) -> tuple[np.ndarray, np.ndarray]:
    """Headings and driving directions for a square-up swing (nodes 0..n_square) then the pull.

    The swing runs across the rod, forward or in reverse; then the base turns in
    place to the pull's heading. When the pull starts (the door still at rest)
    the base's yaw rate drags J1 on, so that turn is made the way that yaw rate
    goes, even when it is the longer way round: J1 then keeps turning one way.
    A passive joint whose motion reverses passes its stiction, and a
    compensation a cycle late, to the grasp.
    """
    pull_yaw, pull_dir = base_headings(J1[n_square:], rod[n_square:])
    k = min(len(pull_yaw) - 1, 5)
    steer = float(np.sign(pull_yaw[k] - pull_yaw[0])) or 1.0
    tangent = float(_segment_tangents(J1[:n_square + 1])[0])
    best = None
    for flip in (0.0, np.pi):
        swing_yaw, swing_dir = base_headings(J1[:n_square + 1], rod[:n_square + 1], tangent + flip)
        end = float(swing_yaw[n_square - 1])
        turn = float(wrap_angle(pull_yaw[0] - end))
        if np.sign(turn) != steer:
            turn += steer * 2 * np.pi
        if best is None or abs(turn) < abs(best[0]):
            best = (turn, swing_yaw[:n_square], swing_dir[:n_square], end)
    turn, swing_yaw, swing_dir, end = best
    yaw = np.r_[swing_yaw, pull_yaw - pull_yaw[0] + end + turn]
    return yaw, np.r_[swing_dir, pull_dir]


def _arc_path(geometry: OpeningGeometry, phi: np.ndarray, j1_0: np.ndarray,
              drift: float = ARC_ROD_DRIFT) -> np.ndarray:
    """J1 keeps the rod along the leaf's normal, turned off it by `drift` (rad) in proportion
    to the opening (ARC_ROD_DRIFT): the arm pulls nearly square to the door.

    Without the drift J1 runs on a circle about the hinge (radius
    sqrt(r^2 + (l_g + d15)^2)), the transmission is r / dw ~ 1 all the way and
    q5 ~ 0; with it q5 turns by `drift` over the pull. The rod's initial direction
    (the start pose is what it is) is blended into the normal over the first
    ARC_BLEND of opening.
    """
    J5 = j5_position(geometry, phi)
    _, n = door_directions(geometry, phi)
    rod0 = _angle(j1_0 - J5[0])
    delta0 = float(wrap_angle(rod0 - _angle(n[0])))
    w = np.clip(1.0 - (phi - phi[0]) / ARC_BLEND, 0.0, 1.0)
    w = w * w * (3 - 2 * w)                       # smoothstep: no kink where the blend ends
    opened = (phi - phi[0]) / max(float(phi[-1] - phi[0]), 1e-12)
    ang = _angle(n) + delta0 * w + geometry.sign * drift * opened
    return J5 + geometry.d15 * np.stack([np.cos(ang), np.sin(ang)], axis=-1)


def transmission(geometry: OpeningGeometry, phi: np.ndarray, base_xy: np.ndarray) -> np.ndarray:
    """cos of the angle between the rod (J5 to J1) and J5's direction of motion as the door opens.

    Positive: the base pulls the door open through the rod in tension. Near 0:
    a toggle position (see MIN_TRANSMISSION).
    """
    phi = np.asarray(phi, dtype=float)
    h = 1e-6
    tangent = (j5_position(geometry, phi + h) - j5_position(geometry, phi - h)) / (2 * h)
    rod = np.asarray(base_xy, dtype=float) - j5_position(geometry, phi)
    return np.sum(_unit(tangent) * _unit(rod), axis=-1)


# ----------------------------------------------------------------------------
# checks before anything moves
# ----------------------------------------------------------------------------

def _joint_limit(robot: RobotDescription, i: int) -> tuple[float, float]:
    j = robot.joints[i]
    return j.lower, j.upper


def _limit_excess(value: float, lower: float, upper: float, margin: float) -> float:
    """How far value is beyond [lower + margin, upper - margin] (rad); <= 0 if inside."""
    return max(lower + margin - value, value - (upper - margin))


def check_workable_area(geometry: OpeningGeometry, start_base_xy: np.ndarray,
                        robot: RobotDescription, start_angle: float = 0.0,
                        tolerance: float = START_TOLERANCE) -> None:
    """Paper assumption (ii), checked: the arm in the opening configuration reaches the knob.

    Raises PlanError if the held q2, q3 (eq. 24's q2d, -q2d unless the grasp's) are outside J2/J3
    limits, or the start base position is not at d15 (within ``tolerance``, m) from J5.
    """
    for i, value in zip((1, 2), geometry.arm):
        lo, hi = _joint_limit(robot, i)
        excess = _limit_excess(value, lo, hi, 0.0)
        if excess > 0:
            name = robot.joints[i].name
            raise PlanError(f"workable area: {name} would need {value:.3f} rad to reach the knob at "
                            f"{geometry.knob_height:.3f} m, {excess:.3f} rad beyond [{lo}, {hi}]",
                            what=name, phi=start_angle, excess=excess)
    j5 = j5_position(geometry, start_angle)
    reach = float(np.linalg.norm(np.asarray(start_base_xy, dtype=float) - j5))
    off = reach - geometry.d15
    if abs(off) > tolerance:
        raise PlanError(f"workable area: the start base is {reach:.3f} m from J5, the arm reaches "
                        f"d15 = {geometry.d15:.3f} m in the opening configuration ({off:+.3f} m, "
                        f"tolerance {tolerance:.3f} m)", what="reach", phi=start_angle, excess=abs(off) - tolerance)


def _rod_crosses_leaf(geometry: OpeningGeometry, phi: float, j1: np.ndarray, j5: np.ndarray) -> bool:
    """Whether the horizontal arm J1-J5 passes through the leaf (wrapping round its edge)."""
    u, _ = door_directions(geometry, phi)
    a, b = np.zeros(2), (geometry.radius + LEAF_MARGIN) * u

    def orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> float:
        return float(np.sign((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])))

    return (orient(j1, j5, a) != orient(j1, j5, b)) and (orient(a, b, j1) != orient(a, b, j5))


def check_plan(plan: OpeningPlan, robot: RobotDescription, margin: float = JOINT_MARGIN) -> None:
    """Refuse a plan before anything moves: raise PlanError naming the first violation.

    Checked: the workable area (check_workable_area), q1 at the start pose and
    through the turn in place, then at each door angle in order: q1 and q5
    within limits less ``margin`` (rad), the base disc clear of the leaf, the
    arm not passing through the leaf.
    """
    g = plan.geometry
    check_workable_area(g, plan.start_xy, robot, float(plan.phi[0]))
    lo, hi = _joint_limit(robot, 0)
    excess = _limit_excess(plan.q1_start, lo, hi, margin)
    if excess > 0:
        raise PlanError(f"J1 at the start pose is {plan.q1_start:.3f} rad, {excess:.3f} rad beyond "
                        f"its limits less margin", what="J1", phi=float(plan.phi[0]), excess=excess)
    for k, phi in enumerate(plan.phi):
        deg = np.degrees(phi)
        for i in (0, 4):
            lo, hi = _joint_limit(robot, i)
            excess = _limit_excess(plan.q[k, i], lo, hi, margin)
            if excess > 0:
                name = robot.joints[i].name
                raise PlanError(f"{name} = {plan.q[k, i]:.3f} rad at door angle {deg:.1f} deg is "
                                f"{excess:.3f} rad beyond [{lo + margin:.2f}, {hi - margin:.2f}]",
                                what=name, phi=float(phi), excess=excess)
        if plan.clearance[k] < 0:
            raise PlanError(f"base collides with the door leaf at door angle {deg:.1f} deg: "
                            f"{-plan.clearance[k]:.3f} m of overlap", what="leaf",
                            phi=float(phi), excess=float(-plan.clearance[k]))
        tr = float(transmission(g, phi, plan.base_xy[k]))
        if abs(tr) < MIN_TRANSMISSION:
            raise PlanError(f"the base path nears a toggle position at door angle {deg:.1f} deg: "
                            f"the rod is {np.degrees(np.arccos(min(1.0, abs(tr)))):.0f} deg off the door's "
                            f"motion (transmission {tr:+.2f}, needs |.| >= {MIN_TRANSMISSION})",
                            what="transmission", phi=float(phi), excess=MIN_TRANSMISSION - abs(tr))
        if _rod_crosses_leaf(g, phi, plan.base_xy[k], plan.j5_xy[k]):
            raise PlanError(f"the arm passes through the door leaf at door angle {deg:.1f} deg",
                            what="arm", phi=float(phi), excess=0.0)
