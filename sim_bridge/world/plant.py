"""The quadcopter plant: the 12-state rigid-body model of thesis §3.2 with motors, battery,
drag, external forces, a ground with landing gear, and two integrators.

Frames and state
----------------
SI units, NED world (Z down), body FRD, ZYX Euler angles, R = Z(ψ)·Y(θ)·X(φ) (eq. 3.2–3.3,
``sim_bridge.world.environment.rotation_body_to_ned``). The state is the thesis's (eq. 3.4)::

    x = [φ, φ̇, θ, θ̇, ψ, ψ̇, X, Ẋ, Y, Ẏ, Z, Ż]

Equations of motion (eq. 3.5–3.9), as implemented
-------------------------------------------------
::

    φ̈ = a1·θ̇ψ̇ + a2·θ̇·Ωr + b1·U2 + Mx/Ixx        a1 = (Iyy − Izz)/Ixx   a2 = Jr/Ixx
    θ̈ = a3·φ̇ψ̇ − a4·φ̇·Ωr + b2·U3 + My/Iyy        a3 = (Izz − Ixx)/Iyy   a4 = Jr/Iyy
    ψ̈ = a5·φ̇θ̇ + b3·U4 + Mz/Izz                  a5 = (Ixx − Iyy)/Izz
    Ẍ = (−ux·U1 + Fx)/m                          b1 = l/Ixx  b2 = l/Iyy  b3 = 1/Izz
    Ÿ = (−uy·U1 + Fy)/m                          ux = cφ·sθ·cψ + sφ·sψ
    Z̈ = g + (−cφ·cθ·U1 + Fz)/m                   uy = cφ·sθ·sψ − sφ·cψ

with U1 = kT·(m1 + m2 + m3 + m4), U2 = kT·(m1 − m2 − m3 + m4), U3 = kT·(m1 + m2 − m3 − m4),
U4 = kD·(m1 − m2 + m3 − m4) (eq. 3.9; motors as eq. 3.11: 1 front-left, 2 front-right,
3 rear-right, 4 rear-left), F = drag + ground + contact + external force (NED) and
M = ground + contact + external moment (body, N·m). Three choices differ from the printed
thesis, each on purpose:

* **Horizontal thrust signs.** Eq. 3.5 prints ``+ux·U1/m``; appendix B has ``−ux·U1/m``
  ("to keep consistency for the downward z-axis"). Thrust acts along body −z, so its NED
  components are −U1·R[:, 2] = −U1·(ux, uy, cφcθ): the minus signs are right. Check: a
  negative pitch (nose down) accelerates +X, a positive roll (right wing down) +Y (§4.2.4.4).
* **Gyroscopic terms kept.** Appendix B's listing drops a1–a5 and Jr·Ωr; they are kept here
  (eq. 3.5). As in the thesis, the rotational equations use the Euler rates in place of the
  body rates (valid near hover, where the thesis's controllers keep the drone).
* **Moments from outside through the rate kinematics.** The contact, ground and external
  moments M (body frame) enter as W⁻¹·(Mx/Ixx, My/Iyy, Mz/Izz), W the ZYX rate kinematics
  (p, q, r) = W·(φ̇, θ̇, ψ̇). At level attitude W = 1 and this is eq. 3.5's φ̈ += Mx/Ixx, …;
  away from level it keeps a moment acting the right way on the Euler angles. Eq. 3.5's
  identity mapping, applied to a drone lying on its back (|φ| > 90°, where q = cos φ·θ̇),
  turns the ground's restoring moment into an anti-restoring one and the state diverges
  exponentially. The motor torques U2–U4 keep eq. 3.5 exactly.
* **Rotor term: signed Ωr, opposite signs in roll and pitch.** Eq. 3.8 defines
  Ωr = |Ω1 − Ω2 + Ω3 − Ω4| and eq. 3.5 adds +a2·θ̇·Ωr and +a4·φ̇·Ωr. The absolute value
  throws away which way the net rotor momentum points, so the gyroscopic moment would not
  reverse when the spin imbalance does, and equal signs in both equations make the term do
  work (d/dt ½ΣIω² = 2·Jr·φ̇θ̇Ωr ≠ 0), which a gyroscopic moment cannot. From eq. 3.9's yaw
  sign (ψ̈ ∝ +(m1 − m2 + m3 − m4)) the body reacts along +z to rotors 1 and 3, so those spin
  about −z and the rotors' momentum is h = −Jr·Ωr·ẑ with the signed Ωr = Ω1 − Ω2 + Ω3 − Ω4.
  Euler's equation I·ω̇ = τ − ω×(I·ω) − ω×h then gives +a2·q·Ωr in roll and −a4·p·Ωr in
  pitch (the form of Bouabdallah's model the thesis builds on). ``omega_r()`` returns the
  signed value; its absolute value is eq. 3.8.

Motors
------
A motor's PWM ratio m ∈ [0, 1] gives thrust kT·m and drag torque kD·m (linear, appendix A),
rotor speed Ω = pwm_to_rad_s·m (appendix E's ``pwm_to_rpm``, which is in fact rad/s:
30000 rpm at full PWM). With ``motor_tau_s`` > 0 each motor follows its command through a
first-order lag ṁ = (u − m)/τ, integrated exactly for the held command (so every RK4 stage
sees the motor at its own time); 0 reproduces the thesis (thrust follows the command).

Aerodynamic drag
----------------
F_drag = −c·(v − wind), linear in the air-relative velocity, c = ``drag_n_per_mps``
(0.0278 N/(m/s) by default; the thesis has none). The value is the Crazyflie 2.0's identified
rotor drag (Förster 2015, ETH IDSC bachelor thesis "System Identification of the Crazyflie
2.0 Nano Quadrocopter": k_d = 10.2506e-7 kg/rad per rotor, k_η = 2.3e-8 N/(rad/s)², 0.03 kg,
the figures RotorPy's ``crazyflie_params.py`` carries; c/m = 4·k_d·ω_hover/m = 0.244 /s),
scaled to this drone by the hover tip speed, since in blade-element theory rotor drag over
thrust goes as 1/(Ω_h·R): 45 mm props at 1789 rad/s (40.2 m/s) against the 3-inch AVAN Mini
at 1774 rad/s (150 g at 30000 rpm, thrust ∝ Ω², 47.8 g per rotor in hover: 67.6 m/s), so
c/m = 0.145 /s and c = 0.0278 N/(m/s). A steady 5 m/s then takes 4.2° of tilt (the thesis
reports about −4° at 5 m/s). No body (quadratic) drag is modelled: no figure for this frame
was found, and a guessed ½ρ·C_D·A·v² with C_D·A ≈ 0.01 m² would double the tilt at 5 m/s.
The first value, 0.1 N/(m/s), was what protocols.md §9 needed to make steady flight show its
tilt at all; any c > 0 does. It matters for the sensors: an accelerometer
measures specific force, (thrust + drag + contact)/m. With thrust only, that is always along
body z whatever the tilt, so any accelerometer-corrected attitude filter (the thesis's
complementary filter, Betaflight's) pulls its estimate to level while the drone flies tilted
(protocols.md §9: 8.9° of real pitch read as 0.0 in Betaflight SITL; 0.1 N/(m/s) fixed it).
Drag makes a steady tilted flight read the tilt: at terminal speed the specific force is
−g·e_z rotated into the body. One isotropic coefficient stands in for rotor drag (which acts
in the rotor plane) and body drag; at zero airspeed it is zero, so a hover trim is unaffected.

Ground and landing gear
-----------------------
The thesis had no ground (its drone falls when the simulation starts); here a flight starts
and ends resting on its gear. With ``ground=True`` the plant owns the ground plane
z = ``ground_z_m``: eight contact points touch it, the four gear feet (under the motors,
``gear_height_m`` below the CoG) and the lowest points of the four 0.04 m bumper spheres
(so a drone that lands upside down still meets the ground). Each is a spring-damper
N = k·δ + c·δ̇ (δ the depth below the plane), never pulling (N ≥ 0), with friction from a
stick anchor: while a point touches, a tangential spring-damper (same k, c) ties it to where
it first touched; when that force would exceed μ·N the point slides and the anchor follows
(Coulomb). A resting drone therefore has true static friction: it does not creep under a
torque or push below μ·N. Anchors move only between accepted (sub)steps. The default gear
(k = 1000 N/m, c = 7 N·s/m per point: 0.5 mm static deflection, vertical ζ ≈ 0.5) lets the
drone sit still, take off, and land from a 0.5 m drop with a couple of small bounces. The
gear feet are 0.05 m below the CoG, lower than the bumper spheres (0.04 m), so the bumpers
touch only when the drone is tipped. Do not also put a ground obstacle into the contact model
of a plant with ``ground=True`` (the ground would act twice); with ``ground=False`` the plant
has no ground and a contact model's ground takes over.

Contact model
-------------
``contact`` is any object with ``wrench(pos, vel, rot_rows, omega_body) -> (force_ned,
moment_body, active)`` (``sim_bridge.world.contact.ContactModel``). Its force enters the
translational equations as is; its moment enters as a torque in N·m (φ̈ += Mx/Ixx, …). The
thesis's appendix B adds the moment inside b1·(U2 + mx), i.e. as a force at arm length
(scaled by l/Ixx instead of 1/Ixx), while eq. 3.27 defines it as r × F in N·m and appendix B
itself adds mz through b3 = 1/Izz; the torque form is the dimensionally consistent one. If
the model has ``commit(dt, pos, vel, rot_rows, omega_body)`` (memory, e.g. the appendix F
listing's finite-difference penetration rate) the plant calls it once per accepted
(sub)step with that (sub)step's length and end state, so RK4 stages never advance its memory.
Per-bumper details come from the model's ``contacts(pos, vel, rot_rows, omega_body)`` when it
has one (``contact_state().bumpers``).

Integration
-----------
``step(pwm, dt)``: classic RK4 (written in its Runge–Kutta–Nyström form, the same method),
one step per tick while nothing touches: four plain-float derivative evaluations, then one
check of the end state (ground points, the contact model's broad phase). While a contact is
active the tick is split into n equal substeps with every force evaluated at every stage, n
= ⌈dt·λ/H⌉, H = ``substep_lambda_h`` (0.5), λ the contact's fastest rate: the fastest root
of I·s² + c·s + k of each of its modes, with m_eff the smallest of the mass and the inertias
over lever² it acts on. For the gear (vertical, tangential, roll, pitch and yaw modes, exact
for this geometry) λ ≈ 360/s: one substep at 1 kHz. For the contact model λ is an upper
bound from its parameters (four bumpers at once, stiffness n·K·ρ^(n−1) at a penetration of
one bumper radius): table 4.6 alone gives λ ≈ 1600/s, 4 substeps, the calibrated set ≈
570/s, 2 substeps; the housing contact behind the bumpers (K_h = 1e5 N/m) raises either to ≈
4700/s, 10 substeps. RK4 is stable to |λh| ≈ 2.8 and its error per step is ~(λh)⁵/120, so λh
≤ 0.5 on an upper bound keeps the contact well resolved (``contact_substeps`` fixes the
count instead). The force can jump when a contact begins (the damping term starts at D·δ̇),
and RK4 is only first order across a jump, so a tick that starts free and ends touching is
redone: the onset is found by bisection on the contact-free trajectory (to dt/2¹²), the
plant steps freely to just after it and takes the rest of the tick in substeps. The same
holds inside a contact: a substep in which another contact begins (a second bumper, the
housing behind a bumper, a foot: a new bit of the state's ``_touch_key``) is cut at that
onset by bisection, and the rest of the tick is planned again from there (not for a contact
with memory, the appendix F listing, whose force is defined per committed step). A head-on wall
impact then agrees with the solve_ivp reference to ~1e-4 in penetration, duration and
rebound speed.

Friction smoothed below a slip speed is a further, state-dependent rate: while a contact
point sticks (|v_t| ≲ v_slip) the friction's slope μ·N/v_slip on the point's effective mass
(1/m + r²/I_min) is far faster than the normal force (table 4.6 at 4.5 m/s with two bumpers
on the wall: ~1e5/s, against λ ≈ 4700/s). RK4 cannot follow a mode past |λh| ≈ 2.8, and
short of it damps the mode too little: the vertical friction on a wall then chatters
towards ±μ·N (at table 4.6, 4.5 m/s, the peak force came out 3.5 % high and the pitch rate
after the impact twice Radau's). So the substep count also covers that rate, from each
bumper's ``friction_slope_n_s_per_m`` at the tick's start (and again after an onset), to
λ·h ≤ ``friction_lambda_h`` (1.0: RK4's damping of the mode is then within 2 % of exact,
and the impact's forces within 0.02 N of Radau's); ``max_substeps`` (64) bounds it, at
λh ≈ 1.6 in the case above. Sliding contacts (|v_t| ≫ v_slip) cost nothing extra.

A drone resting on the ground with nothing changing (same command and inputs, state
unchanged by the last tick to 1e-13, memoryless contact) sleeps: the next ticks only
advance time and the battery until something changes, since they would repeat the last
one. ``simulate_reference`` runs the same dynamics through ``scipy.integrate.solve_ivp``
with a stiff method (Radau or BDF, max_step 1 ms as the thesis's ode15s) to validate the
fixed-step path.

Cost per tick measured on the development machine (one core, CPython 3.11): ≈6–7 µs in
free flight, ≈8 µs with a contact model whose obstacles are far, ≈30 µs resting on the
ground awake or in wall contact, ≈2 µs asleep on the ground.

Battery
-------
Two 550 mAh 2S Li-Po packs in parallel (§2.3.7): 1100 mAh, 2 cells. Open-circuit voltage
from state of charge by the widely published hobby Li-Po resting-voltage chart (per cell
4.20 V full, ≈3.84 V at 50 %, 3.27 V empty; e.g. blog.ampow.com/lipo-voltage-chart), so 8.4 V
full. Terminal voltage V = OCV − I·R. The load is a constant-power one (the ESCs hold the
thrust the PWM asks for, as the thesis's model assumes): P = Σ Ti^1.5 / (η·√(2ρA)) (momentum
theory for each rotor of disc area A, with one lumped efficiency η for figure of merit,
motor and ESC) plus the avionics; I solves P = (OCV − I·R)·I. η = 0.22 (figure of merit
≈ 0.45 × motor ≈ 0.55 × ESC ≈ 0.9) gives ≈ 3.5 g/W at hover (58 W, 7.2 A) and a hover of
this 0.19 kg vehicle empties the pack in about 8.4 min (the thesis: "a 5-min flight"
guaranteed). A constant η overstates the power at full throttle (≈ 350 W). Thrust does not
depend on the voltage (as in the thesis).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from dataclasses import replace as _dc_replace
from typing import Any, NamedTuple

from sim_bridge.world.environment import World
from sim_bridge.world.truth import TruthSample

__all__ = [
    "LIPO_CELL_OCV",
    "MODEL_CLASSES",
    "PLANT_INTEGRATORS",
    "PLANT_MODELS",
    "Battery",
    "ContactState",
    "Plant",
    "PlantParams",
    "ReferenceResult",
    "simulate_reference",
]

Vec3 = tuple[float, float, float]

_TWO_PI = 2.0 * math.pi

# Resting (open-circuit) voltage of one Li-Po cell at 0 %, 5 %, …, 100 % state of charge:
# the widely published hobby chart (blog.ampow.com/lipo-voltage-chart and its copies).
LIPO_CELL_OCV = (
    3.27, 3.61, 3.69, 3.71, 3.73, 3.75, 3.77, 3.79, 3.80, 3.82, 3.84,
    3.85, 3.87, 3.91, 3.95, 3.98, 4.02, 4.08, 4.11, 4.15, 4.20,
)  # fmt: skip


PLANT_MODELS = ("rigid", "thesis")
PLANT_INTEGRATORS = ("rk4", "radau", "bdf")


@dataclass(frozen=True)
class PlantParams:
    """Everything the plant needs. Vehicle values are thesis table 3.1 / appendix B; the
    rest is chosen and documented in the module docstring. Units: SI."""

    # -- vehicle (table 3.1, appendix A, B, E) ----------------------------------------------
    mass: float = 0.1913  # kg (appendix B)
    ixx: float = 4.190758e-4  # kg·m²
    iyy: float = 4.523956e-4
    izz: float = 8.304871e-4
    jr: float = 1.4844e-7  # rotor inertia, kg·m²
    arm: float = 0.08  # m: roll/pitch arm, and motor positions (±arm, ±arm, 0) (eq. 3.11)
    k_t: float = 1.589  # N per PWM ratio
    k_d: float = 0.09  # yaw drag per PWM ratio (used as N·m, eq. 3.9)
    gravity: float = 9.81  # m/s² (appendix B)
    motor_tau_s: float = 0.0  # first-order motor lag; 0 = the thesis (no lag)
    pwm_to_rad_s: float = 30000.0 * _TWO_PI / 60.0  # rotor speed per PWM ratio (appendix E)
    # -- equations ---------------------------------------------------------------------------
    model: str = "rigid"  # "rigid": Euler's equations + quaternion; "thesis": eq. 3.5's form
    integrator: str = "rk4"  # "rk4" (fixed step); "radau" or "bdf": solve_ivp per tick
    integrator_from_s: float = 0.0  # the stiff integrator from this time on (RK4 before)
    # -- aerodynamics --------------------------------------------------------------------------
    drag_n_per_mps: float = 0.0278  # linear rotor drag on the air speed ("Aerodynamic drag")
    # -- ground and landing gear ---------------------------------------------------------------
    ground: bool = True  # the plant's own ground plane with gear feet and bumper points
    ground_z_m: float = 0.0  # NED z of the ground plane
    gear_height_m: float = 0.05  # gear feet below the CoG (below the 0.04 m bumper spheres)
    bumper_radius_m: float = 0.04  # bumper spheres at the motors (§3.3.2), for the ground
    gear_stiffness_n_per_m: float = 1000.0  # per contact point
    gear_damping_ns_per_m: float = 7.0  # per contact point
    gear_friction: float = 0.5  # Coulomb μ of a gear foot or bumper on the ground
    # -- integration ---------------------------------------------------------------------------
    substep_lambda_h: float = 0.5  # target λ·h of a substep while a contact is active
    # target λ·h for the smoothed friction's rate (an overdamped mode; module docstring)
    friction_lambda_h: float = 1.0
    contact_substeps: int = 0  # fixed substep count for the contact model; 0 = automatic
    max_substeps: int = 64
    # -- battery and power (§2.3.7) -------------------------------------------------------------
    battery_capacity_mah: float = 1100.0  # two 550 mAh packs in parallel
    battery_cells: int = 2  # 2S
    battery_r_ohm: float = 0.04  # two ≈50 mΩ 2S packs in parallel + wiring
    battery_soc0: float = 1.0  # state of charge at the start
    avionics_power_w: float = 3.0  # ESP32, F411, GNSS, camera and VTX
    prop_diameter_m: float = 0.0762  # AVAN Mini 3" (§2.3.6)
    air_density_kg_m3: float = 1.225
    powertrain_efficiency: float = 0.22  # figure of merit × motor × ESC

    def __post_init__(self) -> None:
        positive = (
            "mass", "ixx", "iyy", "izz", "arm", "k_t", "gravity", "pwm_to_rad_s",
            "gear_height_m", "bumper_radius_m", "gear_stiffness_n_per_m", "substep_lambda_h",
            "friction_lambda_h",
            "battery_capacity_mah", "prop_diameter_m", "air_density_kg_m3",
            "powertrain_efficiency", "battery_cells", "max_substeps",
        )  # fmt: skip
        non_negative = (
            "jr", "k_d", "motor_tau_s", "drag_n_per_mps", "gear_damping_ns_per_m",
            "integrator_from_s",
            "gear_friction", "contact_substeps", "battery_r_ohm", "avionics_power_w",
        )  # fmt: skip
        for name in positive + non_negative:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"plant parameter {name}: expected a finite number, got {v!r}")
            if v <= 0 if name in positive else v < 0:
                kind = "positive" if name in positive else "non-negative"
                raise ValueError(f"plant parameter {name}: must be {kind}, got {v!r}")
        if self.model not in PLANT_MODELS:
            raise ValueError(
                f"plant parameter model: {self.model!r}; choose from {', '.join(PLANT_MODELS)}"
            )
        if self.integrator not in PLANT_INTEGRATORS:
            raise ValueError(
                f"plant parameter integrator: {self.integrator!r}; "
                f"choose from {', '.join(PLANT_INTEGRATORS)}"
            )
        if not 0.0 <= self.battery_soc0 <= 1.0:
            raise ValueError(f"plant parameter battery_soc0: {self.battery_soc0!r} not in [0, 1]")
        if self.powertrain_efficiency > 1.0:
            raise ValueError(
                f"plant parameter powertrain_efficiency: {self.powertrain_efficiency!r} > 1"
            )

    @classmethod
    def from_params(cls, params: Any, **overrides: Any) -> PlantParams:
        """The vehicle values (``vehicle.*``) of a ``firmware_ref.params.Params``, plus
        overrides of any field."""
        names = ("mass", "ixx", "iyy", "izz", "jr", "arm", "k_t", "k_d", "gravity")
        values = {n: float(params[f"vehicle.{n}"]) for n in names}
        values.update(overrides)
        return cls(**values)

    def replace(self, **changes: Any) -> PlantParams:
        """A copy with some fields changed."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise ValueError(f"unknown plant parameter(s): {', '.join(sorted(unknown))}")
        return _dc_replace(self, **changes)

    @property
    def hover_pwm(self) -> float:
        """PWM ratio per motor whose thrust balances gravity: m·g / (4·kT)."""
        return self.mass * self.gravity / (4.0 * self.k_t)


class Battery:
    """The flight pack: state of charge, open-circuit voltage, internal resistance.

    ``draw(power_w, dt)`` takes a constant-power load for ``dt`` seconds; ``voltage``
    (terminal, V), ``current_a``, ``soc`` (0–1) and ``mah_drawn`` describe the last draw.
    """

    __slots__ = ("capacity_mah", "cells", "current_a", "mah_drawn", "r_ohm", "soc", "voltage")

    def __init__(
        self, capacity_mah: float = 1100.0, cells: int = 2, r_ohm: float = 0.04, soc: float = 1.0
    ) -> None:
        if not capacity_mah > 0 or cells < 1 or not r_ohm >= 0 or not 0.0 <= soc <= 1.0:
            raise ValueError(
                f"battery: bad capacity {capacity_mah!r}, cells {cells!r}, "
                f"resistance {r_ohm!r} or state of charge {soc!r}"
            )
        self.capacity_mah = float(capacity_mah)
        self.cells = int(cells)
        self.r_ohm = float(r_ohm)
        self.soc = float(soc)
        self.mah_drawn = 0.0
        self.current_a = 0.0
        self.voltage = self.open_circuit_voltage()

    @classmethod
    def from_plant_params(cls, p: PlantParams) -> Battery:
        return cls(p.battery_capacity_mah, p.battery_cells, p.battery_r_ohm, p.battery_soc0)

    def open_circuit_voltage(self, soc: float | None = None) -> float:
        """Pack voltage at rest for a state of charge (the current one by default)."""
        s = self.soc if soc is None else min(max(soc, 0.0), 1.0)
        f = s * 20.0
        i = min(int(f), 19)
        lo = LIPO_CELL_OCV[i]
        return self.cells * (lo + (LIPO_CELL_OCV[i + 1] - lo) * (f - i))

    def draw(self, power_w: float, dt: float) -> None:
        """Deliver ``power_w`` for ``dt`` s: I from P = (OCV − I·R)·I (the smaller root; at
        more than the pack's maximum power OCV²/4R it delivers that, at I = OCV/2R)."""
        # open_circuit_voltage() written out (every tick)
        f = self.soc * 20.0
        i = int(f)
        if i > 19:
            i = 19
        lo = LIPO_CELL_OCV[i]
        ocv = self.cells * (lo + (LIPO_CELL_OCV[i + 1] - lo) * (f - i))
        r = self.r_ohm
        if r > 0.0:
            disc = ocv * ocv - 4.0 * r * power_w
            i = (ocv - math.sqrt(disc)) / (2.0 * r) if disc > 0.0 else ocv / (2.0 * r)
        else:
            i = power_w / ocv
        self.current_a = i
        self.voltage = ocv - i * r
        drawn = i * dt / 3.6  # mAh
        self.mah_drawn += drawn
        soc = self.soc - drawn / self.capacity_mah
        self.soc = soc if soc > 0.0 else 0.0


class ContactState(NamedTuple):
    """Contact at the plant's current state. ``in_contact``, ``force_ned`` and
    ``moment_body`` are the contact model's (obstacles); ``on_ground``, ``ground_force_ned``
    and ``ground_moment_body`` the plant's own ground; ``ground_penetration`` is the depth
    (m, > 0 below the ground) of the gear feet 1–4 and then the bumper spheres 1–4 (motor
    order); ``bumpers`` the contact model's per-bumper details while it is in contact (its
    ``contacts(...)``), else empty."""

    in_contact: bool
    force_ned: Vec3
    moment_body: Vec3
    on_ground: bool
    ground_force_ned: Vec3
    ground_moment_body: Vec3
    ground_penetration: tuple[float, ...]
    bumpers: tuple[Any, ...] = ()


_ZERO3 = (0.0, 0.0, 0.0)
_NO_CONTACT = (_ZERO3, _ZERO3, _ZERO3, _ZERO3, (0.0,) * 8)  # forces, moments, penetrations
_SLEEP_EPS = 1e-13  # largest state change of a tick (any unit) that counts as at rest


class Plant:
    """The quadcopter in the world (module docstring). ``x`` is the state list (eq. 3.4),
    ``t`` the time (s); ``step(pwm, dt)`` advances it. ``wind_ned`` (m/s),
    ``external_force_ned`` (N) and ``external_moment_body`` (N·m) are inputs held until
    changed. Without ``state`` the plant starts resting on its gear (or at the origin when
    it has no ground)."""

    def __new__(cls, params: PlantParams | None = None, *args: Any, **kwargs: Any) -> Plant:
        """``Plant(params, ...)`` builds the model ``params.model`` names: the rigid body
        (``sim_bridge.world.rigid.RigidPlant``, the default) or the thesis's eq. 3.5 form
        (this class)."""
        if cls is Plant:
            cls = MODEL_CLASSES[(params if params is not None else PlantParams()).model]
        return super().__new__(cls)

    def __init__(
        self,
        params: PlantParams | None = None,
        contact: Any = None,
        battery: Battery | None = None,
        state: Sequence[float] | None = None,
    ) -> None:
        p = params if params is not None else PlantParams()
        self.params = p
        self.contact = contact
        self.battery = battery if battery is not None else Battery.from_plant_params(p)
        if state is None:
            state = Plant.resting_on_ground(p) if p.ground else [0.0] * 12
        if len(state) != 12:
            raise ValueError(f"plant state: expected 12 values, got {len(state)}")
        self._view = None  # the rigid model's cached Euler view
        self._current = None
        self._free_key = None
        self.x = [float(v) for v in state]
        self.t = 0.0
        self.wind_ned: Vec3 = _ZERO3
        self.external_force_ned: Vec3 = _ZERO3
        self.external_moment_body: Vec3 = _ZERO3
        self._u = (0.0, 0.0, 0.0, 0.0)  # last command
        self._m = [0.0, 0.0, 0.0, 0.0]  # motor PWM ratios after the lag
        self._active = False  # some contact was active during the last step
        self._obstacle = False  # ... and it was the contact model's
        # A contact model with ``commit`` has memory unless it says it is the "equations"
        # variant (a pure function of the state, whose commit does nothing).
        commit = getattr(contact, "commit", None)
        self._memoryless = commit is None or getattr(contact, "variant", None) == "equations"
        self._commit = None if self._memoryless else commit
        self._details = getattr(contact, "contacts", None)
        self._current: tuple[Any, ...] | None = None  # cache of the read-outs at self.x
        self._free_key: list[float] | None = None  # a state known to touch nothing
        # a contact model's cheap "nothing within reach" test, if it has one
        self._may_touch = getattr(contact, "may_touch", None)
        self._contact_key = getattr(contact, "touch_key", None)
        self._end_terms: tuple[float, ...] = ()  # _u_terms of the motor state _free_rk4 ended in
        # (φ, θ, ψ, their sines and cosines) of the last state _evaluate_free saw, the float
        # objects themselves: the first RK4 stage from that state takes them
        self._trig: tuple[Any, ...] = (None,) * 9
        self._asleep = False  # resting on the ground with nothing changing (see step)
        self._sleep_key: list[Any] = []
        self.steps = 0
        self.substeps_taken = 0
        # constants of the equations
        m = p.mass
        self._c = (
            (p.iyy - p.izz) / p.ixx, p.jr / p.ixx, (p.izz - p.ixx) / p.iyy, p.jr / p.iyy,
            (p.ixx - p.iyy) / p.izz, p.arm / p.ixx, p.arm / p.iyy, 1.0 / p.izz,
            1.0 / m, p.drag_n_per_mps / m, p.gravity,
        )  # fmt: skip
        kom = p.pwm_to_rad_s
        c = self._c
        self._k = (
            p.k_t / m, c[5] * p.k_t, c[6] * p.k_t, c[7] * p.k_d, c[1] * kom, c[3] * kom,
        )  # fmt: skip
        a = p.arm
        h = p.gear_height_m
        rho = p.bumper_radius_m
        signs = ((1.0, -1.0), (1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0))  # eq. 3.11
        # contact points with the ground: (body x, y, z, extra NED depth); feet, then bumpers
        self._points = tuple((sx * a, sy * a, h, 0.0) for sx, sy in signs) + tuple(
            (sx * a, sy * a, 0.0, rho) for sx, sy in signs
        )
        self._anchors: list[tuple[float, float] | None] = [None] * 8
        self._reach = max(math.sqrt(bx * bx + by * by + bz * bz) + ez for bx, by, bz, ez in
                          self._points)  # fmt: skip
        area = math.pi * (p.prop_diameter_m / 2.0) ** 2
        # electrical power of one motor at PWM ratio 1: kT^1.5 / (η·√(2ρA))
        self._p_full = p.k_t**1.5 / (
            p.powertrain_efficiency * math.sqrt(2 * p.air_density_kg_m3 * area)
        )
        self._lambda_ground = self._ground_rate()
        self._lambda_contact = self._contact_rate(contact)
        self._setup()
        self.battery.draw(p.avionics_power_w, 0.0)

    def _setup(self) -> None:
        """A model's own constants (none for this one)."""

    # -- set-up -------------------------------------------------------------------------------

    @staticmethod
    def resting_on_ground(params: PlantParams | None = None, x: float = 0.0, y: float = 0.0,
                          yaw: float = 0.0) -> list[float]:  # fmt: skip
        """The state of the drone sitting level on its gear at (x, y), motors off: the CoG
        at gear height above the ground, less the static deflection m·g/(4k)."""
        p = params if params is not None else PlantParams()
        sag = p.mass * p.gravity / (4.0 * p.gear_stiffness_n_per_m)
        z = p.ground_z_m - p.gear_height_m + sag
        return [0.0, 0.0, 0.0, 0.0, float(yaw), 0.0, float(x), 0.0, float(y), 0.0, z, 0.0]

    def _ground_rate(self) -> float:
        """Fastest rate (1/s) of the drone on its gear: the fastest root of I·s² + c·s + k
        of each mode, vertical and tangential translation (4 points, mass m), roll and pitch
        (feet at ±arm, plus the tangential springs at gear height) and yaw (tangential springs
        at the arm radius)."""
        p = self.params
        k, c = p.gear_stiffness_n_per_m, p.gear_damping_ns_per_m
        a2, h2 = p.arm**2, p.gear_height_m**2
        modes = (
            (4 * k, 4 * c, p.mass),
            (4 * k * (a2 + h2), 4 * c * (a2 + h2), p.ixx),
            (4 * k * (a2 + h2), 4 * c * (a2 + h2), p.iyy),
            (8 * k * a2, 8 * c * a2, p.izz),
        )
        return max(_mode_rate(kk, cc, i) for kk, cc, i in modes)

    def _contact_rate(self, contact: Any) -> float:
        """Fastest rate (1/s) of the contact model, an upper bound from its parameters
        (``params`` with K, D, n, bumper_radius, on the model and on each obstacle that has
        its own): the fastest root of I·s² + c·s + k with four bumpers at once, stiffness
        n·K·δ^(n−1) at δ = the bumper radius and damping D each, on the smallest effective
        mass min(m, I_min/r²), r = arm·√2 + radius."""
        if contact is None:
            return 0.0
        p = self.params
        sets = [getattr(contact, "params", None), getattr(contact, "housing_params", None)]
        sets += [getattr(ob, "params", None) for ob in getattr(contact, "obstacles", ()) or ()]
        rate = 0.0
        for cp in sets:
            try:
                k, d, n, rho = (float(getattr(cp, a)) for a in ("K", "D", "n", "bumper_radius"))
            except (AttributeError, TypeError, ValueError):
                continue
            r = p.arm * math.sqrt(2.0) + rho
            w = max(1.0 / p.mass, r * r / min(p.ixx, p.iyy, p.izz))
            k_eff = n * k * rho ** (n - 1.0) if n > 0 else k
            rate = max(rate, _mode_rate(4.0 * k_eff, 4.0 * d, 1.0 / w))
        return rate if rate > 0.0 else 8.0 * p.substep_lambda_h / 1e-3  # unknown: 8 per ms

    def substeps(self, dt: float, obstacle: bool = True, state: Any = None) -> int:
        """Substeps of a tick of ``dt`` s from ``state`` (the current one by default) while a
        contact is active (module docstring)."""
        p = self.params
        lam = self._lambda_ground if p.ground else 0.0
        n_friction = 0
        if obstacle and self.contact is not None:
            if p.contact_substeps:
                return max(p.contact_substeps, math.ceil(dt * lam / p.substep_lambda_h), 1)
            lam = max(lam, self._lambda_contact)
            n_friction = math.ceil(dt * self._friction_rate(state) / p.friction_lambda_h)
        n = max(math.ceil(dt * lam / p.substep_lambda_h), n_friction)
        return min(max(n, 1), p.max_substeps)

    def _friction_rate(self, state: Any = None) -> float:
        """Rate (1/s) of the contact model's smoothed friction at ``state``, an upper
        bound: Σ over the touching bumpers of its slope (``friction_slope_n_s_per_m``) over
        the contact point's effective mass, 1/m + r²/I_min with r its lever from the CoG."""
        if self._details is None:
            return 0.0
        pos, vel, rows, w = self._pose(self._state() if state is None else state)
        p = self.params
        inv_m, inv_i = 1.0 / p.mass, 1.0 / min(p.ixx, p.iyy, p.izz)
        rate = 0.0
        for b in self._details(pos, vel, rows, w):
            slope = getattr(b, "friction_slope_n_s_per_m", 0.0)
            if slope > 0.0:
                lx, ly, lz = (b.point_ned[0] - pos[0], b.point_ned[1] - pos[1],
                              b.point_ned[2] - pos[2])  # fmt: skip
                rate += slope * (inv_m + (lx * lx + ly * ly + lz * lz) * inv_i)
        return rate

    # -- stepping ----------------------------------------------------------------------------

    @staticmethod
    def _check_command(pwm: Sequence[float], dt: float) -> tuple[float, float, float, float]:
        """The command as four floats, checked (PWM ratios in [0, 1], dt > 0)."""
        u1, u2, u3, u4 = pwm
        if not (0.0 <= u1 <= 1.0 and 0.0 <= u2 <= 1.0 and 0.0 <= u3 <= 1.0 and 0.0 <= u4 <= 1.0):
            raise ValueError(f"motor PWM ratios must be in [0, 1], got {tuple(pwm)!r}")
        if not dt > 0.0:
            raise ValueError(f"time step must be positive, got {dt!r}")
        if type(u1) is float and type(u2) is float and type(u3) is float and type(u4) is float:
            return (u1, u2, u3, u4)  # float() of each would return it
        return (float(u1), float(u2), float(u3), float(u4))

    def step(self, pwm: Sequence[float], dt: float) -> None:
        """Advance ``dt`` seconds with the four motor PWM ratios (each in [0, 1]) held."""
        u = self._check_command(pwm, dt)
        if self._asleep:
            if u == self._u and self._sleep_key == [
                self.x,
                self.wind_ned,
                self.external_force_ned,
                self.external_moment_body,
            ]:
                self.t += dt
                self.steps += 1
                self.battery.draw(self._power(), dt)
                return
            self._asleep = False
        self._current = None
        self._free_key = None
        x0 = self.x
        if self.params.integrator != "rk4" and self.t >= self.params.integrator_from_s:
            self._step_ivp(u, dt)
        elif self._active:
            self._advance_contact(u, dt, self.substeps(dt, self._obstacle))
        else:
            x1, m1 = self._free_rk4(x0, self._m, u, dt)
            p = self.params
            # _touching's and _accept_free's common case (in the air, no contact model, no
            # memory to commit) without the calls
            if (p.ground and x1[10] + self._reach > p.ground_z_m) or self.contact is not None:
                touching = self._touching(x1)
            else:
                touching = False
            if touching:
                self._enter_contact(u, dt)
            elif self._commit is not None:
                self._accept_free(x1, m1, dt)
                self._free_key = list(x1)
            else:
                self.x = x1
                self._m = m1
                self.t += dt
                self._active = False
                self.substeps_taken += 1
                self._free_key = list(x1)
        if self._active and (self._memoryless or not self._obstacle):
            # at rest on the ground, nothing changing: the next ticks would repeat this one
            x1 = self.x
            if max(abs(a - b) for a, b in zip(x0, x1, strict=True)) < _SLEEP_EPS:
                self._asleep = True
                self._sleep_key = [
                    list(x1),
                    self.wind_ned,
                    self.external_force_ned,
                    self.external_moment_body,
                ]
        self._u = u
        self.steps += 1
        mm = self._m  # _power() written out
        power = self.params.avionics_power_w + self._p_full * (
            mm[0] ** 1.5 + mm[1] ** 1.5 + mm[2] ** 1.5 + mm[3] ** 1.5
        )
        self.battery.draw(power, dt)

    def _power(self) -> float:
        """Electrical power drawn from the battery (W) at the motors' current PWM."""
        mm = self._m
        return self.params.avionics_power_w + self._p_full * (
            mm[0] ** 1.5 + mm[1] ** 1.5 + mm[2] ** 1.5 + mm[3] ** 1.5
        )

    def _motor_inputs(self, u: tuple[float, ...], m0: list[float], h: float):
        """U1/m, the three angular input accelerations and the two gyroscopic coefficients
        at the start, middle and end of a (sub)step, and the motor state at its end."""
        p = self.params
        tau = p.motor_tau_s
        if tau > 0.0:
            e_half = math.exp(-0.5 * h / tau)
            e_full = e_half * e_half
            mid = [ui + (mi - ui) * e_half for ui, mi in zip(u, m0, strict=True)]
            end = [ui + (mi - ui) * e_full for ui, mi in zip(u, m0, strict=True)]
            return self._u_terms(m0), self._u_terms(mid), self._u_terms(end), end
        terms = self._u_terms(u)
        return terms, terms, terms, list(u)

    def _u_terms(self, m: Sequence[float]) -> tuple[float, float, float, float, float, float]:
        """U1/m, b1·U2, b2·U3, b3·U4, a2·Ωr and a4·Ωr for motor PWM ratios ``m`` (Ωr signed:
        eq. 3.8 without |·|)."""
        m1, m2, m3, m4 = m
        k1, k2, k3, k4, k5, k6 = self._k
        yaw = m1 - m2 + m3 - m4
        return (
            k1 * (m1 + m2 + m3 + m4),
            k2 * (m1 - m2 - m3 + m4),
            k3 * (m1 + m2 - m3 - m4),
            k4 * yaw,
            k5 * yaw,
            k6 * yaw,
        )

    def _free_rk4(
        self, x: list[float], m0: list[float], u: tuple[float, ...], dt: float
    ) -> tuple[list[float], list[float]]:
        """One RK4 step of ``dt`` from state ``x`` and motor state ``m0`` without ground or
        contact forces: the end state and motor state."""
        mb = self.external_moment_body
        if mb[0] != 0.0 or mb[1] != 0.0 or mb[2] != 0.0:
            return self._free_rk4_moment(x, m0, u, dt)
        # _free_rk4_moment's stages written out (no calls: at 1 kHz per drone they cost more
        # than the arithmetic), the same expressions in the same order, so the same bits
        p = self.params
        if p.motor_tau_s > 0.0:
            s1, s2, s4, m_end = self._motor_inputs(u, m0, dt)
        else:
            s1 = s2 = s4 = self._u_terms(u)
            m_end = list(u)
        t1, kphi1, kth1, kpsi1, g21, g41 = s1
        t2, kphi2, kth2, kpsi2, g22, g42 = s2
        t4, kphi4, kth4, kpsi4, g24, g44 = s4
        c = self._c
        a1, a3, a5, im, cdm, g = c[0], c[2], c[4], c[8], c[9], c[10]
        fx, fy, fz = self.external_force_ned
        wx, wy, wz = self.wind_ned
        drag = p.drag_n_per_mps
        ax0 = (fx + drag * wx) * im
        ay0 = (fy + drag * wy) * im
        az0 = g + (fz + drag * wz) * im
        sin, cos = math.sin, math.cos
        ph, dph, th, dth, ps, dps, X, vx, Y, vy, Z, vz = x
        h = dt
        hh = 0.5 * h
        q4 = 0.25 * h * h
        q2 = 2.0 * q4
        # A
        trig = self._trig
        if trig[0] is ph and trig[1] is th and trig[2] is ps:  # the read-outs' at this state
            _, _, _, sphi, cphi, sth, cth, spsi, cpsi = trig
        else:
            sphi, cphi = sin(ph), cos(ph)
            sth, cth = sin(th), cos(th)
            spsi, cpsi = sin(ps), cos(ps)
        cs = cphi * sth
        A0 = a1 * dth * dps + g21 * dth + kphi1
        A1 = a3 * dph * dps - g41 * dph + kth1
        A2 = a5 * dph * dth + kpsi1
        A3 = ax0 - t1 * (cs * cpsi + sphi * spsi) - cdm * vx
        A4 = ay0 - t1 * (cs * spsi - sphi * cpsi) - cdm * vy
        A5 = az0 - t1 * cphi * cth - cdm * vz
        # B
        phb, thb, psb = ph + hh * dph, th + hh * dth, ps + hh * dps
        dphb, dthb, dpsb = dph + hh * A0, dth + hh * A1, dps + hh * A2
        sphi, cphi = sin(phb), cos(phb)
        sth, cth = sin(thb), cos(thb)
        spsi, cpsi = sin(psb), cos(psb)
        cs = cphi * sth
        B0 = a1 * dthb * dpsb + g22 * dthb + kphi2
        B1 = a3 * dphb * dpsb - g42 * dphb + kth2
        B2 = a5 * dphb * dthb + kpsi2
        B3 = ax0 - t2 * (cs * cpsi + sphi * spsi) - cdm * (vx + hh * A3)
        B4 = ay0 - t2 * (cs * spsi - sphi * cpsi) - cdm * (vy + hh * A4)
        B5 = az0 - t2 * cphi * cth - cdm * (vz + hh * A5)
        # C
        phc, thc, psc = phb + q4 * A0, thb + q4 * A1, psb + q4 * A2
        dphc, dthc, dpsc = dph + hh * B0, dth + hh * B1, dps + hh * B2
        sphi, cphi = sin(phc), cos(phc)
        sth, cth = sin(thc), cos(thc)
        spsi, cpsi = sin(psc), cos(psc)
        cs = cphi * sth
        C0 = a1 * dthc * dpsc + g22 * dthc + kphi2
        C1 = a3 * dphc * dpsc - g42 * dphc + kth2
        C2 = a5 * dphc * dthc + kpsi2
        C3 = ax0 - t2 * (cs * cpsi + sphi * spsi) - cdm * (vx + hh * B3)
        C4 = ay0 - t2 * (cs * spsi - sphi * cpsi) - cdm * (vy + hh * B4)
        C5 = az0 - t2 * cphi * cth - cdm * (vz + hh * B5)
        # D
        ph1, th1, ps1 = ph + h * dph, th + h * dth, ps + h * dps  # the end state's too
        phd, thd, psd = ph1 + q2 * B0, th1 + q2 * B1, ps1 + q2 * B2
        dphd, dthd, dpsd = dph + h * C0, dth + h * C1, dps + h * C2
        sphi, cphi = sin(phd), cos(phd)
        sth, cth = sin(thd), cos(thd)
        spsi, cpsi = sin(psd), cos(psd)
        cs = cphi * sth
        D0 = a1 * dthd * dpsd + g24 * dthd + kphi4
        D1 = a3 * dphd * dpsd - g44 * dphd + kth4
        D2 = a5 * dphd * dthd + kpsi4
        D3 = ax0 - t4 * (cs * cpsi + sphi * spsi) - cdm * (vx + h * C3)
        D4 = ay0 - t4 * (cs * spsi - sphi * cpsi) - cdm * (vy + h * C4)
        D5 = az0 - t4 * cphi * cth - cdm * (vz + h * C5)
        q6 = h * h / 6.0
        h6 = h / 6.0
        x1 = [
            ph1 + q6 * (A0 + B0 + C0),
            dph + h6 * (A0 + 2.0 * (B0 + C0) + D0),
            th1 + q6 * (A1 + B1 + C1),
            dth + h6 * (A1 + 2.0 * (B1 + C1) + D1),
            ps1 + q6 * (A2 + B2 + C2),
            dps + h6 * (A2 + 2.0 * (B2 + C2) + D2),
            X + h * vx + q6 * (A3 + B3 + C3),
            vx + h6 * (A3 + 2.0 * (B3 + C3) + D3),
            Y + h * vy + q6 * (A4 + B4 + C4),
            vy + h6 * (A4 + 2.0 * (B4 + C4) + D4),
            Z + h * vz + q6 * (A5 + B5 + C5),
            vz + h6 * (A5 + 2.0 * (B5 + C5) + D5),
        ]
        self._end_terms = s4  # the input terms at m_end, for the read-outs at x1
        return x1, m_end

    def _free_rk4_moment(
        self, x: list[float], m0: list[float], u: tuple[float, ...], dt: float
    ) -> tuple[list[float], list[float]]:
        """``_free_rk4`` with an external moment on the body."""
        s1, s2, s4, m_end = self._motor_inputs(u, m0, dt)
        a1, _, a3, _, a5, _, _, _, _, cdm, g = self._c
        fx, fy, fz = self.external_force_ned
        wx, wy, wz = self.wind_ned
        im = self._c[8]
        drag = self.params.drag_n_per_mps
        ax0 = (fx + drag * wx) * im
        ay0 = (fy + drag * wy) * im
        az0 = g + (fz + drag * wz) * im
        sin, cos = math.sin, math.cos
        mb = self.external_moment_body
        moment = mb[0] != 0.0 or mb[1] != 0.0 or mb[2] != 0.0
        p = self.params
        amx, amy, amz = mb[0] / p.ixx, mb[1] / p.iyy, mb[2] / p.izz

        def acc(s, phi, dphi, th, dth, psi, dpsi, vx, vy, vz):
            t, kphi, kth, kpsi, g2, g4 = s
            sphi, cphi = sin(phi), cos(phi)
            sth, cth = sin(th), cos(th)
            spsi, cpsi = sin(psi), cos(psi)
            cs = cphi * sth
            if moment:
                e, f, h = _euler_accel(amx, amy, amz, sphi, cphi, sth, cth)
                kphi, kth, kpsi = kphi + e, kth + f, kpsi + h
            return (
                a1 * dth * dpsi + g2 * dth + kphi,
                a3 * dphi * dpsi - g4 * dphi + kth,
                a5 * dphi * dth + kpsi,
                ax0 - t * (cs * cpsi + sphi * spsi) - cdm * vx,
                ay0 - t * (cs * spsi - sphi * cpsi) - cdm * vy,
                az0 - t * cphi * cth - cdm * vz,
            )

        ph, dph, th, dth, ps, dps, X, vx, Y, vy, Z, vz = x
        h = dt
        hh = 0.5 * h
        q4 = 0.25 * h * h
        A = acc(s1, ph, dph, th, dth, ps, dps, vx, vy, vz)
        B = acc(
            s2, ph + hh * dph, dph + hh * A[0], th + hh * dth, dth + hh * A[1],
            ps + hh * dps, dps + hh * A[2], vx + hh * A[3], vy + hh * A[4], vz + hh * A[5],
        )  # fmt: skip
        C = acc(
            s2, ph + hh * dph + q4 * A[0], dph + hh * B[0], th + hh * dth + q4 * A[1],
            dth + hh * B[1], ps + hh * dps + q4 * A[2], dps + hh * B[2],
            vx + hh * B[3], vy + hh * B[4], vz + hh * B[5],
        )  # fmt: skip
        q2 = 2.0 * q4
        D = acc(
            s4, ph + h * dph + q2 * B[0], dph + h * C[0], th + h * dth + q2 * B[1],
            dth + h * C[1], ps + h * dps + q2 * B[2], dps + h * C[2],
            vx + h * C[3], vy + h * C[4], vz + h * C[5],
        )  # fmt: skip
        q6 = h * h / 6.0
        h6 = h / 6.0
        x1 = [
            ph + h * dph + q6 * (A[0] + B[0] + C[0]),
            dph + h6 * (A[0] + 2.0 * (B[0] + C[0]) + D[0]),
            th + h * dth + q6 * (A[1] + B[1] + C[1]),
            dth + h6 * (A[1] + 2.0 * (B[1] + C[1]) + D[1]),
            ps + h * dps + q6 * (A[2] + B[2] + C[2]),
            dps + h6 * (A[2] + 2.0 * (B[2] + C[2]) + D[2]),
            X + h * vx + q6 * (A[3] + B[3] + C[3]),
            vx + h6 * (A[3] + 2.0 * (B[3] + C[3]) + D[3]),
            Y + h * vy + q6 * (A[4] + B[4] + C[4]),
            vy + h6 * (A[4] + 2.0 * (B[4] + C[4]) + D[4]),
            Z + h * vz + q6 * (A[5] + B[5] + C[5]),
            vz + h6 * (A[5] + 2.0 * (B[5] + C[5]) + D[5]),
        ]
        self._end_terms = s4  # the input terms at m_end, for the read-outs at x1
        return x1, m_end

    def _touching(self, x: Sequence[float]) -> bool:
        """Whether any ground point or the contact model touches at state ``x``."""
        p = self.params
        if p.ground and x[10] + self._reach > p.ground_z_m:
            sphi, cphi = math.sin(x[0]), math.cos(x[0])
            sth, cth = math.sin(x[2]), math.cos(x[2])
            r20, r21, r22 = -sth, sphi * cth, cphi * cth
            depth0 = x[10] - p.ground_z_m
            for bx, by, bz, ez in self._points:
                if depth0 + r20 * bx + r21 * by + r22 * bz + ez > 0.0:
                    return True
        contact = self.contact
        if contact is not None and (self._may_touch is None or self._may_touch(x[6], x[8], x[10])):
            r, w = _rotation_and_rates(x)
            return contact.wrench((x[6], x[8], x[10]), (x[7], x[9], x[11]), r, w)[2]
        return False

    def _accept_free(self, x1: list[float], m1: list[float], dt: float) -> None:
        """Take a contact-free step's result."""
        if self._commit is not None:
            r, w = _rotation_and_rates(x1)
            self._commit(dt, (x1[6], x1[8], x1[10]), (x1[7], x1[9], x1[11]), r, w)
        self.x = x1
        self._m = m1
        self.t += dt
        self._active = False
        self.substeps_taken += 1

    def _enter_contact(self, u: tuple[float, ...], dt: float) -> None:
        """A tick that starts free and ends touching: find when the touch begins (bisection
        on the contact-free trajectory, to dt/2^12), step freely to just after it, then
        take the rest of the tick in contact substeps. The forces can jump at the onset
        (the damping term of a contact starts at D·δ̇), which RK4 only resolves if no step
        straddles it."""
        x0, m0, t0 = self._state(), self._m, self.t
        lo, hi = 0.0, 1.0  # free at lo, touching at hi
        for _ in range(12):
            mid = 0.5 * (lo + hi)
            if self._touching(self._free_rk4(x0, m0, u, mid * dt)[0]):
                hi = mid
            else:
                lo = mid
        # step to just after the onset: the first contact substep's first RK4 stage then sees
        # the contact force (the free part misses at most dt/2^12 of contact)
        x1, m1 = self._free_rk4(x0, m0, u, hi * dt)
        self._accept_free(x1, m1, hi * dt)
        rest = dt - hi * dt
        if rest <= 0.0:
            self._active = True
            self._obstacle = True
            return
        self._advance_contact(u, rest, self.substeps(rest, True))
        self.t = t0 + dt

    def _advance_contact(self, u: tuple[float, ...], dt: float, n: int) -> None:
        """``n`` RK4 substeps of dt/n with every force evaluated. A substep in which a
        contact begins (a bit of ``_touch_key`` appears: a second bumper, the housing, a
        foot) is cut at the onset, found by bisection to its length/2^12, as
        ``_enter_contact`` cuts the tick (the force can jump there, and RK4 is only first
        order across a jump); the rest of the tick is then planned again from that state.
        Not for a contact model with memory (``commit``)."""
        y = self._state()
        m = self._m
        substep = self._contact_rk4
        # a contact with memory (the appendix F listing) defines its force per committed
        # step, by finite differences: cutting its steps would change the model, not resolve it
        touch_key = self._touch_key if self._commit is None else _no_key
        key = touch_key(y)
        any_active = obstacle = False
        pieces = onsets = 0
        left, h = dt, dt / n
        while n > 0:
            part = h if n > 1 else left
            y1, m1, obs, gnd = substep(u, y, m, part)
            key1 = touch_key(y1)
            if key1 & ~key and onsets < _MAX_ONSETS:
                onsets += 1
                lo, hi = 0.0, 1.0  # the new contact is off at lo, on at hi
                for _ in range(12):
                    mid = 0.5 * (lo + hi)
                    if touch_key(substep(u, y, m, mid * part)[0]) & ~key:
                        hi = mid
                    else:
                        lo = mid
                if hi < 1.0:
                    part *= hi
                    y1, m1, obs, gnd = substep(u, y, m, part)
                    key1 = touch_key(y1)
                    n = self.substeps(left - part, True, y1) + 1  # replanned, this piece too
                    h = (left - part) / (n - 1)
            any_active = any_active or obs or gnd
            obstacle = obstacle or obs
            self._after_substep(y1, part)
            pieces += 1
            y, m, key = y1, m1, key1
            left -= part
            n -= 1
        self._put_state(y)
        self._m = m
        self.t += dt
        self._active = any_active
        self._obstacle = obstacle
        self.substeps_taken += pieces

    def _put_state(self, x: list[float]) -> None:
        """Replace the model's state with ``x`` (``_state``'s layout)."""
        self.x = x

    def _pose(self, x: Sequence[float]) -> tuple[Vec3, Vec3, Any, Vec3]:
        """Position, velocity (NED), R's rows and the body rates of state ``x``."""
        rows, w = _rotation_and_rates(x)
        return (x[6], x[8], x[10]), (x[7], x[9], x[11]), rows, w

    def _touch_key(self, x: Sequence[float]) -> int:
        """Which contacts touch at state ``x``, as bits: one per ground point, then
        ``ContactModel.touch_key``'s (none for a contact model without it)."""
        (X, Y, Z), _, rows, _ = self._pose(x)
        p = self.params
        key = 0
        if p.ground and Z + self._reach > p.ground_z_m:
            r20, r21, r22 = rows[2]
            depth0 = Z - p.ground_z_m
            for i, (bx, by, bz, ez) in enumerate(self._points):
                if depth0 + r20 * bx + r21 * by + r22 * bz + ez > 0.0:
                    key |= 1 << i
        if self._contact_key is not None:
            key |= self._contact_key((X, Y, Z), rows) << len(self._points)
        return key

    def _contact_rk4(self, u: tuple[float, ...], x: list[float], m: list[float], h: float):
        """One RK4 step of ``h`` with every force evaluated: the end state, the motor state
        and whether the contact model and the ground acted."""
        hh = 0.5 * h
        q4 = 0.25 * h * h
        q2 = 0.5 * h * h
        q6 = h * h / 6.0
        h6 = h / 6.0
        ev = self._evaluate
        s1, s2, s4, m_end = self._motor_inputs(u, m, h)
        ph, dph, th, dth, ps, dps, X, vx, Y, vy, Z, vz = x
        A = ev(s1, x)
        B = ev(s2, (
            ph + hh * dph, dph + hh * A[0], th + hh * dth, dth + hh * A[1],
            ps + hh * dps, dps + hh * A[2], X + hh * vx, vx + hh * A[3],
            Y + hh * vy, vy + hh * A[4], Z + hh * vz, vz + hh * A[5],
        ))  # fmt: skip
        C = ev(s2, (
            ph + hh * dph + q4 * A[0], dph + hh * B[0], th + hh * dth + q4 * A[1],
            dth + hh * B[1], ps + hh * dps + q4 * A[2], dps + hh * B[2],
            X + hh * vx + q4 * A[3], vx + hh * B[3], Y + hh * vy + q4 * A[4],
            vy + hh * B[4], Z + hh * vz + q4 * A[5], vz + hh * B[5],
        ))  # fmt: skip
        D = ev(s4, (
            ph + h * dph + q2 * B[0], dph + h * C[0], th + h * dth + q2 * B[1],
            dth + h * C[1], ps + h * dps + q2 * B[2], dps + h * C[2],
            X + h * vx + q2 * B[3], vx + h * C[3], Y + h * vy + q2 * B[4],
            vy + h * C[4], Z + h * vz + q2 * B[5], vz + h * C[5],
        ))  # fmt: skip
        x1 = [
            ph + h * dph + q6 * (A[0] + B[0] + C[0]),
            dph + h6 * (A[0] + 2.0 * (B[0] + C[0]) + D[0]),
            th + h * dth + q6 * (A[1] + B[1] + C[1]),
            dth + h6 * (A[1] + 2.0 * (B[1] + C[1]) + D[1]),
            ps + h * dps + q6 * (A[2] + B[2] + C[2]),
            dps + h6 * (A[2] + 2.0 * (B[2] + C[2]) + D[2]),
            X + h * vx + q6 * (A[3] + B[3] + C[3]),
            vx + h6 * (A[3] + 2.0 * (B[3] + C[3]) + D[3]),
            Y + h * vy + q6 * (A[4] + B[4] + C[4]),
            vy + h6 * (A[4] + 2.0 * (B[4] + C[4]) + D[4]),
            Z + h * vz + q6 * (A[5] + B[5] + C[5]),
            vz + h6 * (A[5] + 2.0 * (B[5] + C[5]) + D[5]),
        ]
        return x1, m_end, A[6] or B[6] or C[6] or D[6], A[7] or B[7] or C[7] or D[7]

    def _after_substep(self, x: Sequence[float], h: float) -> None:
        """Move the ground anchors and commit the contact model's memory at an accepted
        (sub)step's end state."""
        if self.params.ground and x[10] + self._reach > self.params.ground_z_m:
            self._update_anchors(x)
        if self._commit is not None:
            r, w = _rotation_and_rates(x)
            self._commit(h, (x[6], x[8], x[10]), (x[7], x[9], x[11]), r, w)

    def _wrench(
        self,
        X: float,
        Y: float,
        Z: float,
        vx: float,
        vy: float,
        vz: float,
        r: tuple[float, ...],
        wp: float,
        wq: float,
        wr: float,
        details: bool,
    ):
        """Force (NED, N) and moment (body, N·m) of the external inputs, the contact model
        and the ground on a body at (X, Y, Z) moving at (vx, vy, vz) with rotation ``r``
        (R's nine entries row by row) and body rates (wp, wq, wr); whether the contact model
        and the ground act; and (contact force, moment, ground force, moment, ground
        penetrations) when ``details`` (else all zero). Either model's equations use it."""
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
        p = self.params
        fx, fy, fz = self.external_force_ned
        mx, my, mz = self.external_moment_body
        obs = gnd = False
        fc = mc = fg = mg = _ZERO3
        pens: tuple[float, ...] = (0.0,) * 8
        if self.contact is not None:
            rot = ((r00, r01, r02), (r10, r11, r12), (r20, r21, r22))
            f, mom, obs = self.contact.wrench((X, Y, Z), (vx, vy, vz), rot, (wp, wq, wr))
            if obs:
                fx += f[0]
                fy += f[1]
                fz += f[2]
                mx += mom[0]
                my += mom[1]
                mz += mom[2]
                fc, mc = (f[0], f[1], f[2]), (mom[0], mom[1], mom[2])
        if p.ground and Z + self._reach > p.ground_z_m:
            gz = p.ground_z_m
            k, c, mu = p.gear_stiffness_n_per_m, p.gear_damping_ns_per_m, p.gear_friction
            # angular velocity in NED
            ox = r00 * wp + r01 * wq + r02 * wr
            oy = r10 * wp + r11 * wq + r12 * wr
            oz = r20 * wp + r21 * wq + r22 * wr
            gfx = gfy = gfz = gmx = gmy = gmz = 0.0
            anchors = self._anchors
            plist = [] if details else None
            for i, (bx, by, bz, ez) in enumerate(self._points):
                rz = r20 * bx + r21 * by + r22 * bz + ez
                depth = Z + rz - gz
                if plist is not None:
                    plist.append(depth if depth > 0.0 else 0.0)
                if depth <= 0.0:
                    continue
                gnd = True
                rx = r00 * bx + r01 * by + r02 * bz
                ry = r10 * bx + r11 * by + r12 * bz
                pvx = vx + oy * rz - oz * ry
                pvy = vy + oz * rx - ox * rz
                pvz = vz + ox * ry - oy * rx
                n = k * depth + c * pvz
                if n < 0.0:
                    n = 0.0
                anchor = anchors[i]
                if anchor is None:
                    tx, ty = -c * pvx, -c * pvy
                else:
                    tx = -k * (X + rx - anchor[0]) - c * pvx
                    ty = -k * (Y + ry - anchor[1]) - c * pvy
                tmag = math.hypot(tx, ty)
                lim = mu * n
                if tmag > lim:
                    sc = lim / tmag
                    tx *= sc
                    ty *= sc
                tz = -n
                gfx += tx
                gfy += ty
                gfz += tz
                gmx += ry * tz - rz * ty
                gmy += rz * tx - rx * tz
                gmz += rx * ty - ry * tx
            if gnd:
                fx += gfx
                fy += gfy
                fz += gfz
                # the moment into the body frame: Rᵀ·M
                bmx = r00 * gmx + r10 * gmy + r20 * gmz
                bmy = r01 * gmx + r11 * gmy + r21 * gmz
                bmz = r02 * gmx + r12 * gmy + r22 * gmz
                mx += bmx
                my += bmy
                mz += bmz
                fg, mg = (gfx, gfy, gfz), (bmx, bmy, bmz)
            if plist is not None:
                pens = tuple(plist)
        return fx, fy, fz, mx, my, mz, obs, gnd, (fc, mc, fg, mg, pens)

    def _evaluate(self, s: tuple[float, ...], x: Sequence[float], details: bool = False):
        """Accelerations (φ̈, θ̈, ψ̈, Ẍ, Ÿ, Z̈) at state ``x`` with input terms ``s``, and
        whether the contact model and the ground are active; with ``details`` also the
        forces and moments of both and the ground penetrations."""
        ph, dph, th, dth, ps, dps, X, vx, Y, vy, Z, vz = x
        a1, _, a3, _, a5, _, _, _, im, _, g = self._c
        t, kphi, kth, kpsi, g2, g4 = s
        p = self.params
        sphi, cphi = math.sin(ph), math.cos(ph)
        sth, cth = math.sin(th), math.cos(th)
        spsi, cpsi = math.sin(ps), math.cos(ps)
        r00, r01, r02 = cth * cpsi, sphi * sth * cpsi - cphi * spsi, cphi * sth * cpsi + sphi * spsi
        r10, r11, r12 = cth * spsi, sphi * sth * spsi + cphi * cpsi, cphi * sth * spsi - sphi * cpsi
        r20, r21, r22 = -sth, sphi * cth, cphi * cth
        need_rates = self.contact is not None or (p.ground and Z + self._reach > p.ground_z_m)
        if need_rates:
            wp = dph - sth * dps  # body rates from the Euler rates
            wq = cphi * dth + sphi * cth * dps
            wr = -sphi * dth + cphi * cth * dps
        else:
            wp = wq = wr = 0.0
        fx, fy, fz, mx, my, mz, obs, gnd, info = self._wrench(
            X,
            Y,
            Z,
            vx,
            vy,
            vz,
            (r00, r01, r02, r10, r11, r12, r20, r21, r22),
            wp,
            wq,
            wr,
            details,
        )
        wx, wy, wz = self.wind_ned
        if mx != 0.0 or my != 0.0 or mz != 0.0:
            e, f, h = _euler_accel(mx / p.ixx, my / p.iyy, mz / p.izz, sphi, cphi, sth, cth)
            kphi, kth, kpsi = kphi + e, kth + f, kpsi + h
        acc = (
            a1 * dth * dps + g2 * dth + kphi,
            a3 * dph * dps - g4 * dph + kth,
            a5 * dph * dth + kpsi,
            -t * r02 + (fx - p.drag_n_per_mps * (vx - wx)) * im,
            -t * r12 + (fy - p.drag_n_per_mps * (vy - wy)) * im,
            g - t * r22 + (fz - p.drag_n_per_mps * (vz - wz)) * im,
            obs,
            gnd,
        )
        if details:
            return acc, info
        return acc

    def _evaluate_free(self, s: tuple[float, ...], x: Sequence[float]):
        """``_evaluate`` at a state where nothing touches (the same expressions, so the same
        bits), with R's rows and the body rates from the same sines and cosines."""
        ph, dph, th, dth, ps, dps, _, vx, _, vy, _, vz = x
        a1, _, a3, _, a5, _, _, _, im, _, g = self._c
        t, kphi, kth, kpsi, g2, g4 = s
        p = self.params
        sphi, cphi = math.sin(ph), math.cos(ph)
        sth, cth = math.sin(th), math.cos(th)
        spsi, cpsi = math.sin(ps), math.cos(ps)
        self._trig = (ph, th, ps, sphi, cphi, sth, cth, spsi, cpsi)  # for the next _free_rk4
        r02 = cphi * sth * cpsi + sphi * spsi
        r12 = cphi * sth * spsi - sphi * cpsi
        r22 = cphi * cth
        rot = (
            (cth * cpsi, sphi * sth * cpsi - cphi * spsi, r02),
            (cth * spsi, sphi * sth * spsi + cphi * cpsi, r12),
            (-sth, sphi * cth, r22),
        )
        rates = (dph - sth * dps, cphi * dth + sphi * cth * dps, -sphi * dth + cphi * cth * dps)
        fx, fy, fz = self.external_force_ned
        mx, my, mz = self.external_moment_body
        wx, wy, wz = self.wind_ned
        if mx != 0.0 or my != 0.0 or mz != 0.0:
            e, f, h = _euler_accel(mx / p.ixx, my / p.iyy, mz / p.izz, sphi, cphi, sth, cth)
            kphi, kth, kpsi = kphi + e, kth + f, kpsi + h
        drag = p.drag_n_per_mps
        acc = (
            a1 * dth * dps + g2 * dth + kphi,
            a3 * dph * dps - g4 * dph + kth,
            a5 * dph * dth + kpsi,
            -t * r02 + (fx - drag * (vx - wx)) * im,
            -t * r12 + (fy - drag * (vy - wy)) * im,
            g - t * r22 + (fz - drag * (vz - wz)) * im,
            False,
            False,
        )
        return acc, rot, rates

    def _update_anchors(self, x: Sequence[float]) -> None:
        r, rates = _rotation_and_rates(x)
        self._move_anchors(x[6], x[8], x[10], x[11], r, rates)

    def _move_anchors(self, X: float, Y: float, Z: float, vz: float,
                      r: tuple[tuple[float, ...], ...], rates: Vec3) -> None:  # fmt: skip
        """Move the ground's friction anchors to an accepted state (module docstring)."""
        p = self.params
        wp, wq, wr = rates
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r
        ox = r00 * wp + r01 * wq + r02 * wr
        oy = r10 * wp + r11 * wq + r12 * wr
        k, c, mu = p.gear_stiffness_n_per_m, p.gear_damping_ns_per_m, p.gear_friction
        anchors = self._anchors
        for i, (bx, by, bz, ez) in enumerate(self._points):
            rz = r20 * bx + r21 * by + r22 * bz + ez
            depth = Z + rz - p.ground_z_m
            if depth <= 0.0:
                anchors[i] = None
                continue
            rx = r00 * bx + r01 * by + r02 * bz
            ry = r10 * bx + r11 * by + r12 * bz
            px, py = X + rx, Y + ry
            anchor = anchors[i]
            if anchor is None:
                anchors[i] = (px, py)
                continue
            pvz = vz + ox * ry - oy * rx
            n = max(k * depth + c * pvz, 0.0)
            dx, dy = px - anchor[0], py - anchor[1]
            spring = k * math.hypot(dx, dy)
            lim = mu * n
            if spring > lim:  # sliding: the anchor follows so the spring holds μ·N
                f = lim / spring
                anchors[i] = (px - dx * f, py - dy * f)

    # -- the stiff-solver path (integrator "radau" or "bdf", and simulate_reference) ---------

    def _state(self) -> list[float]:
        """The state list the integrators step (this model: x; the rigid one: its 13 values)."""
        return self.x

    def _ivp_state(self) -> list[float]:
        """A copy of the state the solver integrates."""
        return list(self._state())

    def _ivp_rhs(self, x: Sequence[float], m: Sequence[float]) -> list[float]:
        """d(state)/dt with the motors at ``m``, every force included."""
        a = self._evaluate(self._u_terms(m), x)
        return [x[1], a[0], x[3], a[1], x[5], a[2], x[7], a[3], x[9], a[4], x[11], a[5]]

    def _ivp_accept(self, x: Sequence[float], h: float) -> None:
        """Take the solver's state at the end of ``h`` s: anchors and contact memory follow."""
        self.x = list(x)
        self._after_substep(self.x, h)

    def _ivp_view(self, x: Sequence[float]) -> list[float]:
        """The eq. 3.4 view of a solver state."""
        return list(x)

    def _step_ivp(self, u: tuple[float, ...], dt: float) -> None:
        """One tick by ``scipy.integrate.solve_ivp`` with the stiff method ``integrator``
        names (Radau or BDF, max step one tick, rtol 1e-9, atol 1e-10): the command held
        (zero-order hold), the motor lag as four more states, the ground's anchors and the
        contact model's memory moved once at the tick's end (as ``simulate_reference``)."""
        method = {"radau": "Radau", "bdf": "BDF"}[self.params.integrator]
        y, m = _solve_tick(self, u, self._m, dt, method)
        self._ivp_accept(y, dt)
        self._m = m
        self.t += dt
        self._active = False
        self.substeps_taken += 1

    def kinetic_energy(self) -> float:
        """½·m·|v|² + ½·ωᵀ·I·ω (J), ω the body rates."""
        p = self.params
        x = self.x
        w = self.body_rates()
        return 0.5 * (
            p.mass * (x[7] * x[7] + x[9] * x[9] + x[11] * x[11])
            + p.ixx * w[0] * w[0] + p.iyy * w[1] * w[1] + p.izz * w[2] * w[2]
        )  # fmt: skip

    # -- read-outs ------------------------------------------------------------------------------

    def _readouts(self) -> tuple[Any, ...]:
        """(state, accelerations, contact details, R rows, body rates) at the current state,
        computed once per state (the key is a copy, so a state edited in place is seen)."""
        cur = self._current
        if cur is not None and cur[0] == self.x:
            return cur
        x = self.x
        if self._free_key == x:
            # the step just checked that nothing touches here: no contact or ground terms
            acc, rot, rates = self._evaluate_free(self._end_terms, x)
            cur = (self._free_key, acc, _NO_CONTACT, rot, rates)
        else:
            acc, info = self._evaluate(self._u_terms(self._m), x, details=True)
            rot, rates = _rotation_and_rates(x)
            cur = (list(x), acc, info, rot, rates)
        self._current = cur
        return cur

    def derivatives(self, state: Sequence[float] | None = None,
                    motor: Sequence[float] | None = None) -> list[float]:  # fmt: skip
        """dx/dt (eq. 3.5) at ``state`` (the current one by default) with the motors at
        ``motor`` PWM ratios (their current lagged values by default), every force included.
        Ground anchors are the plant's current ones."""
        x = self.x if state is None else state
        s = self._u_terms(self._m if motor is None else motor)
        a = self._evaluate(s, x)
        return [x[1], a[0], x[3], a[1], x[5], a[2], x[7], a[3], x[9], a[4], x[11], a[5]]

    def position(self) -> Vec3:
        x = self.x
        return (x[6], x[8], x[10])

    def velocity(self) -> Vec3:
        x = self.x
        return (x[7], x[9], x[11])

    def attitude(self) -> Vec3:
        """(roll, pitch, yaw) in rad, each wrapped to [−π, π]."""
        x = self.x
        rem = math.remainder
        return (rem(x[0], _TWO_PI), rem(x[2], _TWO_PI), rem(x[4], _TWO_PI))

    def rotation(self) -> tuple[tuple[float, ...], ...]:
        """Rows of R (body → NED, eq. 3.3)."""
        return self._readouts()[3]

    def body_rates(self) -> Vec3:
        """(p, q, r) in rad/s from the Euler rates (inverse ZYX kinematics)."""
        return self._readouts()[4]

    def acceleration(self) -> Vec3:
        """NED kinematic acceleration (m/s²) at the current state with the last motor
        command, every force included: what an ideal IMU at this instant senses."""
        a = self._readouts()[1]
        return (a[3], a[4], a[5])

    def specific_force_body(self) -> Vec3:
        """Rᵀ·(a − g·e_z): what an ideal accelerometer reads (m/s², body FRD)."""
        ax, ay, az = self.acceleration()
        az -= self.params.gravity
        r = self.rotation()
        return (
            r[0][0] * ax + r[1][0] * ay + r[2][0] * az,
            r[0][1] * ax + r[1][1] * ay + r[2][1] * az,
            r[0][2] * ax + r[1][2] * ay + r[2][2] * az,
        )

    def in_contact(self) -> bool:
        """Whether an obstacle (not the ground) touches at the current state."""
        return bool(self._readouts()[1][6])

    def sensor_truth(self) -> tuple[Vec3, Vec3, Vec3, Vec3, Vec3, bool]:
        """Everything the virtual sensors read, in one call (the SIL's per-tick path):
        (position, velocity, attitude, body rates, specific force in the body frame,
        whether an obstacle is in contact)."""
        x, acc, _, r, rates = self._readouts()
        ax, ay, az = acc[3], acc[4], acc[5] - self.params.gravity
        rem = math.remainder
        return (
            (x[6], x[8], x[10]),
            (x[7], x[9], x[11]),
            (rem(x[0], _TWO_PI), rem(x[2], _TWO_PI), rem(x[4], _TWO_PI)),
            rates,
            (
                r[0][0] * ax + r[1][0] * ay + r[2][0] * az,
                r[0][1] * ax + r[1][1] * ay + r[2][1] * az,
                r[0][2] * ax + r[1][2] * ay + r[2][2] * az,
            ),
            bool(acc[6]),
        )

    def truth(self, world: World | None = None) -> TruthSample:
        """The current state as the virtual sensors consume it."""
        # position(), velocity(), acceleration(), attitude() and body_rates(), the read-outs
        # taken once
        cur = self._readouts()
        x, a = self.x, cur[1]
        rem = math.remainder
        return TruthSample(
            round(self.t * 1e6),
            (x[6], x[8], x[10]),
            (x[7], x[9], x[11]),
            (a[3], a[4], a[5]),
            (rem(x[0], _TWO_PI), rem(x[2], _TWO_PI), rem(x[4], _TWO_PI)),
            cur[4],
            world if world is not None else World(),
        )

    def motor_pwm(self) -> tuple[float, float, float, float]:
        """The motors' PWM ratios after the lag (the command itself without lag)."""
        m = self._m
        return (m[0], m[1], m[2], m[3])

    def motor_thrusts(self) -> tuple[float, float, float, float]:
        """Thrust of each motor (N), kT·PWM."""
        kt = self.params.k_t
        m = self._m
        return (kt * m[0], kt * m[1], kt * m[2], kt * m[3])

    def rotor_speeds(self) -> tuple[float, float, float, float]:
        """Each rotor's speed (rad/s), pwm_to_rad_s·PWM (appendix E)."""
        k = self.params.pwm_to_rad_s
        m = self._m
        return (k * m[0], k * m[1], k * m[2], k * m[3])

    def omega_r(self) -> float:
        """Residual rotor speed Ω1 − Ω2 + Ω3 − Ω4 (rad/s), signed (module docstring); its
        absolute value is eq. 3.8."""
        m = self._m
        return self.params.pwm_to_rad_s * (m[0] - m[1] + m[2] - m[3])

    def contact_state(self) -> ContactState:
        """Contact forces and penetrations at the current state."""
        cur = self._readouts()
        acc, (fc, mc, fg, mg, pens), r, w = cur[1], cur[2], cur[3], cur[4]
        bumpers: tuple[Any, ...] = ()
        if acc[6] and self._details is not None:
            bumpers = tuple(self._details(self.position(), self.velocity(), r, w))
        return ContactState(acc[6], fc, mc, acc[7], fg, mg, pens, bumpers)


#: The class of each plant model; ``sim_bridge.world.rigid`` adds "rigid" (the package
#: imports it, so ``Plant(params)`` finds it whichever module was imported first).
MODEL_CLASSES: dict[str, type[Plant]] = {"thesis": Plant}


def _euler_accel(
    ap: float, aq: float, ar: float, sphi: float, cphi: float, sth: float, cth: float
) -> tuple[float, float, float]:
    """Euler-angle accelerations of a body angular acceleration (ap, aq, ar): W⁻¹·(ap, aq,
    ar) with W the ZYX rate kinematics (p, q, r) = W·(φ̇, θ̇, ψ̇); (ap, aq, ar) itself at level
    attitude. cos θ is kept away from 0 (gimbal lock)."""
    if -1e-6 < cth < 1e-6:
        cth = 1e-6 if cth >= 0.0 else -1e-6
    e = aq * sphi + ar * cphi
    return ap + e * sth / cth, aq * cphi - ar * sphi, e / cth


def _mode_rate(k: float, c: float, inertia: float) -> float:
    """Magnitude of the fastest root of inertia·s² + c·s + k = 0 (1/s)."""
    disc = c * c - 4.0 * inertia * k
    if disc > 0.0:
        return (c + math.sqrt(disc)) / (2.0 * inertia)
    return math.sqrt(k / inertia)


def _no_key(_x: Sequence[float]) -> int:
    return 0


_MAX_ONSETS = 8  # contact onsets a tick is cut at; later ones are stepped across


def _rotation_and_rates(x: Sequence[float]) -> tuple[tuple[tuple[float, ...], ...], Vec3]:
    """R rows (eq. 3.3) and the body rates (p, q, r) of a state."""
    sphi, cphi = math.sin(x[0]), math.cos(x[0])
    sth, cth = math.sin(x[2]), math.cos(x[2])
    spsi, cpsi = math.sin(x[4]), math.cos(x[4])
    dph, dth, dps = x[1], x[3], x[5]
    rows = (
        (cth * cpsi, sphi * sth * cpsi - cphi * spsi, cphi * sth * cpsi + sphi * spsi),
        (cth * spsi, sphi * sth * spsi + cphi * cpsi, cphi * sth * spsi - sphi * cpsi),
        (-sth, sphi * cth, cphi * cth),
    )
    rates = (dph - sth * dps, cphi * dth + sphi * cth * dps, -sphi * dth + cphi * cth * dps)
    return rows, rates


# -- the solve_ivp reference path ------------------------------------------------------------


@dataclass(frozen=True)
class ReferenceResult:
    """States of a ``simulate_reference`` run: ``t`` (N,), ``x`` (N, 12) and ``motor``
    (N, 4), numpy arrays, sampled every ``sample_dt``."""

    t: Any
    x: Any
    motor: Any


def simulate_reference(
    plant_factory: Callable[[], Plant],
    pwm_fn: Callable[[float], Sequence[float]],
    t_end: float,
    *,
    dt: float = 1e-3,
    sample_dt: float | None = None,
    method: str = "Radau",
    max_step: float = 1e-3,
    rtol: float = 1e-9,
    atol: float = 1e-10,
) -> ReferenceResult:
    """The plant of ``plant_factory()`` (its parameters, contact model, inputs and initial
    state) integrated to ``t_end`` by ``scipy.integrate.solve_ivp`` with a stiff method
    (Radau or BDF; max_step 1 ms as the thesis's ode15s), the motors' lag as four more
    states. The command is ``pwm_fn(k·dt)`` held over [k·dt, (k+1)·dt), as the fixed-step
    path sees it; the integration restarts where the command changes, and at every ``dt``
    while the ground is touched (its friction anchors move between ticks, as in ``step``)
    or the contact model has memory (committed once per ``dt``). Samples at multiples of
    ``sample_dt`` (default ``dt``)."""
    import numpy as np

    if method not in ("Radau", "BDF"):
        raise ValueError(f"reference method must be Radau or BDF, got {method!r}")
    plant = plant_factory()
    p = plant.params
    sample = dt if sample_dt is None else sample_dt
    n_ticks = round(t_end / dt)
    n_samples = round(t_end / sample)
    ts = np.arange(n_samples + 1) * sample
    y = plant._ivp_state()
    n = len(y)
    out = np.empty((n_samples + 1, 16))
    out[0] = plant._ivp_view(y) + list(plant._m)
    t0 = plant.t
    filled = 1
    memory = plant._commit is not None
    k = 0
    while k < n_ticks:
        u = tuple(float(v) for v in pwm_fn(t0 + k * dt))
        touching = p.ground and plant.position()[2] + plant._reach + 0.05 > p.ground_z_m
        k_end = k + 1
        if not touching and not memory:  # else one tick per segment
            while k_end < n_ticks and tuple(float(v) for v in pwm_fn(t0 + k_end * dt)) == u:
                k_end += 1
        ta, tb = k * dt, k_end * dt
        inside = ts[(ts > ta + 1e-12) & (ts < tb - 1e-12)]
        m0 = list(plant._m) if p.motor_tau_s > 0.0 else list(u)
        y_end, m_end, sol = _solve_tick(
            plant, u, m0, tb - ta, method, max_step=max_step, rtol=rtol, atol=atol,
            t_eval=np.append(inside, tb) - ta, full=True,
        )  # fmt: skip
        for j in range(len(inside)):
            out[filled] = plant._ivp_view(sol.y[:n, j].tolist()) + sol.y[n:, j].tolist()
            filled += 1
        plant._ivp_accept(y_end, tb - ta)
        plant._m = m_end
        if filled <= n_samples and abs(ts[filled] - tb) < 1e-12:
            out[filled] = plant._ivp_view(plant._ivp_state()) + list(m_end)
            filled += 1
        k = k_end
    return ReferenceResult(ts[:filled] + t0, out[:filled, :12], out[:filled, 12:])


def _solve_tick(plant: Plant, u: tuple[float, ...], m0: Sequence[float], h: float, method: str,
                *, max_step: float | None = None, rtol: float = 1e-9, atol: float = 1e-10,
                t_eval: Any = None, full: bool = False):  # fmt: skip
    """Integrate ``plant``'s state over ``h`` s from its current state with the command
    ``u`` held, by ``solve_ivp`` (``method``), the motors' lag as four more states: the end
    state, the end motor state (and the solution when ``full``)."""
    import numpy as np
    from scipy.integrate import solve_ivp

    tau = plant.params.motor_tau_s
    y0 = plant._ivp_state()
    n = len(y0)
    rhs_of = plant._ivp_rhs

    def rhs(_t: float, yy: Any) -> list[float]:
        v = yy.tolist()
        m = v[n:] if tau > 0.0 else u
        d = rhs_of(v[:n], m)
        if tau > 0.0:
            return d + [(ui - mi) / tau for ui, mi in zip(u, m, strict=True)]
        return [*d, 0.0, 0.0, 0.0, 0.0]

    # scipy's finite-difference Jacobian grows its step for a column that does not act (a
    # position the forces do not depend on) until it overflows: harmless, so not shown
    with np.errstate(over="ignore"):
        sol = solve_ivp(
            rhs, (0.0, h), y0 + list(m0 if tau > 0.0 else u), method=method,
            max_step=h if max_step is None else max_step, rtol=rtol, atol=atol, t_eval=t_eval,
        )  # fmt: skip
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed at t = {plant.t + sol.t[-1]:.6f} s: {sol.message}")
    end = sol.y[:, -1].tolist()
    if full:
        return end[:n], end[n:], sol
    return end[:n], end[n:]
