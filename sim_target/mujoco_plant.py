"""The MuJoCo plant of the virtual cabinet: the robot description, made real by a plant profile.
Design: docs/plant-mujoco-from-the-robot-description.md, plant-brake-as-dry-friction.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco
import numpy as np

from drivers.errors import ConfigError, PlantDivergedError
from hil.model.description import Payload, RobotDescription
from hil.model.urdf import to_urdf
from sim_target.elastic import ElasticJoint, ElasticPlant, ErrorUpdate, Harmonic, PlantOptions
from sim_target.plant import AxisCommand, AxisState, TcpPose
from sim_target.profile import PlantProfile, as_list

BRAKE_FACTOR = 3.0  # brake holding torque as a multiple of the axis' peak link torque


class MujocoPlant:
    """All axes of one robot; a ``sim_target.plant.RobotPlant`` (torque driven).

    Drive frame: a drive sees its motor as ``direction·N·q_m`` (rad at the rotor, ``q_m`` the
    motor-side hinge in link units) and commands the motor torque ``τ_motor`` (N·m); the
    link-side torque is ``direction·N·τ_motor``. The profile's joint zero offsets shift what the
    encoder counts: ``q_m,encoder = q_m − offset``. A powered-off axis is held by its brake.
    """

    torque_driven = True

    def __init__(self, robot: RobotDescription, profile: PlantProfile, *,
                 directions: Sequence[int], gear_ratios: Sequence[float],
                 cycle_time: float, start: Sequence[float] | None = None) -> None:
        n = robot.n_joints
        if profile.is_ideal:
            raise ConfigError("profile 'ideal' has no MuJoCo plant")
        if len(directions) != n or len(gear_ratios) != n:
            raise ConfigError(f"the cabinet has {len(directions)} axes, the robot {n} joints")
        for i, (gear, nominal) in enumerate(zip(gear_ratios, robot.gear_ratio, strict=True)):
            if not math.isclose(abs(gear), nominal, rel_tol=1e-9):
                raise ConfigError(f"axis {i + 1}: cabinet gear_ratio {gear} differs from the "
                                  f"robot description's {nominal}")
        substeps = round(cycle_time / profile.timestep)
        if substeps < 1 or not math.isclose(substeps * profile.timestep, cycle_time,
                                            rel_tol=1e-9):
            raise ConfigError(f"cycle time {cycle_time} s is not a whole number of plant "
                              f"substeps of {profile.timestep} s")
        self.n_axes = n
        self.profile = profile
        self._dir = np.asarray(directions, dtype=float)
        self._gear = np.asarray(robot.gear_ratio, dtype=float)
        rng = np.random.default_rng(profile.seed)
        if profile.payload is not None:
            p = profile.payload
            robot = robot.with_payload(Payload(p.mass, p.com, p.inertia))
        self.robot = robot
        spec = mujoco.MjSpec.from_string(to_urdf(robot))
        self.origin_deviation = rng.normal(0.0, profile.origin_sigma_mm * 1e-3, (n, 3))
        for i, name in enumerate(robot.link_names):
            body = spec.body(name)
            body.pos = np.asarray(body.pos) + self.origin_deviation[i]
        spec.body("tcp").add_site(name="tcp")
        # sensors of the true state, for logs and plots: TCP position and orientation, and per
        # joint the motor-side angle (the deflection hinges get theirs after augmentation)
        spec.add_sensor(name="tcp_pos", type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname="tcp")
        spec.add_sensor(name="tcp_quat", type=mujoco.mjtSensor.mjSENS_FRAMEQUAT,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname="tcp")
        for joint in robot.joints:
            spec.add_sensor(name=f"{joint.name}_motor", type=mujoco.mjtSensor.mjSENS_JOINTPOS,
                            objtype=mujoco.mjtObj.mjOBJ_JOINT, objname=joint.name)
        self.zero_offset = rng.normal(0.0, math.radians(profile.offset_sigma_deg), n)
        #: what each motor can give (N·m, motor side): rated torque × max_torque
        self.peak_torque = np.array([j.drive.rated_torque * j.drive.max_torque
                                     for j in robot.joints])
        peak = np.array([j.drive.rated_torque * j.drive.max_torque * j.drive.gear_ratio
                         for j in robot.joints])
        self._brake = BRAKE_FACTOR * peak
        options = PlantOptions(timestep=profile.timestep, substeps=substeps,
                               error_update=ErrorUpdate(profile.error_update))
        params = self._params(robot, profile)
        self._plant: ElasticPlant | RigidChain = (
            ElasticPlant.from_spec(spec, params, options) if profile.elastic
            else RigidChain(spec, params, options))
        self.model, self.data = self._plant.model, self._plant.data
        self._tcp = self.model.site("tcp").id
        self._torque = np.zeros(n)  # motor torque commanded (N·m, drive frame)
        self._noise = np.zeros(n)
        #: a torque from outside on each link (N·m, joint frame; fault injection: a collision)
        self.external_torque = np.zeros(n)
        self._noise_std = np.asarray(profile.disturbance_std or np.zeros(n))
        self._noise_a = math.exp(-cycle_time / profile.disturbance_time)
        self._rng = rng
        self._powered = np.zeros(n, dtype=bool)
        self._states: list[AxisState] | None = None  # state() of every axis, after a step
        self._truth: TcpPose | None = None  # tcp_truth() after a step
        self._plant.set_static(np.asarray(start if start is not None else robot.home))

    @staticmethod
    def _params(robot: RobotDescription, profile: PlantProfile) -> dict[str, ElasticJoint]:
        n = robot.n_joints
        zeros = [0.0] * n
        coulomb = as_list(profile.coulomb, robot.coulomb) if profile.friction else zeros
        viscous = as_list(profile.viscous, robot.viscous) if profile.friction else zeros
        breakaway = as_list(profile.breakaway, coulomb) if profile.friction else zeros
        stribeck = as_list(profile.stribeck_velocity, [0.02] * n)
        stiffness = as_list(profile.stiffness, robot.stiffness)
        damping = as_list(profile.damping, robot.damping)
        te = profile.transmission_error or tuple(() for _ in range(n))
        params = {}
        for i, joint in enumerate(robot.joints):
            params[joint.name] = ElasticJoint(
                gear_ratio=joint.drive.gear_ratio, rotor_inertia=joint.drive.rotor_inertia,
                stiffness=stiffness[i], damping=damping[i], coulomb=coulomb[i],
                viscous=viscous[i], breakaway=max(breakaway[i], coulomb[i]),
                stribeck_velocity=stribeck[i],
                transmission_error=tuple(Harmonic(h.order, h.amplitude, h.phase)
                                         for h in te[i]))
        return params

    # -- Plant ------------------------------------------------------------------------------
    def step(self, commands: Sequence[AxisCommand], dt: float) -> None:
        """One cycle: motor torques (drive frame, N·m) to link torques, substeps, checks."""
        torque = np.array([c.torque if c.powered else 0.0 for c in commands])
        self._powered = np.array([c.powered for c in commands])
        self._torque = torque
        if self._noise_std.any():
            a = self._noise_a
            self._noise = a * self._noise + math.sqrt(1 - a * a) * self._noise_std * \
                self._rng.standard_normal(self.n_axes)
        self._plant.set_brakes(~self._powered, self._brake)
        link = self._dir * self._gear * torque + self._noise + self.external_torque
        self._states, self._truth = None, None
        self._plant.step(link, max(1, round(dt / self.profile.timestep)))

    def state(self, axis: int) -> AxisState:
        """What the drive's encoder and current sensor see (motor side, drive frame); all axes
        are read at once after a step (six drives ask once each per cycle)."""
        if self._states is None:
            scale = self._dir * self._gear
            q = scale * (self._plant.motor_position() - self.zero_offset)
            v = scale * self._plant.motor_velocity()
            self._states = [AxisState(float(a), float(b), float(c))
                            for a, b, c in zip(q, v, self._torque, strict=True)]
        return self._states[axis]

    # -- ground truth -----------------------------------------------------------------------
    def tcp_truth(self) -> TcpPose:
        """The true TCP pose after the last step (world frame).

        ``mj_step`` leaves the kinematics of the state it started from in ``data``; they are
        recomputed here for the state it ended in, once per step (the virtual tracker and a
        session's figures both ask). The arrays are the caller's own copies.
        """
        if self._truth is None:
            mujoco.mj_kinematics(self.model, self.data)
            self._truth = TcpPose(self.data.site_xpos[self._tcp].copy(),
                                  self.data.site_xmat[self._tcp].reshape(3, 3).copy())
        return TcpPose(self._truth.position.copy(), self._truth.rotation.copy())

    def sensors(self) -> dict[str, np.ndarray]:
        """The plant's MuJoCo sensors by name (values of the state the last substep began
        with, as MuJoCo computes them inside ``mj_step``)."""
        out = {}
        for i in range(self.model.nsensor):
            sensor = self.model.sensor(i)
            adr, dim = int(sensor.adr[0]), int(sensor.dim[0])
            out[sensor.name] = self.data.sensordata[adr:adr + dim].copy()
        return out

    def link_angles(self) -> np.ndarray:
        """True link angles θ = q_m + δ (rad), shape (n_axes,)."""
        return self._plant.link_position().copy()

    def motor_angles(self) -> np.ndarray:
        """True motor-side angles q_m (rad, link units), without encoder offsets."""
        return self._plant.motor_position().copy()


class RigidChain:
    """The rigid robot (profile ``rigid``): one hinge per joint with armature ``J_m·N²``, a
    link-side torque actuator, no friction; the same integrator settings and checks as the
    elastic plant. Motor and link angle are the same."""

    def __init__(self, spec: mujoco.MjSpec, params: dict[str, ElasticJoint],
                 options: PlantOptions) -> None:
        spec = spec.copy()
        spec.option.timestep = options.timestep
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.option.noslip_iterations = options.noslip_iterations
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
        for name, p in params.items():
            joint = spec.joint(name)
            joint.armature = p.reflected_inertia
            joint.frictionloss, joint.damping = 0.0, [0.0, 0.0, 0.0]
            joint.solref_friction = [2 * options.timestep, 1.0]
            joint.solimp_friction = [0.9999, 0.9999, 0.001, 0.5, 2.0]
            spec.add_actuator(name=name, target=name,
                              trntype=mujoco.mjtTrn.mjTRN_JOINT, gear=[1, 0, 0, 0, 0, 0])
        self.options = options
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.names = tuple(params)
        self._q = np.array([self.model.joint(n).qposadr[0] for n in self.names])
        self._v = np.array([self.model.joint(n).dofadr[0] for n in self.names])
        self._act = np.array([self.model.actuator(n).id for n in self.names])
        self._warnings = self.data.warning.number.copy()

    def set_static(self, link_angles: np.ndarray) -> None:
        self.data.qpos[self._q], self.data.qvel[:] = link_angles, 0.0
        mujoco.mj_forward(self.model, self.data)

    def set_brakes(self, engaged: np.ndarray, holding_torque: np.ndarray) -> None:
        self.model.dof_frictionloss[self._v] = np.where(engaged, holding_torque, 0.0)

    def step(self, torque: np.ndarray, n_substeps: int) -> None:
        self.data.ctrl[self._act] = torque
        mujoco.mj_step(self.model, self.data, n_substeps)
        warnings = self.data.warning.number
        bad = not np.isfinite(self.data.qvel).all() or np.abs(self.data.qvel).max() > \
            self.options.max_velocity or (warnings != self._warnings).any()
        if bad:
            self._warnings = warnings.copy()
            raise PlantDivergedError(
                f"rigid plant diverged at t = {self.data.time:.4f} s (velocities "
                f"{np.array2string(self.data.qvel, precision=3)}, MuJoCo warnings "
                f"{warnings.tolist()})")

    def motor_position(self) -> np.ndarray:
        return self.data.qpos[self._q]

    def motor_velocity(self) -> np.ndarray:
        return self.data.qvel[self._v]

    def link_position(self) -> np.ndarray:
        return self.data.qpos[self._q]
