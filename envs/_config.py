"""Typed configuration of ``cfw/ContactImpedance-v0`` (see docs/ENVS.md for the meaning of every field).

``default_config()`` is ``ContactEnvConfig()``; overrides come from ``Config.override`` / ``--set`` pairs,
e.g. ``ContactEnvConfig().override(["plant=mujoco", "environment.stiffness=[1e4, 1e5]"])``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

from cfw_learn import TOOLS, Config, check
from controllers import ComplianceConfig

__all__ = [
    "PARAM_NAMES",
    "SERVO_PRESETS",
    "ContactEnvConfig",
    "EnvironmentConfig",
    "ImpedanceBounds",
    "LateralConfig",
    "MUJOCO_BACKENDS",
    "MUJOCO_SERVOS",
    "MujocoConfig",
    "RewardConfig",
    "SensorConfig",
    "ServoConfig",
    "default_config",
]

PARAM_NAMES = ("stiffness", "damping_ratio", "mass", "kp", "kd")
"""The impedance parameters of the normal (force-controlled) axis, in action order (all on a log10 scale)."""

PLANTS = ("analytic", "mujoco")
ACTION_MODES = ("fixed", "variable", "residual")
PROFILES = ("step", "ramp", "sine", "random")
AUTORESET = ("same_step", "next_step")


def _env_controller() -> ComplianceConfig:
    # One evaluation per cycle (the cheapest scheme for many worlds); bad input holds a world (no host sync).
    return ComplianceConfig(integrator="semi_implicit_euler", on_bad_input="hold")


def _fin(*v) -> bool:
    return all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v)


def _pos(name: str, v) -> None:
    check(_fin(v) and v > 0, name, v, "a finite number > 0")


def _range(name: str, v, positive: bool = True) -> None:
    ok = len(v) == 2 and _fin(*v) and v[0] <= v[1] and (not positive or v[0] > 0)
    check(ok, name, v, f"[lo, hi] with {'0 < ' if positive else ''}lo <= hi, finite")


@dataclass
class SensorConfig(Config):
    """The wrist F/T sensor along the contact normal.

    Attributes:
        stiffness: ``K_s`` (N/m); an industrial 6-axis sensor is ~1e7 N/m axially.
        mass: Moving mass used only to set the sensor damping ``b_s = 2 ζ_s sqrt(K_s m_s)`` (kg).
        damping_ratio: ``ζ_s``.
        noise_std: White Gaussian noise on each force sample at ``rate`` (N).
        lowpass: Apply the 3rd-order 90 Hz Butterworth of §6.1.1.2 at ``rate`` before the controller.
        cutoff: Low-pass cut-off (Hz), below ``rate / 2``.
        order: Low-pass order.
        rate: Sensor sample rate (Hz); an integer multiple of the control rate (1 kHz = 4 samples/cycle).
    """

    stiffness: float = 1.0e7
    mass: float = 0.25
    damping_ratio: float = 0.05
    noise_std: float = 0.1
    lowpass: bool = True
    cutoff: float = 90.0
    order: int = 3
    rate: float = 1000.0

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        for k in ("stiffness", "mass", "rate", "cutoff"):
            _pos(f"sensor.{k}", getattr(self, k))
        check(_fin(self.damping_ratio) and self.damping_ratio >= 0, "sensor.damping_ratio", self.damping_ratio, ">= 0")
        check(_fin(self.noise_std) and self.noise_std >= 0, "sensor.noise_std", self.noise_std, ">= 0 N")
        check(self.cutoff < self.rate / 2, "sensor.cutoff", self.cutoff, f"< rate/2 = {self.rate / 2} Hz")
        check(isinstance(self.order, int) and 1 <= self.order <= 8, "sensor.order", self.order, "an integer 1..8")


SERVO_PRESETS = ("pt2", "A2", "A3", "A5")
"""``ServoConfig.preset``: the PT2 of ``omega``/``zeta``, or a Table 6.2 joint loop with its designed RSI PD."""


@dataclass
class ServoConfig(Config):
    """Joint-servo lag of the position-controlled arm (both plants): one :class:`controllers.ServoModel`.

    The command computed in cycle ``k`` is interpolated linearly over cycle ``k + 1`` (the RSI transport
    delay and fine interpolation); the joints follow it through the servo model. With equal closed-loop
    dynamics of the joints the tcp follows the same model (Eq 6.9–6.12), so one model serves the normal axis
    of the analytic plant, every joint of the MuJoCo plant and the sampled loop model of the tuner.

    Attributes:
        preset: ``"pt2"`` — ``ω² / (s² + 2 ζ ω s + ω²)`` of the interpolated command (``omega``, ``zeta``);
            ``"A2"``, ``"A3"``, ``"A5"`` — the identified Table 6.2 joint (Eq 6.7) closed by the RSI PD
            (Eq 6.14) designed to the thesis's targets (``controllers.ServoModel.table_6_2(joint)``: A3/A5
            t_1% 120 ms, A2 180 ms); the PD samples the command at the start of each cycle and holds its output.
        omega: PT2 bandwidth ``ω`` (rad/s; ``preset="pt2"`` only).
        zeta: PT2 damping ratio (``preset="pt2"`` only).
    """

    preset: str = "pt2"
    omega: float = 2.0 * math.pi * 20.0
    zeta: float = 0.9

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        check(self.preset in SERVO_PRESETS, "servo.preset", self.preset, f"one of {SERVO_PRESETS}")
        _pos("servo.omega", self.omega)
        _pos("servo.zeta", self.zeta)

    def model(self):
        """The :class:`controllers.ServoModel` of this config (one per preset; cached per value)."""
        return _servo_model(self.preset, float(self.omega), float(self.zeta))


@lru_cache(maxsize=32)
def _servo_model(preset: str, omega: float, zeta: float):
    from controllers import ServoModel

    if preset == "pt2":
        return ServoModel.pt2(omega, zeta, label=f"PT2 {omega / (2 * math.pi):.3g} Hz, ζ {zeta:.3g}")
    return ServoModel.table_6_2(preset, "designed")


@dataclass
class EnvironmentConfig(Config):
    """The environment along the contact normal: a mass on a spring-damper (plate on a slide).

    Attributes:
        stiffness: ``[lo, hi]`` of ``K_e`` (N/m), drawn log-uniformly per episode (``lo == hi``: fixed).
            1e3 ≈ soft plaster, 4e3 = the 2-spring environment simulator of Fig 3.13, 1e7 ≈ cast iron.
        mass: ``m_e`` (kg).
        damping_ratio: ``ζ_e`` with ``b_e = 2 ζ_e sqrt(K_e m_e)``.
        changes: Material changes within an episode (analytic plant): the episode is cut into ``changes + 1``
            segments of equal length (each boundary moved by up to ``change_jitter`` of a segment), each with its
            own ``K_e`` drawn log-uniformly from ``stiffness`` (the first one is the episode's draw, pin or reset
            option). At a change the new material carries the current force (its surface sits where the old one
            was compressed to: the environment force is continuous, its stiffness jumps), as when the tool passes
            from a plaster layer onto the cast iron under it.
        change_jitter: Largest shift of a segment boundary, as a fraction of a segment (in ``[0, 0.5)``).
    """

    stiffness: tuple[float, float] = (1.0e3, 1.0e7)
    mass: float = 2.0
    damping_ratio: float = 0.1
    changes: int = 0
    change_jitter: float = 0.2

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        _range("environment.stiffness", self.stiffness)
        _pos("environment.mass", self.mass)
        check(
            _fin(self.damping_ratio) and self.damping_ratio >= 0,
            "environment.damping_ratio",
            self.damping_ratio,
            ">= 0",
        )
        ok = isinstance(self.changes, int) and not isinstance(self.changes, bool) and 0 <= self.changes <= 16
        check(ok, "environment.changes", self.changes, "an integer in [0, 16]")
        check(_fin(self.change_jitter) and 0 <= self.change_jitter < 0.5, "environment.change_jitter",
              self.change_jitter, "in [0, 0.5)")  # fmt: skip


@dataclass
class RewardConfig(Config):
    """Reward weights and the instability limits (see docs/ENVS.md for the formula).

    Attributes:
        force_error: Weight of ``|F − F_d| / F_scale``.
        overshoot: Weight of ``max(0, F − F_d) / F_scale`` (on top of the error).
        oscillation: Weight of ``|ΔF| / F_scale`` per cycle (force rate).
        contact_loss: Penalty per cycle without contact after the first contact.
        path_error: Weight of the lateral path error in cm.
        termination: One-off penalty when the episode ends on instability (plus ``force_error`` × the
            remaining cycles, i.e. a full force error for the rest of the episode).
        force_limit: Terminate when the contact force exceeds this (N).
        velocity_limit: Terminate when the commanded tcp speed along the normal exceeds this (m/s).
    """

    force_error: float = 1.0
    overshoot: float = 2.0
    oscillation: float = 0.5
    contact_loss: float = 1.0
    path_error: float = 0.1
    termination: float = 50.0
    force_limit: float = 100.0
    velocity_limit: float = 0.5

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        for k in ("force_error", "overshoot", "oscillation", "contact_loss", "path_error", "termination"):
            v = getattr(self, k)
            check(_fin(v) and v >= 0, f"reward.{k}", v, ">= 0")
        _pos("reward.force_limit", self.force_limit)
        _pos("reward.velocity_limit", self.velocity_limit)


@dataclass
class ImpedanceBounds(Config):
    """``[lo, hi]`` of ``log10`` of each normal-axis parameter; an action of −1/+1 maps to lo/hi.

    Attributes:
        stiffness: Robot stiffness ``K_r`` (N/m). With force substitution (default) the spring co-linear
            with ``F_d`` is removed, so ``K_r`` sets the damping ``b_r = 2 ζ sqrt(K_r m)`` (Eq 3.34 design).
        damping_ratio: ``ζ`` of the robot impedance.
        mass: Virtual mass ``m`` (kg).
        kp: Proportional PD gain on the net wrench = the force gain ``K_f`` (dimensionless).
        kd: Derivative PD gain (s).
    """

    stiffness: tuple[float, float] = (2.0, 6.0)
    damping_ratio: tuple[float, float] = (-1.3, 2.0)
    mass: tuple[float, float] = (-2.0, 4.0)
    kp: tuple[float, float] = (-2.0, 2.0)
    kd: tuple[float, float] = (-6.0, -1.0)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        for k in PARAM_NAMES:
            _range(f"bounds.{k}", getattr(self, k), positive=False)
            lo, hi = getattr(self, k)
            check(-12 <= lo and hi <= 12, f"bounds.{k}", getattr(self, k), "log10 values within [-12, 12]")


@dataclass
class LateralConfig(Config):
    """Fixed impedance of the axes that are not force-controlled (path following and orientation).

    The lateral PD gain is ``k_p = m / mass`` so that the lateral effective mass stays ``mass`` whatever
    virtual mass ``m`` the normal axis uses (``k_p`` divides the effective inertia).

    Attributes:
        stiffness: Translational stiffness (N/m).
        mass: Effective lateral mass (kg).
        damping_ratio: Lateral damping ratio.
        rot_stiffness: Rotational stiffness (N·m/rad).
        rot_damping: Rotational damping (N·m·s/rad).
        inertia: Rotational virtual inertia (kg·m², diagonal).
    """

    stiffness: float = 2000.0
    mass: float = 5.0
    damping_ratio: float = 1.0
    rot_stiffness: float = 50.0
    rot_damping: float = 5.0
    inertia: float = 0.05

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        for k in ("stiffness", "mass", "damping_ratio", "rot_stiffness", "rot_damping", "inertia"):
            _pos(f"lateral.{k}", getattr(self, k))


MUJOCO_SERVOS = ("model", "actuators")
MUJOCO_BACKENDS = ("warp", "c")


@dataclass
class MujocoConfig(Config):
    """The ``mujoco`` plant: the KR10 in MuJoCo pressing a plate on a spring-loaded slide (see docs/ENVS.md).

    Attributes:
        servo: ``"model"`` — the joints follow the env's servo model (``ContactEnvConfig.servo``, as the analytic
            plant) and a prescribed sphere at their tcp touches the plate through a contact matched to the sensor
            (``K_s``, ``b_s``): the closed-loop-faithful plant; ``"actuators"`` — MuJoCo's position actuators track
            the command (a compliant arm; needed for ``sensor="ft"``).
        backend: ``"warp"`` (MuJoCo Warp, batched on the device) or ``"c"`` (the C ``mujoco`` package, one world at
            a time on the host: the same MJCF and code path, for small CPU runs).
        timestep: Physics step (s); a whole number of steps per sensor sample. With ``servo="model"``
            ``timestep · sqrt((K_s + K_e,max) / plate_mass) <= 1`` (the contact is explicit in the step).
        plate_mass: Mass of the plate on the slide (kg).
        contact_impedance: ``servo="model"``: MuJoCo's constant contact impedance ``d`` (``solimp``); the contact
            takes ~``d`` of the plate's own spring force on top of the sensor law, so keep it small.
        servo_kp_scale: ``servo="actuators"``: factor on the MJCF position-servo stiffness (cfw_learn defaults).
        contact_timeconst: ``servo="actuators"``: ``solref`` time constant of the tip–plate contact (s), >= 2 steps.
        nconmax: Contact buffer per world (Warp).
        gravity: Gravity on (the tool weight then loads the ``ft`` sensor; ``contact`` is unaffected).
        sensor: ``"contact"`` (the tip–plate contact wrench: an F/T sensor with ideal tool weight and inertia
            compensation) or ``"ft"`` (MuJoCo's wrist force/torque sensor, tool inertia included; actuators only).
    """

    servo: str = "model"
    backend: str = "warp"
    timestep: float = 0.00025
    plate_mass: float = 2.0
    contact_impedance: float = 1e-3
    servo_kp_scale: float = 30.0
    contact_timeconst: float = 0.002
    nconmax: int = 8
    gravity: bool = False
    sensor: str = "contact"

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        check(self.servo in MUJOCO_SERVOS, "mujoco.servo", self.servo, f"one of {MUJOCO_SERVOS}")
        check(self.backend in MUJOCO_BACKENDS, "mujoco.backend", self.backend, f"one of {MUJOCO_BACKENDS}")
        _pos("mujoco.timestep", self.timestep)
        _pos("mujoco.plate_mass", self.plate_mass)
        _pos("mujoco.servo_kp_scale", self.servo_kp_scale)
        check(_fin(self.contact_impedance) and 1e-4 <= self.contact_impedance <= 0.1, "mujoco.contact_impedance",
              self.contact_impedance, "in [1e-4, 0.1]")  # fmt: skip
        check(
            _fin(self.contact_timeconst) and self.contact_timeconst >= 2 * self.timestep,
            "mujoco.contact_timeconst",
            self.contact_timeconst,
            f">= 2 timesteps = {2 * self.timestep} s",
        )
        check(isinstance(self.nconmax, int) and self.nconmax >= 1, "mujoco.nconmax", self.nconmax, "an integer >= 1")
        check(self.sensor in ("contact", "ft"), "mujoco.sensor", self.sensor, "'contact' or 'ft'")
        check(self.sensor == "contact" or self.servo == "actuators", "mujoco.sensor", self.sensor,
              "'contact' with servo='model' (the prescribed arm has no wrist dynamics); 'ft' needs "
              "servo='actuators'")  # fmt: skip


@dataclass
class ContactEnvConfig(Config):
    """``cfw/ContactImpedance-v0``: press the tool on an environment, hold a force, follow a path.

    Attributes:
        plant: ``"analytic"`` (1-DOF §3.3 model along the normal) or ``"mujoco"`` (6-DOF KR10, MuJoCo Warp).
        action_mode: ``"fixed"`` (the first action of an episode sets its parameters), ``"variable"`` (every
            action sets them) or ``"residual"`` (every cycle: the ``schedule`` parameters at the world's
            ``K_e`` plus ``residual_scale`` × the action, in action units, clipped to ``[-1, 1]``).
        schedule: Gain schedule of the ``residual`` mode: rows ``(log10 K_e, *log10 parameters)`` (the five of
            :data:`PARAM_NAMES`, within ``bounds``); a world uses the row nearest its ``log10 K_e``.
        residual_scale: Action units of the parameter change per unit of a ``residual`` action (> 0).
        profile: Force reference: ``"step"``, ``"ramp"``, ``"sine"`` or ``"random"`` (one of the three per
            episode).
        target_force: ``[lo, hi]`` of the target force (N), uniform per episode.
        ramp_time: Ramp duration of the ``ramp`` profile (s).
        sine_amplitude: Amplitude of the ``sine`` profile as a fraction of the target.
        sine_frequency: Frequency of the ``sine`` profile (Hz).
        path_speed: Speed of the desired tcp along the surface (m/s).
        episode_seconds: Episode length (s); truncation after ``episode_seconds / controller.cycle`` steps.
        tool: Tool preset on the F/T sensor.
        controller: The :class:`~controllers.ComplianceConfig` of the one controller every world steps: its
            ``cycle`` is the control cycle of the cell (RSI: 4 ms), and mapping, integrator (default here:
            semi-implicit Euler, one evaluation per cycle), substitution and the other numerics are its own.
            The env writes the gains every step (the action and ``lateral``; the rotational inertia is
            ``lateral.inertia``), so ``controller.gains`` is not used. Gains and wrenches are in the tool frame
            (the normal is tool z) and bad input holds the world (``on_bad_input="hold"``: no host sync).
        observe_stiffness: Put ``log10 K_e`` into the observation (a known material), on a fixed scale:
            ``(log10 K_e − 5) / 2`` (1e3 → −1, 1e7 → +1 N/m) whatever ``environment.stiffness`` is.
        invalid_action: ``"raise"`` (``ValueError`` on NaN/inf actions) or ``"clip"`` (NaN → the range centre,
            ±inf → the bounds; counted in ``info["invalid_action"]``). Finite actions are always clipped to
            ``[-1, 1]``.
        autoreset_mode: Vector env: ``"next_step"`` (gymnasium's default, which its ``NormalizeObservation``
            requires) or ``"same_step"`` (final obs in ``info``; the SB3 adapter's).
        sensor: F/T sensor model.
        servo: Joint-servo model (both plants).
        environment: Environment stiffness range and its mass/damping.
        reward: Reward weights and limits.
        bounds: Action → parameter ranges.
        lateral: Fixed lateral impedance.
        mujoco: MuJoCo plant options.
    """

    plant: str = "analytic"
    action_mode: str = "fixed"
    profile: str = "step"
    target_force: tuple[float, float] = (20.0, 20.0)
    ramp_time: float = 0.2
    sine_amplitude: float = 0.25
    sine_frequency: float = 2.0
    path_speed: float = 0.02
    episode_seconds: float = 1.0
    tool: str = "sander"
    controller: ComplianceConfig = field(default_factory=_env_controller)
    observe_stiffness: bool = True
    schedule: tuple[tuple[float, ...], ...] = ()
    residual_scale: float = 0.25
    invalid_action: str = "raise"
    autoreset_mode: str = "next_step"
    sensor: SensorConfig = field(default_factory=SensorConfig)
    servo: ServoConfig = field(default_factory=ServoConfig)
    environment: EnvironmentConfig = field(default_factory=EnvironmentConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    bounds: ImpedanceBounds = field(default_factory=ImpedanceBounds)
    lateral: LateralConfig = field(default_factory=LateralConfig)
    mujoco: MujocoConfig = field(default_factory=MujocoConfig)

    @property
    def cycle(self) -> float:
        """The control cycle (s): ``controller.cycle``."""
        return self.controller.cycle

    @property
    def integrator(self) -> str:
        """``controller.integrator``."""
        return self.controller.integrator

    @property
    def mapping(self) -> str:
        """``controller.mapping``."""
        return self.controller.mapping

    @property
    def force_substitution(self) -> bool:
        """``controller.force_substitution``."""
        return self.controller.force_substitution

    @property
    def max_steps(self) -> int:
        """Steps per episode."""
        return max(1, round(self.episode_seconds / self.cycle))

    @property
    def substeps(self) -> int:
        """Sensor samples per control cycle (both plants; the MuJoCo plant steps whole physics steps per sample)."""
        return max(1, round(self.cycle * self.sensor.rate))

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field and value."""
        super().validate()
        check(self.plant in PLANTS, "plant", self.plant, f"one of {PLANTS}")
        check(self.action_mode in ACTION_MODES, "action_mode", self.action_mode, f"one of {ACTION_MODES}")
        check(self.profile in PROFILES, "profile", self.profile, f"one of {PROFILES}")
        _range("target_force", self.target_force)
        for k in ("ramp_time", "sine_frequency", "episode_seconds"):
            _pos(k, getattr(self, k))
        check(
            _fin(self.sine_amplitude) and 0 <= self.sine_amplitude < 1,
            "sine_amplitude",
            self.sine_amplitude,
            "in [0, 1)",
        )
        check(_fin(self.path_speed) and self.path_speed >= 0, "path_speed", self.path_speed, ">= 0 m/s")
        check(self.tool in TOOLS, "tool", self.tool, f"one of {sorted(TOOLS)}")
        c = self.controller
        check(isinstance(c, ComplianceConfig), "controller", type(c).__name__, "a controllers.ComplianceConfig")
        for k in ("gains_frame", "wrench_frame"):
            check(getattr(c, k) == "tool", f"controller.{k}", getattr(c, k), "'tool' (the normal is tool z)")
        check(c.on_bad_input == "hold", "controller.on_bad_input", c.on_bad_input, "'hold' (worlds are held, no sync)")
        _pos("residual_scale", self.residual_scale)
        rows_ok = all(len(r) == 1 + len(PARAM_NAMES) and _fin(*r) for r in self.schedule)
        check(rows_ok, "schedule", self.schedule, f"rows (log10 K_e, {', '.join(PARAM_NAMES)}) of finite numbers")
        for r in self.schedule:
            for j, n in enumerate(PARAM_NAMES):
                lo, hi = getattr(self.bounds, n)
                ok = lo - 1e-9 <= r[1 + j] <= hi + 1e-9
                check(ok, f"schedule ({n})", r[1 + j], f"within bounds.{n} [{lo}, {hi}]")
        check(self.action_mode != "residual" or len(self.schedule) > 0, "schedule", self.schedule,
              "at least one row with action_mode='residual'")  # fmt: skip
        check(self.invalid_action in ("raise", "clip"), "invalid_action", self.invalid_action, "'raise' or 'clip'")
        check(self.autoreset_mode in AUTORESET, "autoreset_mode", self.autoreset_mode, f"one of {AUTORESET}")
        n = self.cycle * self.sensor.rate
        check(abs(n - round(n)) < 1e-9 * n and round(n) >= 1, "sensor.rate", self.sensor.rate,
              f"an integer number of samples per cycle of {self.cycle} s")  # fmt: skip
        if self.plant == "mujoco":
            mc = self.mujoco
            k = 1.0 / (self.sensor.rate * mc.timestep)
            check(abs(k - round(k)) < 1e-9 * k and round(k) >= 1, "mujoco.timestep", mc.timestep,
                  f"a whole number of physics steps per sensor sample of {1 / self.sensor.rate} s")  # fmt: skip
            w = math.sqrt((self.sensor.stiffness + self.environment.stiffness[1]) / mc.plate_mass)
            check(mc.servo != "model" or mc.timestep * w <= 1.0, "mujoco.timestep", mc.timestep,
                  f"<= {1 / w:.3g} s: timestep · sqrt((K_s + K_e,max) / plate_mass) <= 1 for the contact matched to "
                  "the sensor")  # fmt: skip
        check(self.environment.changes == 0 or self.plant == "analytic", "environment.changes",
              self.environment.changes, "0 with plant='mujoco' (material changes: analytic plant)")  # fmt: skip
        check(self.environment.changes < self.max_steps, "environment.changes", self.environment.changes,
              f"fewer than the episode's {self.max_steps} cycles")  # fmt: skip
        check(
            self.reward.force_limit > self.target_force[1],
            "reward.force_limit",
            self.reward.force_limit,
            f"> the largest target force {self.target_force[1]} N",
        )


def default_config(**overrides) -> ContactEnvConfig:
    """``ContactEnvConfig()`` with keyword overrides of top-level fields, validated."""
    import dataclasses

    cfg = dataclasses.replace(ContactEnvConfig(), **overrides)
    cfg.validate()
    return cfg
