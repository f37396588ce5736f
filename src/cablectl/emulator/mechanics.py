"""The mechanical truth: the robot as rigid sections on ball joints, pulled by elastic cables.

Built from a :class:`~cablectl.robot.description.RobotDescription` (any N segments) as a
MuJoCo model (the ``mujoco`` package: spatial tendons through sites, joint stiffness,
damping and friction, gravity; the OpenCR-MuJoCo project models tendon-driven continuum
robots the same way):

* **Sections.** Segment ``j`` of rest length ``s_j`` has ``n_j`` sections (a continuous one
  :data:`CONTINUOUS_SECTIONS`), each a rigid tube of length ``h_j = s_j / n_j`` carrying one
  perforated disc at its middle: the body's frame is the disc's. Consecutive sections are
  joined by a **ball joint** half-way between their discs, so disc ``i`` → disc ``i + 1`` is
  ``Tz(h/2) R Tz(h/2)``: with every joint of a segment bent by the same angle ``θ`` that is
  exactly the n-section constant-curvature chain of :mod:`cablectl.robot.kinematics` (chord
  ``h cos(θ/2)``, discs tangent to the arc), which the tests check. The first joint sits
  ``h_1 / 2`` above the base disc; the last disc of a segment is the next one's base disc.
* **Mass.** Each section: a tube wall of ``wall_fraction`` × diameter plus one disc of the
  same thickness, of the segment's material (:data:`MATERIAL_DENSITY_KG_M3`); the paper's
  prototype gives 0.44 kg for segment 1 and 0.22 kg for segment 2 with the defaults.
* **Joints.** The paper's joints are "free", held together by a preloaded internal backbone
  cable: the preload presses the sections onto each other through their joint faces, which
  then resist a tilt. That restoring moment is lumped into an isotropic torsional stiffness
  per joint (bend and twist), ``k = joint_stiffness_nm_per_rad_m2 × D²`` by default (a face
  of diameter ``D`` pressed by the preload: 39 N·m/rad for segment 1, 13 N·m/rad for
  segment 2), and Coulomb friction of the faces: a joint sticks while the net torque on it
  is below ``joint_friction_nm`` (applied as a generalised force each step: MuJoCo's soft
  ``frictionloss`` lets a stuck joint creep to the frictionless rest in this quasi-static
  settle).
* **Cables.** One spatial tendon per cable from its hole in the base disc through its hole
  in every disc up to the last disc of the segment it ends on. Elastic (steel wire: ``E A``
  over the cable's free length, the path in the robot plus ``cable_lead_m`` down to the
  actuator) and unilateral: MuJoCo's dead-band spring with the band ``[0, L0]``, so a cable
  longer than its free length ``L0`` pulls with ``k (L - L0)`` and a shorter one is slack.
  ``L0`` comes from the actuator position through the description's actuator map
  (:func:`cablectl.robot.kinematics.positions_mm_to_lengths`), less ``cable_preload_n / k``.
* **Gravity and load.** Gravity per mount (``upright``: along the base's −z; ``hanging``:
  along +z; ``horizontal``: along −x, the base's +x pointing up) and an optional tip load,
  applied as forces at every section's centre of mass.

The truth is **quasi-static**: the model's dynamics are fictitious and made for settling
fast. The inertia is scaled down by :data:`_INERTIA_SCALE` (gravity acts on the true mass as
an applied force), and the damping matrix is the stiffness matrix times a time constant
``settle_time_constant_s``: joint damping ``k τ`` (plus the taut cables' tension stiffness
``T r² / h`` of the joints they cross), and on each cable a damper actuator ``k_cable τ``
while it is taut (0 while slack; MuJoCo's implicit integrators take actuator velocity terms
implicitly, tendon damping explicitly). MuJoCo's implicit integrator then makes each step
nearly a Newton step towards the equilibrium: a few steps settle the robot to new actuator
positions, and friction holds it where the joints stick (hysteresis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, get_args

import numpy as np
import structlog
from numpy.typing import ArrayLike, NDArray

from cablectl.errors import ConfigError
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription

if TYPE_CHECKING:
    import mujoco

__all__ = [
    "CONTINUOUS_SECTIONS",
    "MATERIAL_DENSITY_KG_M3",
    "MOUNTS",
    "MechanicalModel",
    "MechanicalState",
    "MechanicsParams",
    "Mount",
    "gravity_vector",
    "section_mass_kg",
]

FloatArray = NDArray[np.float64]

Mount = Literal["upright", "hanging", "horizontal"]
MOUNTS: tuple[str, ...] = get_args(Mount)
"""How the robot's base is mounted: gravity along the base's −z, +z or −x."""

CONTINUOUS_SECTIONS = rk.CONTINUOUS_DRAW_INTERVALS
"""Sections the mechanical model gives a continuous segment (as many as the drawings)."""

MATERIAL_DENSITY_KG_M3: dict[str, float] = {
    "polypropylene": 905.0,
    "pp": 905.0,
    "pvc": 1380.0,
    "abs": 1050.0,
    "petg": 1270.0,
    "pla": 1240.0,
    "nylon": 1150.0,
    "aluminium": 2700.0,
    "aluminum": 2700.0,
}
"""Densities of section materials (lower-case names); others take :data:`_DEFAULT_DENSITY`."""

_log = structlog.get_logger(__name__)
_WARNINGS_HOOKED: list[bool] = []
_DEFAULT_DENSITY = 1200.0
_DEFAULT_DIAMETER_M = 0.05
_INERTIA_SCALE = 1e-2
"""The fictitious inertia (quasi-static settle): true mass and inertia times this."""
_TAUT_MARGIN_M = 1e-3
"""A cable within this of taut is damped like a taut one."""
_RAMP_MM = 0.1
"""Largest change of an actuator position per MuJoCo step (larger moves are ramped)..."""
_BAD_QACC = 5
"""``mjtWarning.mjWARN_BADQACC``: MuJoCo reset the state after a huge acceleration."""
_RAMP_N = 300.0
"""... and at most this change of a cable's tension."""
_RECOVERY_TRIES = 3
"""Settles again from straight after an instability before the next step tries once more."""


def _quiet_warnings(mujoco: Any) -> None:
    """MuJoCo's warnings to our log, not to stdout and a MUJOCO_LOG.TXT in the working dir."""
    if not _WARNINGS_HOOKED:
        mujoco.set_mju_user_warning(lambda text: _log.warning("mujoco warning", text=text))
        _WARNINGS_HOOKED.append(True)


def gravity_vector(mount: str, g_m_s2: float) -> FloatArray:
    """Gravity in the robot's base frame for a mount, m/s², shape (3,)."""
    if mount == "upright":
        return np.array([0.0, 0.0, -g_m_s2])
    if mount == "hanging":
        return np.array([0.0, 0.0, g_m_s2])
    if mount == "horizontal":
        return np.array([-g_m_s2, 0.0, 0.0])
    raise ConfigError(f"mount must be one of {', '.join(MOUNTS)}, got {mount!r}")


@dataclass(frozen=True, slots=True)
class MechanicsParams:
    """The mechanical robot's figures beyond its description (SI units)."""

    mount: Mount = "upright"
    gravity_m_s2: float = 9.81
    """Gravity's magnitude (0: weightless)."""
    wall_fraction: float = 1.0 / 40.0
    """Tube wall (and disc) thickness over the segment's diameter (3.5 mm for Ø0.14 m)."""
    joint_stiffness_nm_per_rad_m2: float = 2000.0
    """Default joint stiffness over the squared diameter: ``k = this × D²`` [N·m/rad]."""
    joint_stiffness_nm_per_rad: tuple[float, ...] = ()
    """Per segment the joints' stiffness [N·m/rad] (empty: from the diameter)."""
    joint_friction_nm: float = 0.01
    """Coulomb friction torque of every joint [N·m] (the faces' dry friction: hysteresis)."""
    cable_diameter_m: float = 1.0e-3
    cable_modulus_pa: float = 193e9
    """316 stainless steel."""
    cable_lead_m: float = 0.30
    """Free cable between the base disc and the actuator (adds to the elastic length)."""
    cable_preload_n: float = 5.0
    """Tension of a cable at its actuator's zero position on the straight robot."""
    tip_load_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Force on the tip, base frame [N]."""
    tip_mass_kg: float = 0.0
    """A payload at the tip (weighs on the last section)."""
    settle_time_constant_s: float = 0.002
    """The fictitious dynamics' time constant (damping = stiffness × this)."""
    timestep_s: float = 0.002
    """MuJoCo's step; at most the time constant (a Newton step when equal)."""
    truth_period_s: float = 0.005
    """Board time between two truth steps (200 Hz)."""

    def __post_init__(self) -> None:
        gravity_vector(self.mount, 1.0)
        positive = (
            self.wall_fraction,
            self.joint_stiffness_nm_per_rad_m2,
            self.cable_diameter_m,
            self.cable_modulus_pa,
            self.settle_time_constant_s,
            self.timestep_s,
            self.truth_period_s,
        )
        if not all(math.isfinite(v) and v > 0 for v in positive):
            raise ConfigError("mechanics: stiffnesses, sizes, time constants must be > 0")
        if not 0 < self.wall_fraction < 0.5:
            raise ConfigError("mechanics: wall_fraction must be in (0, 0.5)")
        if any(not (math.isfinite(k) and k > 0) for k in self.joint_stiffness_nm_per_rad):
            raise ConfigError("mechanics: every joint stiffness must be > 0")
        nonneg = (
            self.gravity_m_s2,
            self.joint_friction_nm,
            self.cable_lead_m,
            self.cable_preload_n,
            self.tip_mass_kg,
        )
        if not all(math.isfinite(v) and v >= 0 for v in nonneg):
            raise ConfigError("mechanics: gravity, friction, lead, preload, tip mass must be >= 0")
        if self.timestep_s > self.settle_time_constant_s * 1.5:
            raise ConfigError("mechanics: timestep_s must be <= 1.5 × settle_time_constant_s")
        if self.truth_period_s > 0.02:
            raise ConfigError("mechanics: truth_period_s must be <= 0.02 s (>= 50 Hz)")


def _density(material: str) -> float:
    return MATERIAL_DENSITY_KG_M3.get(material.strip().lower(), _DEFAULT_DENSITY)


def _sections(n: int | None) -> int:
    return CONTINUOUS_SECTIONS if n is None else n


def section_mass_kg(description: RobotDescription, params: MechanicsParams) -> FloatArray:
    """Mass of one section of every segment (tube wall plus one disc), kg, shape (N,)."""
    out = []
    for seg in description.segments:
        d = seg.diameter_m or _DEFAULT_DIAMETER_M
        t = params.wall_fraction * d
        h = seg.rest_length_m / _sections(seg.sections)
        tube = math.pi * (d * d - (d - 2 * t) ** 2) / 4.0 * h
        disc = math.pi * (d / 2 - t) ** 2 * t
        out.append(_density(seg.material) * (tube + disc))
    return np.array(out)


def _section_inertia(
    mass_tube_disc: tuple[float, float], d: float, t: float, h: float
) -> tuple[float, float, float]:
    """Diagonal inertia (xx, yy, zz) of a tube of length h with a disc at its middle."""
    m_tube, m_disc = mass_tube_disc
    r_out, r_in = d / 2, d / 2 - t
    tube_zz = m_tube * (r_out**2 + r_in**2) / 2
    tube_xx = m_tube * ((r_out**2 + r_in**2) / 4 + h * h / 12)
    disc_zz = m_disc * r_in**2 / 2
    disc_xx = m_disc * (r_in**2 / 4 + t * t / 12)
    return (tube_xx + disc_xx, tube_xx + disc_xx, tube_zz + disc_zz)


@dataclass(frozen=True, slots=True)
class MechanicalState:
    """The mechanical robot at one instant (SI, base frame)."""

    section_frames: FloatArray
    """(D, 4, 4): the base disc, then every section's disc frame, base first."""
    segment_ends: tuple[int, ...]
    """Index into ``section_frames`` of every segment's last disc."""
    tensions_n: FloatArray
    """(C,) cable tensions, N (0 when slack)."""
    slack: NDArray[np.bool_]
    """(C,) whether each cable is slack (not longer than its free length)."""
    path_lengths_m: FloatArray
    """(C,) each cable's length through its holes (as the CC kinematics sums it), m."""
    free_lengths_m: FloatArray
    """(C,) each cable's unstretched length from its actuator's position (less preload), m."""

    @property
    def tip_transform(self) -> FloatArray:
        """The last disc's frame (4, 4), m."""
        result: FloatArray = self.section_frames[-1]
        return result

    def arcs(self, description: RobotDescription) -> FloatArray:
        """Per segment the constant-curvature arc through its true end frames, (N, 3).

        ``kappa s`` is the relative rotation's angle, ``phi`` its axis' direction, ``s``
        from the chord (``|p| = s sinc(kappa s / 2)``).
        """
        out = np.empty((description.segment_count, 3))
        prev = np.eye(4)
        for j, idx in enumerate(self.segment_ends):
            end = self.section_frames[idx]
            rel = np.linalg.solve(prev, end)
            rot, pos = rel[:3, :3], rel[:3, 3]
            # bend angle from the z axis' tilt; direction from where it tilts to
            z = rot[:, 2]
            theta = math.atan2(math.hypot(z[0], z[1]), z[2])
            phi = math.atan2(pos[1], pos[0]) if theta > 1e-9 else 0.0
            chord = float(np.linalg.norm(pos))
            half = theta / 2
            s = chord / (math.sin(half) / half) if half > 1e-12 else chord
            out[j] = (s, theta / s if s > 0 else 0.0, phi)
            prev = end
        return out


class MechanicalModel:
    """The MuJoCo model of a described robot, settled quasi-statically to actuator positions."""

    def __init__(
        self,
        description: RobotDescription,
        params: MechanicsParams | None = None,
        positions_mm: ArrayLike | None = None,
    ) -> None:
        try:
            import mujoco
        except ImportError as exc:  # pragma: no cover - a dependency of the package
            raise ConfigError(
                "the mechanical truth needs the mujoco package (pip install mujoco)"
            ) from exc
        self._mj = mujoco
        _quiet_warnings(mujoco)
        self.description = description
        self.params = params or MechanicsParams()
        self._routed = rk.routed_model(description)
        n_seg = description.segment_count
        k_joint = self.params.joint_stiffness_nm_per_rad
        if k_joint and len(k_joint) != n_seg:
            raise ConfigError(
                f"mechanics: joint_stiffness_nm_per_rad needs one value per segment ({n_seg})"
            )
        self.joint_stiffness = np.array(
            k_joint
            or [
                self.params.joint_stiffness_nm_per_rad_m2
                * (s.diameter_m or _DEFAULT_DIAMETER_M) ** 2
                for s in description.segments
            ]
        )
        area = math.pi * self.params.cable_diameter_m**2 / 4
        elastic = self._routed.zero_lengths_m + self.params.cable_lead_m
        self.cable_stiffness = self.params.cable_modulus_pa * area / elastic
        """(C,) each cable's axial stiffness, N/m."""
        self.section_mass = section_mass_kg(description, self.params)
        xml, self._jumps = self._mjcf()
        self.model: mujoco.MjModel = mujoco.MjModel.from_xml_string(xml)
        self.data: mujoco.MjData = mujoco.MjData(self.model)
        self._joint_k, self._geometric = self._joint_tables()
        self._set_loads()
        self._positions = np.array(
            positions_mm if positions_mm is not None else self._routed.zero_mm, dtype=np.float64
        )
        self._free = np.zeros(self._routed.cable_count)
        self._apply_positions(self._positions)
        mujoco.mj_forward(self.model, self.data)
        self._lengths = self.data.ten_length.copy()
        self.instabilities = 0
        """Steps MuJoCo found unstable (each reset the robot, which then settled again)."""
        self._recovering = False
        self.settle()

    # -- building ----------------------------------------------------------------------

    def _mjcf(self) -> tuple[str, FloatArray]:
        """The MJCF text, and per cable the constant in-disc length between segments' holes."""
        d = self.description
        p = self.params
        tau = p.settle_time_constant_s
        cables = d.cables
        lines = [
            '<mujoco model="cablectl-mechanical-truth">',
            f'<option timestep="{p.timestep_s}" gravity="0 0 0" integrator="implicitfast">',
            '<flag contact="disable"/></option>',
            "<worldbody>",
        ]
        for c, cab in enumerate(cables):
            x, y = cab.route[0].xy_m
            lines.append(f'<site name="c{c}_base" pos="{x:.9g} {y:.9g} 0"/>')
        paths: list[list[str]] = [[f"c{c}_base"] for c in range(len(cables))]
        jumps = np.zeros(len(cables))
        depth = 0
        for j, seg in enumerate(d.segments):
            n = _sections(seg.sections)
            h = seg.rest_length_m / n
            dia = seg.diameter_m or _DEFAULT_DIAMETER_M
            t = p.wall_fraction * dia
            rho = _density(seg.material)
            m_tube = rho * math.pi * (dia * dia - (dia - 2 * t) ** 2) / 4.0 * h
            m_disc = float(self.section_mass[j]) - m_tube
            ixx, iyy, izz = _section_inertia((m_tube, m_disc), dia, t, h)
            mass = float(self.section_mass[j]) * _INERTIA_SCALE
            k = float(self.joint_stiffness[j])
            for i in range(n):
                name = f"s{j}_{i}"
                lines.append(f'<body name="{name}" pos="0 0 {h:.9g}">')
                lines.append(
                    f'<joint name="j{j}_{i}" type="ball" pos="0 0 {-h / 2:.9g}" '
                    f'stiffness="{k:.9g}" damping="{k * tau:.9g}"/>'
                )
                lines.append(
                    f'<inertial pos="0 0 0" mass="{mass:.9g}" diaginertia="'
                    f"{ixx * _INERTIA_SCALE:.9g} {iyy * _INERTIA_SCALE:.9g} "
                    f'{izz * _INERTIA_SCALE:.9g}"/>'
                )
                for c, cab in enumerate(cables):
                    if cab.ends_on_segment <= j:
                        continue
                    x, y = cab.route[j].xy_m
                    site = f"c{c}_{name}"
                    lines.append(f'<site name="{site}" pos="{x:.9g} {y:.9g} 0"/>')
                    paths[c].append(site)
                    if i == n - 1 and cab.ends_on_segment > j + 1:
                        x2, y2 = cab.route[j + 1].xy_m
                        jump = math.hypot(x2 - x, y2 - y)
                        if jump > 1e-12:
                            lines.append(f'<site name="{site}_out" pos="{x2:.9g} {y2:.9g} 0"/>')
                            paths[c].append(f"{site}_out")
                            jumps[c] += jump
                depth += 1
        lines.extend(["</body>"] * depth)
        lines.append("</worldbody><tendon>")
        for c, path in enumerate(paths):
            lines.append(
                f'<spatial name="cable{c}" stiffness="{self.cable_stiffness[c]:.9g}" '
                f'springlength="0 {self._routed.zero_lengths_m[c] + jumps[c]:.9g}">'
            )
            lines.extend(f'<site site="{s}"/>' for s in path)
            lines.append("</spatial>")
        lines.append("</tendon><actuator>")
        # the cables' damping: an affine actuator force -b dL/dt on each tendon (MuJoCo's
        # implicit integrators take actuator velocity derivatives implicitly, not tendon
        # damping's); b is set every step from whether the cable is taut
        lines.extend(
            f'<general name="damper{c}" tendon="cable{c}" gainprm="0" biastype="affine" '
            'biasprm="0 0 0"/>'
            for c in range(len(cables))
        )
        lines.append("</actuator></mujoco>")
        return "\n".join(lines), jumps

    def _joint_tables(self) -> tuple[FloatArray, FloatArray]:
        """Per joint its stiffness, and (joints, C) r_c² / h: its geometric stiffness per N."""
        k, geo = [], []
        hole_r = np.hypot(self._routed.hole_x_m, self._routed.hole_y_m)
        for j, seg in enumerate(self.description.segments):
            n = _sections(seg.sections)
            h = seg.rest_length_m / n
            row = np.where(self._routed.passes[:, j], hole_r[:, j] ** 2 / h, 0.0)
            for _ in range(n):
                k.append(float(self.joint_stiffness[j]))
                geo.append(row)
        return np.array(k), np.array(geo)

    def _set_loads(self) -> None:
        """Gravity on the true masses and the tip load, as forces at the centres of mass."""
        p = self.params
        g = gravity_vector(p.mount, p.gravity_m_s2)
        xfrc = self.data.xfrc_applied
        xfrc[:] = 0.0
        body = 1
        for j, seg in enumerate(self.description.segments):
            for _ in range(_sections(seg.sections)):
                xfrc[body, :3] = self.section_mass[j] * g
                body += 1
        last = self.model.nbody - 1
        xfrc[last, :3] += p.tip_mass_kg * g + np.asarray(p.tip_load_n, dtype=np.float64)

    # -- driving -----------------------------------------------------------------------

    def _apply_positions(self, positions_mm: FloatArray) -> None:
        free = rk.positions_mm_to_lengths(positions_mm, self._routed)
        free = free - self.params.cable_preload_n / self.cable_stiffness
        self._free = free
        self.model.tendon_lengthspring[:, 0] = 0.0
        self.model.tendon_lengthspring[:, 1] = free + self._jumps
        self._positions = np.array(positions_mm, dtype=np.float64)

    def _update_damping(self) -> None:
        # damped while taut or within _TAUT_MARGIN_M of it: a cable that turns taut within a
        # step must not meet its stiffness undamped (the fictitious inertia is tiny)
        tau = self.params.settle_time_constant_s
        stretch = self._lengths - self.model.tendon_lengthspring[:, 1]
        taut = stretch > -_TAUT_MARGIN_M
        self.model.actuator_biasprm[:, 2] = np.where(taut, -self.cable_stiffness * tau, 0.0)
        # a tense cable also stiffens the joints it crosses (twist above all: T r^2 / h):
        # the joints' damping follows, or the settle would overshoot in twist
        tension = np.maximum(stretch, 0.0) * self.cable_stiffness
        self.model.dof_damping[:] = np.repeat(tau * (self._joint_k + self._geometric @ tension), 3)

    def _update_friction(self) -> None:
        """Coulomb friction of every joint: it holds the net static torque up to its limit.

        The net torque of springs, cables and loads on each ball joint (from the last step)
        is opposed by at most ``joint_friction_nm``: below it the joint sticks, above it the
        rest drives it. (MuJoCo's ``frictionloss`` is a soft constraint that, with the tiny
        fictitious inertia, lets a stuck joint creep to the frictionless rest.)
        """
        limit = self.params.joint_friction_nm
        d = self.data
        net = d.qfrc_smooth - d.qfrc_damper - d.qfrc_actuator - d.qfrc_applied
        torque = net.reshape(-1, 3)
        size = np.linalg.norm(torque, axis=1)
        scale = np.minimum(1.0, limit / np.maximum(size, 1e-300))
        d.qfrc_applied[:] = -(torque * scale[:, None]).ravel()

    def step(self, count: int = 1) -> None:
        """Advance the fictitious dynamics by ``count`` MuJoCo steps."""
        mj = self._mj
        friction = self.params.joint_friction_nm > 0.0
        for _ in range(count):
            self._update_damping()
            if friction:
                self._update_friction()
            mj.mj_step(self.model, self.data)
            # the lengths this step's forces came from (a query's kinematics must not change
            # what the next step sees)
            self._lengths[:] = self.data.ten_length
        if self.data.warning[_BAD_QACC].number and not self._recovering:
            self._recovering = True
            try:
                self._recover()
            finally:
                self._recovering = False

    def _recover(self) -> None:
        """MuJoCo found a step unstable and reset the robot to straight: settle it again,
        ramping the cables ten times more gently than usual (30 N a step).

        MuJoCo's reset also zeroes the loads (gravity, the tip load) and counts the
        instability from 0 again, so this reset leaves the count at 0 and sets the loads: any
        later instability is seen (a count kept across resets would miss it, and the robot
        would go on weightless). One that happens while settling again starts it over.
        """
        target = self._positions.copy()
        for _ in range(_RECOVERY_TRIES):
            self.instabilities += 1
            self._mj.mj_resetData(self.model, self.data)
            self._set_loads()
            self._positions = self._routed.zero_mm.astype(np.float64)
            self._apply_positions(self._positions)
            self._mj.mj_forward(self.model, self.data)
            self._lengths = self.data.ten_length.copy()
            self._ramp_to(target, 30.0 / float(np.max(self.cable_stiffness)) * 1e3)
            self.settle()
            if not self.data.warning[_BAD_QACC].number:
                return

    def _ramp_to(self, positions_mm: FloatArray, ramp_mm: float | None = None) -> int:
        """Move the free lengths to ``positions_mm`` by at most ``ramp_mm`` a step (default:
        :data:`_RAMP_MM`, and :data:`_RAMP_N` of tension)."""
        start = self._positions
        jump = float(np.max(np.abs(positions_mm - start))) if start.size else 0.0
        if ramp_mm is None:
            ramp_mm = min(_RAMP_MM, _RAMP_N / float(np.max(self.cable_stiffness)) * 1e3)
        parts = max(1, math.ceil(jump / ramp_mm - 1e-9))
        for k in range(1, parts + 1):
            self._apply_positions(start + (positions_mm - start) * (k / parts))
            if k < parts:
                self.step()
        return parts - 1

    def track(self, positions_mm: ArrayLike, dt_s: float) -> None:
        """Move the actuators to ``positions_mm`` and let the robot follow for ``dt_s``."""
        taken = self._ramp_to(np.asarray(positions_mm, dtype=np.float64))
        self.step(max(1, math.ceil(dt_s / self.params.timestep_s - 1e-9) - taken))

    def settle(
        self,
        positions_mm: ArrayLike | None = None,
        *,
        tolerance_rad_s: float = 1e-5,
        max_steps: int = 5000,
    ) -> int:
        """Step until every joint is at rest (or ``max_steps``); return the steps taken."""
        if positions_mm is not None:
            self._ramp_to(np.asarray(positions_mm, dtype=np.float64))
        for steps in range(1, max_steps + 1):
            self.step()
            if float(np.max(np.abs(self.data.qvel))) < tolerance_rad_s:
                return steps
        return max_steps

    @property
    def positions_mm(self) -> FloatArray:
        """The actuator positions the cables' free lengths come from, mm."""
        return self._positions.copy()

    @property
    def moving(self) -> bool:
        """Whether any joint still moves faster than 1e-5 rad/s."""
        return bool(np.max(np.abs(self.data.qvel)) >= 1e-5)

    def tensions_n(self) -> FloatArray:
        """(C,) cable tensions, N, at the lengths of the last step (cheap: no kinematics)."""
        stretch = self._lengths - self._jumps - self._free
        result: FloatArray = np.where(stretch > 0.0, self.cable_stiffness * stretch, 0.0)
        return result

    def state(self) -> MechanicalState:
        """The present shape, tensions and slack."""
        mj = self._mj
        mj.mj_kinematics(self.model, self.data)
        mj.mj_tendon(self.model, self.data)
        nb = self.model.nbody
        frames = np.zeros((nb, 4, 4))
        frames[:, 3, 3] = 1.0
        frames[:, :3, :3] = self.data.xmat.reshape(nb, 3, 3)
        frames[:, :3, 3] = self.data.xpos
        ends = []
        idx = 0
        for seg in self.description.segments:
            idx += _sections(seg.sections)
            ends.append(idx)
        path = self.data.ten_length - self._jumps
        stretch = path - self._free
        tension = np.where(stretch > 0.0, self.cable_stiffness * stretch, 0.0)
        return MechanicalState(
            section_frames=frames,
            segment_ends=tuple(ends),
            tensions_n=tension,
            slack=stretch <= 0.0,
            path_lengths_m=path,
            free_lengths_m=self._free.copy(),
        )
