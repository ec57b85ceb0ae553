"""Soft impact of the bumpers with obstacles (thesis §3.3, eq. 3.10–3.28, appendix F).

Geometry
--------
The bumpers are spheres of radius ρ = 0.04 m centred on the four motor centres (eq. 3.11):
m1 front-left (+0.08, −0.08, 0), m2 front-right (+0.08, +0.08, 0), m3 rear-right
(−0.08, +0.08, 0), m4 rear-left (−0.08, −0.08, 0), body FRD. A bumper centre in NED is
``pos + R·r_i`` (eq. 3.12–3.13) with R the body→NED rotation (``rot_rows``, the rows of
:func:`sim_bridge.world.environment.rotation_body_to_ned`).

Plane, either side (eq. 3.14–3.21). Eq. 3.18–3.21 are four cases made of two questions: on
which side of the plane is the drone (the thesis infers it from the angle γ_i between the arm
and the plane normal: a bumper that approaches the plane points towards it), and has the
motor centre already crossed the plane (δ_CP ≤ δ_CMi: the CoG is closer to the plane than the
motor centre's offset along the normal)? All four give the same vector: the penetration of
the sphere into the half-space beyond the plane as seen from the CoG, depth ρ − h_i with h_i
the distance of the motor centre from the plane counted positive on the CoG's side (so the
depth exceeds ρ once the centre has crossed, eq. 3.19/3.20), pointing from the CoG's side into
the plane; P_a, where the force acts, is the motor centre projected onto the plane. This
module computes exactly that, taking the side from the CoG itself (the sign of the CoG's
signed distance; a CoG exactly on the plane counts as the positive side). Wherever the
CoG is farther than ρ from the plane the two readings agree (a bumper in contact then always
points at the plane); nearer than that the γ test can pick the wrong side for a bumper whose
arm points away from the plane or lies in it (γ_i = π/2 up to rounding, e.g. a level drone and
a horizontal plane), and the CoG side cannot. One more difference: eq. 3.14 detects contact by
the unsigned distance |δ_i| ≤ ρ, so a bumper whose centre has gone more than ρ through the
plane (penetration beyond 2ρ = 8 cm) would drop out of contact and let the drone through;
here it keeps being pushed back.

Force law
---------
Normal (eq. 3.10, 3.22): N_i = K·δ_i^n + D·δ̇_i along the plane's normal towards the CoG's
side, with δ̇_i = −u·v_P, the speed of the contact point into the obstacle from the rigid-body
velocity v_P = v_CoG + ω × r_P (ω = R·ω_body, r_P from the CoG to P_a). N_i is clamped at 0:
an obstacle pushes, it never pulls. Without the clamp the damping term turns negative late in
the restitution (δ small, δ̇ < 0) and glues the drone to the wall: with table 4.6 a
two-bumper head-on impact then leaves at almost zero speed. With the clamp the bumper simply
stops being pushed once the spring no longer outweighs the damper, and leaves.

Friction (eq. 3.23–3.25): dynamic friction of magnitude μd·N_i opposing the tangential
velocity v_t of the contact point P_a (v_P minus its normal component). Coulomb friction is
discontinuous at v_t = 0, where it would chatter in a fixed-step integrator; it is smoothed as
F_t = −μd·N·v_t / sqrt(|v_t|² + v_slip²): equal to μd·N within 0.5 % once |v_t| ≥ 10·v_slip,
linear (viscous, slope μd·N/v_slip) below. ``v_slip`` is a field of :class:`ContactParams`
(default 0.01 m/s). There is no static friction (the thesis neglects it, §3.3.4), so a drone
resting on the ground under a steady sideways force creeps at about F·v_slip/(μd·N).

Force and moment (eq. 3.26–3.28): F_i = N_i·u + F_t,i, M_i = r_{CoG→P_ai} × F_i; the sums are
returned as the force in NED and the moment in the body frame (Rᵀ·ΣM_i, N·m).

Beyond the bumper: the housing contact
--------------------------------------
A bumper can only be compressed by its radius: once its penetration δ exceeds ρ the motor
centre has reached the obstacle's surface and the rigid frame behind the foam (the motor
mount and arm tip, and with the arms folded back the central housing: what the thesis saw in
Gazebo at 5 m/s, figure 4.19) touches it. That is a second, stiff contact at the same point
P_a: N_h = K_h·(δ − ρ)^n_h + D_h·δ̇, clamped at 0 like the bumper's, with friction μd_h·N_h,
added to the bumper's force. Its law is :data:`HOUSING_PARAMS` (``ContactModel(housing=...)``;
``None`` leaves it out, and the eq. 3.10 spring simply keeps growing past ρ as before).
It acts in the ``"equations"`` variant on planes and boxes; the appendix F listing has no
such term and is left as it is, and the ground is met by the gear first.
:class:`BumperContact` carries its share (``housing_force_n``).

``"equations"`` (the default) is the model of eq. 3.10–3.28 above: a pure function of the
state, penetration rate from the bumper's velocity, friction ∝ |N|, clamped against pull. It
is the default because it is the model the thesis describes and a well-posed ODE right-hand
side (the integrator, RK4 or solve_ivp, can evaluate it at any state), and because each of
the listing's departures below is either dimensionally wrong or a plain defect.

``"thesis_listing"`` reproduces the MATLAB block of appendix F, which differs from the
equations in these places (all reproduced here):

1. Penetration rate by finite difference, ``(pen − pen_old)/dt`` — with the sign reversed for
   a bumper whose arm points away from the plane normal (γ > π/2). The reversal makes the
   damping push *into* the plane (negative damping, energy gain) whenever the plane is
   approached from the side its normal points to (a free drone hitting the wall X = 10 from
   X > 10 at 2 m/s, written as the thesis writes it, leaves at about 12 m/s); the thesis's
   wall (approached from X < 10) never exercised it. A rate larger than the CoG speed is
   replaced by the previous rate (a cap against the jump at the first contact step).
2. The damping force is not clamped: late in restitution it pulls, and on the step after the
   bumper leaves, the rate (0 − pen_old)/dt still gives one step of pull towards the wall
   (unless the cap of item 1 holds the previous rate instead). A free drone (no thrust) hit
   into the wall at 2 m/s this way rebounds at 0.45 m/s at most and is then pulled back and
   held against the wall; with the clamp it leaves with CoR 0.18.
3. Friction magnitude μd·|pen| (metres, not newtons: about 3 mN at 1 cm), direction from the
   step's displacement of P_a; a displacement (m) larger than the CoG speed (m/s) is zeroed,
   which in effect only removes the jump from the zero vector at the first contact step.
4. The moment arm P_a − CoG is used only when every component of P_a is non-zero (MATLAB's
   ``if v ~= [0;0;0]`` is true only if all elements are), so a contact point on a coordinate
   plane (x, y or z = 0) gives no moment.
5. The moment is left in the NED frame; the thesis's plant added it to the body equations as
   it was (appendix B, ``b1*(u2+mx)``). This variant does the same: its ``moment_body`` is the
   listing's NED moment, unrotated (equal for a level drone with zero yaw).
6. The arm vectors use ``C_yaw·C_pitch·C_roll`` built from the *transposed* elemental
   rotations, i.e. (X(φ)·Y(θ)·Z(ψ))ᵀ, which is neither R nor Rᵀ: a drone yawed by +30° has
   its bumpers where the model puts them at −30°, and a pitched drone's front bumpers are
   mirrored above/below the CoG. Reproduced when ``listing_rotation`` is true (default); the
   Euler angles are recovered from ``rot_rows``.
7. The plane is written ``aX + bY + cZ − d1 = 0`` in the code against ``= −d`` in its comment
   and in eq. 3.14; and eq. 3.16 as printed (|aX + bY + cZ + d'|, d' = |aX_i + bY_i + cZ_i|) is
   not the CoG-to-motor-plane distance, while the listing's ``|n·(CoG − m_i)|`` is. Only the
   geometry matters here: obstacles are given as :class:`Plane` ``(a, b, c, d)`` with
   aX + bY + cZ + d = 0; the listing's case logic (γ flag, δ_CP against δ_CM with its ≥/<
   boundaries) is reproduced for planes. The listing's Euler-rate input is never used (the
   rotation enters only through the finite differences).

The listing is a discrete-time block and needs memory (pen, its rate and P_a per bumper and
obstacle from the previous step). :meth:`ContactModel.commit` evaluates the listing at an
accepted plant state with the step ``dt`` since the previous one and stores the result;
:meth:`ContactModel.wrench` then uses that memory unchanged, so every RK4 stage of the next
step sees the same ``pen_old``: the spring and the moment arm follow the stage's state, the
damping and the friction direction are held from the last commit (the block's output between
samples). ``wrench`` at the state just committed returns exactly the listing's output for that
step. Call ``commit`` once per accepted (sub)step, with that step's length; it does nothing
in the ``"equations"`` variant, so a plant can always call it. For boxes the listing has no
counterpart; the variant applies its force laws (1–4) to the box geometry, without the γ sign
reversal.

Obstacles
---------
:class:`Plane` (either side, as above), :class:`Box` (axis-aligned: a wall segment, a column;
contact with the nearest point of the box, so faces, edges and corners; a bumper centre inside
the box is pushed out through the nearest face, so keep boxes thicker than twice the deepest
expected penetration beyond ρ), :class:`Ground` (the plane z = z0, one-sided: it always pushes
up, −Z in NED). An obstacle may carry its own force-law parameters (K, D, n, μd, v_slip);
:class:`Ground` does by default (:data:`GROUND_PARAMS`). The sphere radius is the drone's
geometry and always comes from the model's parameters. The ground always uses the
``"equations"`` force law: the thesis had no ground, so there is no listing to follow.

Parameter sets
--------------
:data:`CONTACT_SETS` ``"thesis"``: table 4.6 as printed (K = 1.8e4, D = 8, n = 2, μd = 0.3).
``"calibrated"``: the least-squares fit of D to the experimental CoR 0.556 over 2–5 m/s
(``corequad-sim fit contact --cor 0.556 --speeds 2:5:0.5 --write``: the wall scenario with
the controller active, noisy sensors, the ``"equations"`` variant; K, n and μd of table 4.6),
read at import from :data:`CALIBRATED_FILE`, which also holds the fit's σ, residuals and
provenance (docs/results.md). It is the default set of the SIL because table 4.6's D = 8 in
the equations gives a CoR of only about 0.1–0.14 in that scenario (0.2–0.27 in the
one-degree-of-freedom check of eq. 3.22), far below the thesis's 0.5–0.6. If the file is
missing, :data:`PLACEHOLDER_CALIBRATED` (D = 3, from that check: CoR 0.49–0.59 over
2–5 m/s) stands in, with a warning.

Broad phase and cost
--------------------
The model keeps the CoG position of its last full check and the clearance then found (the
smallest distance from the CoG to an obstacle minus the reach, arm + ρ). While the CoG stays
within that clearance of the remembered point no bumper can touch anything whatever the
attitude, and ``wrench`` returns a shared constant after a few float operations (about 0.3 µs
here, with any number of obstacles); the cache only decides how much work is done, never the
result. Measured here (Python 3.11, one core): two bumpers on a wall about 4.5 µs per call,
four resting on the ground about 5 µs, within reach but not touching about 3 µs, the
``thesis_listing`` variant about 7 µs (and as much again for ``commit``).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import NamedTuple

__all__ = [
    "BUMPERS_BODY",
    "CALIBRATED_FILE",
    "CONTACT_SETS",
    "GROUND_PARAMS",
    "HOUSING_PARAMS",
    "PLACEHOLDER_CALIBRATED",
    "VARIANTS",
    "Box",
    "BumperContact",
    "ContactModel",
    "ContactParams",
    "Ground",
    "Plane",
    "load_contact_set",
]

Vec3 = tuple[float, float, float]
Rows = Sequence[Sequence[float]]

#: Motor centres, body FRD (m): m1 front-left, m2 front-right, m3 rear-right, m4 rear-left.
BUMPERS_BODY: tuple[Vec3, ...] = (
    (0.08, -0.08, 0.0),
    (0.08, 0.08, 0.0),
    (-0.08, 0.08, 0.0),
    (-0.08, -0.08, 0.0),
)

VARIANTS = ("equations", "thesis_listing")

_ZERO3: Vec3 = (0.0, 0.0, 0.0)
_NO_CONTACT = (_ZERO3, _ZERO3, False)
_UP: Vec3 = (0.0, 0.0, -1.0)  # NED
_CLEAR = (_ZERO3, _ZERO3, _ZERO3, _ZERO3)  # listing memory: pen, d_pen, p_a, friction direction


@dataclass(frozen=True)
class ContactParams:
    """Hunt–Crossley contact parameters (eq. 3.10, 3.23; table 4.6 defaults).

    K: spring ratio (N/m^n); D: damping ratio (N·s/m); n: spring exponent; mu_d: dynamic
    friction coefficient; bumper_radius: ρ (m); v_slip: tangential speed (m/s) below which
    friction fades linearly to zero instead of switching sign (see the module docstring).
    """

    K: float = 1.8e4
    D: float = 8.0
    n: float = 2.0
    mu_d: float = 0.3
    bumper_radius: float = 0.04
    v_slip: float = 0.01

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"contact parameter {f.name}: expected a number, got {value!r}")
            if not math.isfinite(value) or value < 0:
                raise ValueError(
                    f"contact parameter {f.name}: must be finite and >= 0, got {value!r}"
                )
        for name in ("n", "bumper_radius", "v_slip"):
            if getattr(self, name) <= 0:
                raise ValueError(
                    f"contact parameter {name}: must be > 0, got {getattr(self, name)!r}"
                )

    def replace(self, **changes: float) -> ContactParams:
        """A copy with some fields changed (validated)."""
        return replace(self, **changes)


#: Where ``corequad-sim fit contact --write`` stores the ``calibrated`` set: a JSON file
#: shipped in this package, with the fit's provenance (date, command, residuals, σ).
CALIBRATED_FILE = Path(__file__).with_name("contact_calibrated.json")

#: The stand-in for a missing ``CALIBRATED_FILE``: D = 3 with the rest of table 4.6, from the
#: issue's one-degree-of-freedom check of eq. 3.22.
PLACEHOLDER_CALIBRATED = ContactParams(K=1.8e4, D=3.0, n=2.0, mu_d=0.3)


def load_contact_set(path: str | Path) -> ContactParams:
    """The parameter set stored in a fit record (``{"params": {...}, ...}``); ValueError
    naming the file if it is not one."""
    try:
        record = json.loads(Path(path).read_text())
        return ContactParams(**record["params"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"contact parameter file {path}: not a parameter record ({exc})") from None


def _calibrated() -> ContactParams:
    try:
        return load_contact_set(CALIBRATED_FILE)
    except FileNotFoundError:
        warnings.warn(
            f"{CALIBRATED_FILE.name} is missing: the calibrated contact set falls back to the "
            "placeholder D = 3",
            stacklevel=2,
        )
        return PLACEHOLDER_CALIBRATED


#: Named parameter sets. "thesis": table 4.6 as printed. "calibrated": the least-squares fit
#: to the experimental CoR 0.556 (``corequad-sim fit contact``), read from ``CALIBRATED_FILE``.
CONTACT_SETS: dict[str, ContactParams] = {
    "thesis": ContactParams(K=1.8e4, D=8.0, n=2.0, mu_d=0.3),
    "calibrated": _calibrated(),
}

#: The housing contact beyond the bumper (module docstring; the thesis has none; chosen
#: here). Linear (n = 1): a hard plastic arm tip or motor mount against a wall. K_h = 1e5 N/m
#: is about 70 times the bumper's own stiffness when fully compressed (n·K·ρ^(n−1) = 1440 N/m
#: for table 4.6) and of the order of a 3D-printed arm in bending (10^4–10^5 N/m), so the
#: housing stops the drone within millimetres; D_h = 20 N·s/m, a damping ratio of about 0.07
#: on the drone's mass per contact, keeps its rate (√(4·K_h/m_eff) ≈ 4700/s for four contacts
#: on the pitch inertia) the plant's substep bound (``ContactParams`` with n = 1:
#: n·K·ρ^(n−1) = K_h; the model exposes it as ``housing_params``, next to ``params``: 10
#: substeps per 1 ms tick, against 2 for the bumpers of the calibrated set; with 2 a 5 m/s
#: impact's CoR comes out 0.6 % off). μd 0.3 as table 4.6. ``bumper_radius`` is not used:
#: the bumper's ρ is.
HOUSING_PARAMS = ContactParams(K=1.0e5, D=20.0, n=1.0, mu_d=0.3)

#: The ground's own force law (the thesis had none; chosen here). Hertzian exponent 1.5 for a
#: sphere on a plane; K so that the 0.1913 kg drone resting on four contacts sinks about
#: 0.8 mm (K·δ^1.5 = m·g/4); then the vertical mode is about 21 Hz and D = 8 per contact
#: damps it at about 0.6 of critical, slow enough for RK4 at the 1 kHz tick without
#: subdividing. μd 0.5: a soft bumper or a gear foot on floor or grass.
GROUND_PARAMS = ContactParams(K=2.0e4, D=8.0, n=1.5, mu_d=0.5)


class Plane:
    """The plane aX + bY + cZ + d = 0 (NED), approached from either side (eq. 3.14)."""

    kind = 0
    __slots__ = ("a", "b", "c", "d", "d0", "nx", "ny", "nz", "params")

    def __init__(self, a: float, b: float, c: float, d: float, params: ContactParams | None = None):
        for name, value in (("a", a), ("b", b), ("c", c), ("d", d)):
            if not math.isfinite(value):
                raise ValueError(f"Plane: {name} must be finite, got {value!r}")
        norm = math.sqrt(a * a + b * b + c * c)
        if norm == 0.0:
            raise ValueError(f"Plane: normal (a, b, c) = ({a}, {b}, {c}) is zero")
        self.a, self.b, self.c, self.d = float(a), float(b), float(c), float(d)
        self.nx, self.ny, self.nz, self.d0 = a / norm, b / norm, c / norm, d / norm
        self.params = params

    def signed_distance(self, x: float, y: float, z: float) -> float:
        """Distance from the plane, positive on the side the normal (a, b, c) points to."""
        return self.nx * x + self.ny * y + self.nz * z + self.d0

    def __repr__(self) -> str:
        return f"Plane({self.a!r}, {self.b!r}, {self.c!r}, {self.d!r})"


class Box:
    """An axis-aligned box from ``min_xyz`` to ``max_xyz`` (NED, m): a wall segment, a column."""

    kind = 1
    __slots__ = ("hi", "lo", "params")

    def __init__(
        self,
        min_xyz: Sequence[float],
        max_xyz: Sequence[float],
        params: ContactParams | None = None,
    ):
        lo, hi = tuple(float(v) for v in min_xyz), tuple(float(v) for v in max_xyz)
        if len(lo) != 3 or len(hi) != 3:
            raise ValueError(f"Box: corners must have 3 coordinates, got {min_xyz!r}, {max_xyz!r}")
        for axis, a, b in zip("xyz", lo, hi, strict=True):
            if not (math.isfinite(a) and math.isfinite(b)) or not a < b:
                raise ValueError(f"Box: need finite min_{axis} < max_{axis}, got {a!r}, {b!r}")
        self.lo, self.hi = lo, hi
        self.params = params

    def distance(self, x: float, y: float, z: float) -> float:
        """Euclidean distance from a point to the box (0 inside)."""
        (x0, y0, z0), (x1, y1, z1) = self.lo, self.hi
        dx = x0 - x if x < x0 else (x - x1 if x > x1 else 0.0)
        dy = y0 - y if y < y0 else (y - y1 if y > y1 else 0.0)
        dz = z0 - z if z < z0 else (z - z1 if z > z1 else 0.0)
        return math.sqrt(dx * dx + dy * dy + dz * dz)

    def __repr__(self) -> str:
        return f"Box({self.lo!r}, {self.hi!r})"


class Ground:
    """The ground z = z0 (NED, so everything with Z > z0 is underground); pushes up only."""

    kind = 2
    __slots__ = ("params", "z")

    def __init__(self, z: float = 0.0, params: ContactParams | None = GROUND_PARAMS):
        if not math.isfinite(z):
            raise ValueError(f"Ground: z must be finite, got {z!r}")
        self.z = float(z)
        self.params = params

    def __repr__(self) -> str:
        return f"Ground(z={self.z!r})"


Obstacle = Plane | Box | Ground


class BumperContact(NamedTuple):
    """One bumper touching one obstacle (for metrics and plots)."""

    obstacle: int  # index into ContactModel.obstacles
    bumper: int  # 0..3 for m1..m4
    penetration_m: float  # δ (depth of the sphere into the obstacle)
    penetration_rate_mps: float  # δ̇ as the variant computes it
    normal_force_n: float  # N along the outward normal (after the clamp, equations)
    force_ned: Vec3  # total force on the drone at this bumper
    point_ned: Vec3  # P_a, where it acts
    normal_ned: Vec3  # unit normal out of the obstacle, towards the drone
    housing_force_n: float = 0.0  # of normal_force_n, the housing contact's (past ρ)
    # largest slope of the smoothed friction, |∂F_t/∂v_t| = μ·N/√(|v_t|² + v_slip²) (N·s/m):
    # μ·N/v_slip while the contact point sticks, μ·N/|v_t| while it slides (0: no such law)
    friction_slope_n_s_per_m: float = 0.0


class ContactModel:
    """Contact wrench of the bumpers against a set of obstacles.

    ``wrench(pos, vel, rot_rows, omega_body)`` takes the CoG position and velocity (NED), the
    body→NED rotation rows and the body rates (p, q, r) and returns ``(force_ned,
    moment_body, active)``; ``active`` is true while any bumper overlaps any obstacle (even
    with the force clamped to zero), the plant's cue to subdivide its step. ``housing`` is
    the law of the stiff contact beyond the bumper (:data:`HOUSING_PARAMS`; None: none),
    exposed as ``housing_params``.
    """

    def __init__(
        self,
        obstacles: Iterable[Obstacle],
        params: ContactParams | str = "thesis",
        variant: str = "equations",
        bumpers: Sequence[Sequence[float]] = BUMPERS_BODY,
        listing_rotation: bool = True,
        housing: ContactParams | None = HOUSING_PARAMS,
    ):
        if isinstance(params, str):
            if params not in CONTACT_SETS:
                raise ValueError(
                    f"contact parameter set {params!r}: expected one of {sorted(CONTACT_SETS)}"
                )
            params = CONTACT_SETS[params]
        if variant not in VARIANTS:
            raise ValueError(f"contact variant {variant!r}: expected one of {VARIANTS}")
        self.obstacles: tuple[Obstacle, ...] = tuple(obstacles)
        for ob in self.obstacles:
            if not isinstance(ob, (Plane, Box, Ground)):
                raise ValueError(f"contact obstacle {ob!r}: expected a Plane, Box or Ground")
        self.params = params
        self.variant = variant
        self.bumpers: tuple[Vec3, ...] = tuple(
            (float(b[0]), float(b[1]), float(b[2])) for b in bumpers
        )
        if not self.bumpers:
            raise ValueError("contact bumpers: need at least one")
        self.listing_rotation = listing_rotation
        if housing is not None and not isinstance(housing, ContactParams):
            raise ValueError(f"contact housing {housing!r}: expected ContactParams or None")
        self.housing_params = housing
        h = housing
        self._housing = None if h is None else (h.K, h.D, h.n, h.mu_d)
        rho = params.bumper_radius
        self.reach = (
            max(math.sqrt(bx * bx + by * by + bz * bz) for bx, by, bz in self.bumpers) + rho
        )
        # Per obstacle: (kind, obstacle, K, D, n, mu, v_slip, listing law?)
        self._obs = []
        for ob in self.obstacles:
            law = ob.params if ob.params is not None else params
            listing = variant == "thesis_listing" and ob.kind != Ground.kind
            self._obs.append((ob.kind, ob, law.K, law.D, law.n, law.mu_d, law.v_slip, listing))
        self._listing = variant == "thesis_listing"
        self.reset()

    def reset(self) -> None:
        """Forget the broad-phase cache and the listing's memory (a new flight)."""
        self._ref = (math.inf, math.inf, math.inf)
        self._clear2 = -1.0
        nb = len(self.bumpers)
        # thesis_listing memory per (obstacle, bumper)
        self._mem = [[_CLEAR] * nb for _ in self.obstacles]
        self._mem_live = False

    # ------------------------------------------------------------------ broad phase

    def _near(self, x: float, y: float, z: float) -> list[int] | None:
        """Indices of obstacles within reach of the CoG, or None (and the cache refreshed)."""
        dx, dy, dz = x - self._ref[0], y - self._ref[1], z - self._ref[2]
        if dx * dx + dy * dy + dz * dz < self._clear2:
            return None
        reach = self.reach
        near = []
        clearance = math.inf
        for k, (kind, ob, *_rest) in enumerate(self._obs):
            if kind == 0:
                gap = abs(ob.nx * x + ob.ny * y + ob.nz * z + ob.d0) - reach
            elif kind == 2:
                gap = (ob.z - z) - reach
            else:
                gap = ob.distance(x, y, z) - reach
            if gap <= 0.0:
                near.append(k)
            elif gap < clearance:
                clearance = gap
        if near:
            self._clear2 = -1.0
            return near
        self._ref = (x, y, z)
        self._clear2 = clearance * clearance
        return None

    # ------------------------------------------------------------------ public API

    def may_touch(self, x: float, y: float, z: float) -> bool:
        """False when no bumper can touch anything from a CoG at (x, y, z) and the model holds
        no contact memory (a cheap test before :meth:`wrench`)."""
        return self._mem_live or self._near(x, y, z) is not None

    def touch_key(self, pos: Sequence[float], rot_rows: Rows) -> int:
        """Which contacts touch at this pose, as bits: bit 2·(k·nb + i) for bumper i on
        obstacle k (penetration > 0), the next bit for its housing contact (penetration past
        the bumper radius). A plant that sees a bit appear inside a step knows a force began
        there that can jump (the damping term starts at D·δ̇) and can refine the step."""
        near = self._near(pos[0], pos[1], pos[2])
        if near is None:
            return 0
        hits, ground = self._hits(pos[0], pos[1], pos[2], rot_rows, near)
        nb = len(self.bumpers)
        key = 0
        for k, i, *_rest, h in hits:
            bit = 2 * (k * nb + i)
            key |= 1 << bit
            if h < 0.0 and self._housing is not None:
                key |= 2 << bit
        for k, i, *_rest in ground:
            key |= 1 << (2 * (k * nb + i))
        return key

    def wrench(
        self,
        pos: Sequence[float],
        vel: Sequence[float],
        rot_rows: Rows,
        omega_body: Sequence[float],
    ) -> tuple[Vec3, Vec3, bool]:
        """Contact force (NED, N), moment (body, N·m) and whether any bumper is in contact.

        In the ``thesis_listing`` variant ``active`` also stays true while the listing's memory
        still holds a contact (the step after the bumpers leave, when its damper still acts).
        """
        near = self._near(pos[0], pos[1], pos[2])
        if near is None and not self._mem_live:
            return _NO_CONTACT
        if self._listing:
            return self._listing_wrench(pos, vel, rot_rows, omega_body, near or [], None)
        return self._equations(pos, vel, rot_rows, omega_body, near, None)

    def contacts(
        self,
        pos: Sequence[float],
        vel: Sequence[float],
        rot_rows: Rows,
        omega_body: Sequence[float],
    ) -> list[BumperContact]:
        """Per-bumper details at this state (same physics as :meth:`wrench`)."""
        out: list[BumperContact] = []
        near = self._near(pos[0], pos[1], pos[2])
        if near is None and not self._mem_live:
            return out
        if self._listing:
            self._listing_wrench(pos, vel, rot_rows, omega_body, near or [], out)
        else:
            self._equations(pos, vel, rot_rows, omega_body, near, out)
        return out

    def commit(
        self,
        dt: float,
        pos: Sequence[float],
        vel: Sequence[float],
        rot_rows: Rows,
        omega_body: Sequence[float] = _ZERO3,
    ) -> None:
        """Advance the ``thesis_listing`` memory to an accepted state ``dt`` after the last one.

        No effect in the ``"equations"`` variant (pure function of the state).
        """
        if not self._listing:
            return
        if not dt > 0:
            raise ValueError(f"contact commit: dt must be > 0, got {dt!r}")
        near = self._near(pos[0], pos[1], pos[2])
        if near is None and not self._mem_live:
            return
        self._listing_commit(dt, pos, vel, rot_rows, near or [])

    # ------------------------------------------------------------------ equations (eq. 3.10–3.28)

    def _hits(self, x, y, z, rot_rows, near):
        """The bumpers that touch the ``near`` obstacles from a CoG at (x, y, z): (obstacle,
        bumper, arm to the centre (NED), outward normal, h) for planes and boxes, and
        (obstacle, bumper, arm, h) for the ground, whose normal is (0, 0, −1)."""
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rot_rows
        rho = self.params.bumper_radius
        obs, bumpers = self._obs, self.bumpers
        hits = []
        ground = []
        for k in near:
            kind, ob = obs[k][0], obs[k][1]
            if kind == 2:
                hc = ob.z - z
                for i, (bx, by, bz) in enumerate(bumpers):
                    az = r20 * bx + r21 * by + r22 * bz
                    if hc - az < rho:
                        ax = r00 * bx + r01 * by + r02 * bz
                        ground.append((k, i, ax, r10 * bx + r11 * by + r12 * bz, az, hc - az))
            elif kind == 1:
                for i, (bx, by, bz) in enumerate(bumpers):
                    ax = r00 * bx + r01 * by + r02 * bz
                    ay = r10 * bx + r11 * by + r12 * bz
                    az = r20 * bx + r21 * by + r22 * bz
                    hit = _box_closest(ob, x + ax, y + ay, z + az, rho)
                    if hit is not None:
                        hits.append((k, i, ax, ay, az, *hit))
            else:
                s = ob.nx * x + ob.ny * y + ob.nz * z + ob.d0
                if s >= 0.0:
                    ux, uy, uz, hc = ob.nx, ob.ny, ob.nz, s
                else:
                    ux, uy, uz, hc = -ob.nx, -ob.ny, -ob.nz, -s
                # u·(R·b) = (Rᵀ·u)·b: test each bumper before building its arm
                gx = r00 * ux + r10 * uy + r20 * uz
                gy = r01 * ux + r11 * uy + r21 * uz
                gz = r02 * ux + r12 * uy + r22 * uz
                for i, (bx, by, bz) in enumerate(bumpers):
                    h = hc + gx * bx + gy * by + gz * bz
                    if h < rho:
                        ax = r00 * bx + r01 * by + r02 * bz
                        ay = r10 * bx + r11 * by + r12 * bz
                        az = r20 * bx + r21 * by + r22 * bz
                        hits.append((k, i, ax, ay, az, ux, uy, uz, h))
        return hits, ground

    def _equations(self, pos, vel, rot_rows, omega_body, near, record):
        x, y, z = pos
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rot_rows
        rho = self.params.bumper_radius
        obs = self._obs
        hits, ground = self._hits(x, y, z, rot_rows, near)
        if not hits and not ground:
            return _NO_CONTACT
        vx, vy, vz = vel
        p, q, r = omega_body
        wx = r00 * p + r01 * q + r02 * r  # body rates in NED
        wy = r10 * p + r11 * q + r12 * r
        wz = r20 * p + r21 * q + r22 * r
        fx = fy = fz = mx = my = mz = 0.0
        for k, i, ax, ay, az, ux, uy, uz, h in hits:
            _kind, _ob, kk, dd, nn, mu, vs, _listing = obs[k]
            delta = rho - h
            # P_a relative to the CoG: the bumper centre moved back onto the surface
            px, py, pz = ax - h * ux, ay - h * uy, az - h * uz
            # velocity of the drone's material point at P_a
            cvx = vx + wy * pz - wz * py
            cvy = vy + wz * px - wx * pz
            cvz = vz + wx * py - wy * px
            vn = cvx * ux + cvy * uy + cvz * uz
            normal = kk * delta**nn - dd * vn
            if normal < 0.0:
                normal = 0.0
            housing = 0.0
            if h < 0.0 and self._housing is not None:
                # past the bumper's radius: the rigid frame behind it touches too
                hk, hd, hn, hmu = self._housing
                housing = hk * (-h) ** hn - hd * vn
                if housing < 0.0:
                    housing = 0.0
            if normal <= 0.0 and housing <= 0.0:
                bfx = bfy = bfz = scale = 0.0
            else:
                tx, ty, tz = cvx - vn * ux, cvy - vn * uy, cvz - vn * uz
                grip = mu * normal + (hmu * housing if housing > 0.0 else 0.0)
                normal += housing
                scale = grip / math.sqrt(tx * tx + ty * ty + tz * tz + vs * vs)
                bfx = normal * ux - scale * tx
                bfy = normal * uy - scale * ty
                bfz = normal * uz - scale * tz
                fx += bfx
                fy += bfy
                fz += bfz
                mx += py * bfz - pz * bfy
                my += pz * bfx - px * bfz
                mz += px * bfy - py * bfx
            if record is not None:
                point = (x + px, y + py, z + pz)
                record.append(
                    BumperContact(
                        k,
                        i,
                        delta,
                        -vn,
                        normal,
                        (bfx, bfy, bfz),
                        point,
                        (ux, uy, uz),
                        housing,
                        scale,
                    )
                )
        # the ground: the same law written out for u = (0, 0, −1) (it runs all the time
        # the drone rests on it); P_a = (ax, ay, az + h) from the CoG, vn = −(v_P)_z
        for k, i, ax, ay, az, h in ground:
            _kind, _ob, kk, dd, nn, mu, vs, _listing = obs[k]
            delta = rho - h
            pz = az + h
            cvx = vx + wy * pz - wz * ay
            cvy = vy + wz * ax - wx * pz
            cvz = vz + wx * ay - wy * ax
            normal = kk * delta**nn + dd * cvz
            if normal <= 0.0:
                normal = 0.0
                bfx = bfy = bfz = scale = 0.0
            else:
                scale = mu * normal / math.sqrt(cvx * cvx + cvy * cvy + vs * vs)
                bfx = -scale * cvx
                bfy = -scale * cvy
                bfz = -normal
                fx += bfx
                fy += bfy
                fz += bfz
                mx += ay * bfz - pz * bfy
                my += pz * bfx - ax * bfz
                mz += ax * bfy - ay * bfx
            if record is not None:
                point = (x + ax, y + ay, z + pz)
                record.append(
                    BumperContact(k, i, delta, cvz, normal, (bfx, bfy, bfz), point, _UP, 0.0, scale)
                )
        # Rᵀ·M: the moment in the body frame
        return (
            (fx, fy, fz),
            (
                r00 * mx + r10 * my + r20 * mz,
                r01 * mx + r11 * my + r21 * mz,
                r02 * mx + r12 * my + r22 * mz,
            ),
            True,
        )

    # ------------------------------------------------------------------ appendix F listing

    def _listing_arms(self, rot_rows):
        """Bumper arm vectors in NED as the listing builds them (see docstring, item 6)."""
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rot_rows
        if self.listing_rotation:
            # Euler angles of R = Z(ψ)Y(θ)X(φ), then C = Zᵀ·Yᵀ·Xᵀ as the listing multiplies them
            theta = -math.asin(max(-1.0, min(1.0, r20)))
            phi = math.atan2(r21, r22)
            psi = math.atan2(r10, r00)
            sf, cf = math.sin(phi), math.cos(phi)
            st, ct = math.sin(theta), math.cos(theta)
            sp, cp = math.sin(psi), math.cos(psi)
            # Yᵀ·Xᵀ
            a00, a01, a02 = ct, st * sf, -st * cf
            a10, a11, a12 = 0.0, cf, sf
            a20, a21, a22 = st, -ct * sf, ct * cf
            # Zᵀ·(Yᵀ·Xᵀ)
            r00, r01, r02 = cp * a00 + sp * a10, cp * a01 + sp * a11, cp * a02 + sp * a12
            r10, r11, r12 = -sp * a00 + cp * a10, -sp * a01 + cp * a11, -sp * a02 + cp * a12
            r20, r21, r22 = a20, a21, a22
        return [
            (
                r00 * bx + r01 * by + r02 * bz,
                r10 * bx + r11 * by + r12 * bz,
                r20 * bx + r21 * by + r22 * bz,
            )
            for bx, by, bz in self.bumpers
        ]

    def _listing_geometry(self, ob, kind, pos, arms, i):
        """(pen, p_a, flag) of bumper i against obstacle k, the listing's way (zeros if clear)."""
        x, y, z = pos
        ax, ay, az = arms[i]
        mxp, myp, mzp = x + ax, y + ay, z + az
        rho = self.params.bumper_radius
        if kind == 0:
            nx, ny, nz = ob.nx, ob.ny, ob.nz
            dot = nx * ax + ny * ay + nz * az
            flag = 1 if dot >= 0.0 else -1  # acos(dot/|arm|) <= π/2
            dist = abs(nx * mxp + ny * myp + nz * mzp + ob.d0)
            if dist > rho:
                return _ZERO3, _ZERO3, flag
            d_cp = abs(nx * x + ny * y + nz * z + ob.d0)
            d_cm = abs(dot)
            if flag == 1:
                sa = dist if d_cp >= d_cm else -dist
                sb = rho
            else:
                sa = dist if d_cp <= d_cm else -dist
                sb = -rho
            p_a = (mxp + sa * nx, myp + sa * ny, mzp + sa * nz)
            return ((sb - sa) * nx, (sb - sa) * ny, (sb - sa) * nz), p_a, flag
        hit = _box_closest(ob, mxp, myp, mzp, rho)
        if hit is None:
            return _ZERO3, _ZERO3, 1
        ux, uy, uz, h = hit
        delta = rho - h
        return (
            (-delta * ux, -delta * uy, -delta * uz),
            (mxp - h * ux, myp - h * uy, mzp - h * uz),
            1,
        )

    def _listing_commit(self, dt, pos, vel, rot_rows, near):
        vcog = math.sqrt(vel[0] * vel[0] + vel[1] * vel[1] + vel[2] * vel[2])
        arms = self._listing_arms(rot_rows)
        check = range(len(self._obs)) if self._mem_live else near
        live = False
        for k in check:
            kind, ob, *_law, listing = self._obs[k]
            if not listing:
                continue
            mem = self._mem[k]
            for i in range(len(self.bumpers)):
                pen_old, d_pen_old, p_a_old, _t = mem[i]
                pen, p_a, flag = self._listing_geometry(ob, kind, pos, arms, i)
                g = flag / dt
                d_pen = (
                    (pen[0] - pen_old[0]) * g,
                    (pen[1] - pen_old[1]) * g,
                    (pen[2] - pen_old[2]) * g,
                )
                if _norm(d_pen) > vcog:
                    d_pen = d_pen_old
                tang = (p_a[0] - p_a_old[0], p_a[1] - p_a_old[1], p_a[2] - p_a_old[2])
                if _norm(tang) > vcog:
                    tang = _ZERO3
                entry = (pen, d_pen, p_a, _unit(tang))
                if entry[0] == _ZERO3 and d_pen == _ZERO3 and p_a == _ZERO3:
                    entry = _CLEAR
                else:
                    live = True
                mem[i] = entry
        self._mem_live = live

    def _listing_wrench(self, pos, vel, rot_rows, omega_body, near, record):
        """The listing's output at this state with the memory of the last commit."""
        x, y, z = pos
        arms = self._listing_arms(rot_rows)
        check = range(len(self._obs)) if self._mem_live else near
        fx = fy = fz = mx = my = mz = 0.0
        active = self._mem_live
        ground = []
        for k in check:
            kind, ob, K, D, n, mu, _vs, listing = self._obs[k]
            if not listing:
                ground.append(k)
                continue
            mem = self._mem[k]
            for i in range(len(self.bumpers)):
                _pen_old, d_pen, _p_a_old, tdir = mem[i]
                pen, p_a, _flag = self._listing_geometry(ob, kind, pos, arms, i)
                depth = _norm(pen)
                if depth > 0.0:
                    active = True
                    ks = -K * depth ** (n - 1.0)  # −K·|pen|^n·pen/|pen|
                    sx, sy, sz = ks * pen[0], ks * pen[1], ks * pen[2]
                else:
                    sx = sy = sz = 0.0
                bx, by, bz = -D * d_pen[0], -D * d_pen[1], -D * d_pen[2]
                tx, ty, tz = -mu * depth * tdir[0], -mu * depth * tdir[1], -mu * depth * tdir[2]
                rfx, rfy, rfz = sx + bx + tx, sy + by + ty, sz + bz + tz
                fx += rfx
                fy += rfy
                fz += rfz
                if p_a[0] != 0.0 and p_a[1] != 0.0 and p_a[2] != 0.0:
                    lx, ly, lz = p_a[0] - x, p_a[1] - y, p_a[2] - z
                    mx += ly * rfz - lz * rfy
                    my += lz * rfx - lx * rfz
                    mz += lx * rfy - ly * rfx
                if record is not None and (depth > 0.0 or rfx or rfy or rfz):
                    un = _unit((-pen[0], -pen[1], -pen[2]))
                    rate = -(d_pen[0] * un[0] + d_pen[1] * un[1] + d_pen[2] * un[2])
                    normal = (sx + bx) * un[0] + (sy + by) * un[1] + (sz + bz) * un[2]
                    record.append(
                        BumperContact(k, i, depth, rate, normal, (rfx, rfy, rfz), p_a, un)
                    )
        if ground:
            (gfx, gfy, gfz), (gmx, gmy, gmz), gactive = self._equations(
                pos, vel, rot_rows, omega_body, ground, record
            )
            if gactive:
                # both moments go to the plant as body torques (the listing's unrotated)
                active = True
                fx, fy, fz = fx + gfx, fy + gfy, fz + gfz
                mx, my, mz = mx + gmx, my + gmy, mz + gmz
        if not active:
            return _NO_CONTACT
        return (fx, fy, fz), (mx, my, mz), True


def _norm(v) -> float:
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def _unit(v) -> Vec3:
    n = _norm(v)
    return (v[0] / n, v[1] / n, v[2] / n) if n > 0.0 else _ZERO3


def _box_closest(box: Box, cx: float, cy: float, cz: float, rho: float):
    """(ux, uy, uz, h) for a sphere centre against a box, or None when farther than ρ.

    u is the unit normal out of the box at the closest surface point, h the signed distance
    of the centre from it (negative inside: then the nearest face is taken).
    """
    (x0, y0, z0), (x1, y1, z1) = box.lo, box.hi
    qx = x0 if cx < x0 else (x1 if cx > x1 else cx)
    qy = y0 if cy < y0 else (y1 if cy > y1 else cy)
    qz = z0 if cz < z0 else (z1 if cz > z1 else cz)
    dx, dy, dz = cx - qx, cy - qy, cz - qz
    d2 = dx * dx + dy * dy + dz * dz
    if d2 > 0.0:
        if d2 >= rho * rho:
            return None
        h = math.sqrt(d2)
        return dx / h, dy / h, dz / h, h
    # centre inside (or on) the box: out through the nearest face
    best, u = cx - x0, (-1.0, 0.0, 0.0)
    for dist, face in (
        (x1 - cx, (1.0, 0.0, 0.0)),
        (cy - y0, (0.0, -1.0, 0.0)),
        (y1 - cy, (0.0, 1.0, 0.0)),
        (cz - z0, (0.0, 0.0, -1.0)),
        (z1 - cz, (0.0, 0.0, 1.0)),
    ):
        if dist < best:
            best, u = dist, face
    return u[0], u[1], u[2], -best
