"""A learned car policy driving a multibody car in a physics engine (PyBullet).

The paper runs its car policy, learned on the bicycle model

    y' = (v0 + v) sin a,  v' = u1,  a' = (v0 + v) b / L,  b' = u2

(lateral deviation y, speed v relative to v0, heading a, b = tan(steering)),
on a much richer simulated car (Webots). Here the car is pybullet_data's
racecar (the MIT RACECAR, a 1:10 model car with two steering hinges, four
wheel joints and contact friction) scaled by ``globalScaling`` so that its
wheelbase, measured from the URDF's joint frames, equals L; its masses are
scaled to a full-size car. Each control period the controller

1. reads the sensors: position (GPS, Gaussian noise), heading (compass), speed
   along the heading, steering (the hinge angles, through the Ackermann
   geometry back to the bicycle's b), all seeded;
2. forms the state against the road's reference curve: lateral deviation and
   heading error relative to the closest point of the centre line and its
   tangent (a straight line, or a circular arc);
3. evaluates the policy u = sat_U(Theta phi(x)); its inputs are rates
   (acceleration, rate of tan(steering)), so they are integrated over the
   period into a speed command and a steering command, clipped to what the
   car can do;
4. applies them through the engine's motors: velocity control on all four
   wheels (each at the speed that rolls it without slip about the turning
   centre, an electronic differential), position control on the two steering
   hinges (Ackermann angles for the commanded b).

Bullet's default velocity damping (0.04 per link and step) is switched off:
with it the car stalls at 9.5 m/s under full wheel torque.

The goal band is judged on the simulator's true state, not the noisy
measurement. :func:`bicycle_run` integrates the bicycle model on the same road
from the same initial state (the model the policy was verified on, when the
road is straight), so the two can be compared.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .basis import Policy
from .errors import BadInput

PHYSICS_HZ = 240


# --- the policy's car ---------------------------------------------------------------------


@dataclass(frozen=True)
class CarModel:
    """The bicycle model a car policy was learned on, read off its problem."""

    v0: float  # reference speed, m/s
    wheelbase: float  # L, m
    u_lo: tuple[float, float]
    u_hi: tuple[float, float]
    goal_lo: tuple[float, ...]
    goal_hi: tuple[float, ...]
    initial_lo: tuple[float, ...]
    initial_hi: tuple[float, ...]
    domain_lo: tuple[float, ...]
    domain_hi: tuple[float, ...]
    horizon: float


def car_model(policy: Policy) -> CarModel:
    """The policy's problem must be the bicycle model (4 states, 2 inputs), else BadInput.

    v0 and L are read from the dynamics (y' at a = pi/2, a' at b = 1), then the whole
    right-hand side is compared with the bicycle model at random points.
    """
    p = policy.problem
    where = f"problem {p.name!r}"
    if (p.n, p.m) != (4, 2):
        raise BadInput(f"{where} has {p.n} states and {p.m} inputs: drive needs a car policy "
                       "with the states [y, v, a, b] and the inputs [acceleration, steering rate]")

    def rhs(x, u):
        return p.rhs(np.asarray([x], float), np.asarray([u], float))[0]

    with np.errstate(all="ignore"):
        v0 = float(rhs([0, 0, math.pi / 2, 0], [0, 0])[0])
        turn = float(rhs([0, 0, 0, 1], [0, 0])[2])
        ok = math.isfinite(v0) and v0 > 0 and math.isfinite(turn) and turn > 0
        L = v0 / turn if ok else float("nan")
        rng = np.random.default_rng(0)
        for _ in range(20) if ok else ():
            x = rng.uniform(-1, 1, 4)
            u = rng.uniform(-1, 1, 2)
            V = v0 + x[1]
            want = np.array([V * math.sin(x[2]), u[0], V * x[3] / L, u[1]])
            if not np.allclose(rhs(x, u), want, rtol=1e-9, atol=1e-9):
                ok = False
    if not ok:
        raise BadInput(f"{where} is not the bicycle car model y' = (v0+v) sin a, v' = u1, "
                       "a' = (v0+v) b / L, b' = u2 (states [y, v, a, b] in this order)")
    if not p.domain.lower[1] + v0 > 0:
        raise BadInput(f"{where}: the domain allows a speed v0 + v <= 0")
    return CarModel(v0, L, tuple(p.input_box.lo), tuple(p.input_box.hi), tuple(p.goal_set.lo),
                    tuple(p.goal_set.hi), tuple(p.initial_set.lo), tuple(p.initial_set.hi),
                    tuple(p.domain.lo), tuple(p.domain.hi), float(p.horizon))


# --- roads ----------------------------------------------------------------------------------


def wrap(angle):
    """An angle in (-pi, pi]."""
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class Road:
    """A centre line from the origin along +x: straight, or an arc turning left.

    The arc (radius R) has its centre at (0, R). The lateral deviation y is positive
    to the left of the direction of travel, the heading error a is the yaw minus the
    tangent's direction at the closest point of the centre line.
    """

    kind: str  # "straight" or "curve"
    radius: float = math.inf

    def __post_init__(self):
        if self.kind not in ("straight", "curve"):
            raise BadInput(f"unknown road {self.kind!r} (straight or curve)")
        if self.kind == "curve" and not (math.isfinite(self.radius) and self.radius > 0):
            raise BadInput(f"the curve's radius must be a positive number of metres, got "
                           f"{self.radius}")

    @property
    def curvature(self) -> float:
        return 0.0 if self.kind == "straight" else 1.0 / self.radius

    def frame(self, px, py, yaw):
        """(lateral deviation, heading error, arc length) of a pose (arrays allowed)."""
        px, py, yaw = np.asarray(px, float), np.asarray(py, float), np.asarray(yaw, float)
        if self.kind == "straight":
            return py, wrap(yaw), px
        R = self.radius
        dx, dy = px, py - R
        phi = np.arctan2(dy, dx)  # the closest point is at angle phi on the circle
        y = R - np.hypot(dx, dy)
        tangent = phi + math.pi / 2
        s = R * wrap(phi + math.pi / 2)
        return y, wrap(yaw - tangent), s

    def pose(self, y: float, a: float, s: float = 0.0) -> tuple[float, float, float]:
        """The pose (x, y, yaw) at arc length s, lateral offset y and heading error a."""
        if self.kind == "straight":
            return s, y, a
        R = self.radius
        phi = s / R - math.pi / 2
        r = R - y
        return r * math.cos(phi), R + r * math.sin(phi), phi + math.pi / 2 + a

    def offset(self, y: float, length: float, points: int = 400) -> np.ndarray:
        """The line at lateral offset y from the centre line (a road edge)."""
        s = np.linspace(-0.1 * length, length, points)
        return np.array([self.pose(y, 0.0, si)[:2] for si in s])


# --- settings and results -----------------------------------------------------------------


@dataclass(frozen=True)
class DriveSettings:
    period: float = 0.05  # control period, s
    physics_hz: int = PHYSICS_HZ
    duration: float = 15.0  # simulated seconds per run
    gps_sigma: float = 0.05  # m, per coordinate
    heading_sigma: float = 0.005  # rad
    speed_sigma: float = 0.05  # m/s
    steer_sigma: float = 0.001  # rad, per hinge encoder
    friction: float = 1.0  # tyre-road friction coefficient
    mass: float = 1500.0  # kg, the whole car
    max_steer: float = 1.0  # rad, the URDF's steering hinge limit (inner wheel)

    def __post_init__(self):
        for name in ("period", "duration", "friction", "mass", "max_steer"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise BadInput(f"{name} must be a positive number, got {v}")
        for name in ("gps_sigma", "heading_sigma", "speed_sigma", "steer_sigma"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise BadInput(f"{name} must be a number >= 0, got {v}")
        if not (isinstance(self.physics_hz, int) and 60 <= self.physics_hz <= 10_000):
            raise BadInput(f"physics_hz must be an integer in [60, 10000], got {self.physics_hz}")
        ratio = self.period * self.physics_hz
        if not (ratio >= 1 - 1e-9 and abs(ratio - round(ratio)) < 1e-6):
            raise BadInput(f"the control period {self.period} s must be a whole number of "
                           f"physics steps (1/{self.physics_hz} s)")
        if self.duration / self.period > 10**6:
            raise BadInput("duration / period is too many control steps (at most 10^6)")

    @property
    def substeps(self) -> int:
        return max(1, round(self.period * self.physics_hz))


@dataclass(frozen=True)
class Run:
    """One run: per control step the true and the measured state [y, v, a, b], the
    saturated policy inputs, the world path; the goal verdict on the true state."""

    x0: np.ndarray  # the initial state drawn from I (after the physical clip)
    times: np.ndarray
    states: np.ndarray  # true state (simulator ground truth)
    measured: np.ndarray  # what the policy saw
    inputs: np.ndarray  # the policy's saturated rates
    commands: np.ndarray  # integrated [speed, b] commands
    path: np.ndarray  # world (x, y) of the rear-axle midpoint
    goal_lo: np.ndarray
    goal_hi: np.ndarray
    saturated: np.ndarray = field(default=None)  # (steps, 2) bool: input at a bound
    slip: np.ndarray = field(default=None)  # rear-axle side-slip angle, rad

    @property
    def entered_at(self) -> float | None:
        return goal_times(self.times, self.states, self.goal_lo, self.goal_hi)[0]

    @property
    def kept_from(self) -> float | None:
        return goal_times(self.times, self.states, self.goal_lo, self.goal_hi)[1]

    @property
    def ok(self) -> bool:
        return self.kept_from is not None

    @property
    def max_deviation(self) -> float:
        return float(np.max(np.abs(self.states[:, 0])))

    def tail(self, seconds: float = 3.0) -> dict:
        """Mean and largest |.| of the true state over the last seconds."""
        k = self.times >= self.times[-1] - seconds
        return {"mean": [float(v) for v in self.states[k].mean(axis=0)],
                "max_abs": [float(v) for v in np.abs(self.states[k]).max(axis=0)]}


def goal_times(times, states, lo, hi) -> tuple[float | None, float | None]:
    """(first time in G, the time from which the state stays in G to the end or None)."""
    inside = np.all((states >= lo) & (states <= hi), axis=1)
    k = np.flatnonzero(inside)
    entered = float(times[k[0]]) if k.size else None
    if not inside[-1]:
        return entered, None
    out = np.flatnonzero(~inside)
    return entered, float(times[0 if out.size == 0 else out[-1] + 1])


# --- the engine -------------------------------------------------------------------------------


def _pybullet():
    try:
        import pybullet
        import pybullet_data
    except ImportError:
        raise BadInput("pybullet is not installed: pip install 'fpl-verify[sim]' "
                       "(or pip install pybullet)") from None
    return pybullet, pybullet_data


_REAR, _FRONT, _HINGES = ("left_rear_wheel_joint", "right_rear_wheel_joint"), \
    ("left_front_wheel_joint", "right_front_wheel_joint"), \
    ("left_steering_hinge_joint", "right_steering_hinge_joint")
URDF = "racecar/racecar.urdf"


@dataclass(frozen=True)
class Geometry:
    """The racecar URDF measured from its joint frames (unscaled), and the scale to L."""

    wheelbase: float  # rear axle to steering hinges, URDF units
    track: float  # between the steering hinges
    wheel_radius: float
    scale: float


class Vehicle:
    """The scaled racecar in a DIRECT-mode PyBullet world (no GUI), one run at a time."""

    def __init__(self, model: CarModel, settings: DriveSettings):
        self.p, self.data = _pybullet()
        self.model, self.s = model, settings
        self.cid = self.p.connect(self.p.DIRECT)
        self.geometry = self._measure()
        self.r_eff = None  # effective rolling radius, calibrated on a straight drive
        self.r_eff = self._calibrate()

    def close(self) -> None:
        if self.cid is not None:
            self.p.disconnect(physicsClientId=self.cid)
            self.cid = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    # -- the world

    def _joints(self, body) -> dict[str, int]:
        p = self.p
        return {p.getJointInfo(body, j, physicsClientId=self.cid)[1].decode(): j
                for j in range(p.getNumJoints(body, physicsClientId=self.cid))}

    def _measure(self) -> Geometry:
        p = self.p
        p.resetSimulation(physicsClientId=self.cid)
        p.setAdditionalSearchPath(self.data.getDataPath(), physicsClientId=self.cid)
        body = p.loadURDF(URDF, flags=p.URDF_USE_IMPLICIT_CYLINDER, physicsClientId=self.cid)
        j = self._joints(body)
        info = {n: p.getJointInfo(body, j[n], physicsClientId=self.cid) for n in _REAR + _HINGES}
        rear = np.mean([info[n][14] for n in _REAR], axis=0)
        hinge = np.array([info[n][14] for n in _HINGES])
        wheelbase = float(np.mean(hinge[:, 0]) - rear[0])
        track = float(abs(hinge[0, 1] - hinge[1, 1]))
        shape = p.getCollisionShapeData(body, j[_REAR[0]], physicsClientId=self.cid)[0]
        if shape[2] != p.GEOM_CYLINDER:
            raise BadInput(f"{URDF}: the wheels are not cylinders")
        radius = float(shape[3][1])  # a cylinder's (length, radius, ...)
        return Geometry(wheelbase, track, radius, self.model.wheelbase / wheelbase)

    def _world(self, x: float, y: float, yaw: float):
        p, s, g = self.p, self.s, self.geometry
        c = self.cid
        p.resetSimulation(physicsClientId=c)
        p.setAdditionalSearchPath(self.data.getDataPath(), physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(1.0 / s.physics_hz, physicsClientId=c)
        # an unbounded ground plane (pybullet_data's plane.urdf ends 100 m out)
        ground = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        plane = p.createMultiBody(0, ground, physicsClientId=c)
        p.changeDynamics(plane, -1, lateralFriction=1.0, physicsClientId=c)
        orn = p.getQuaternionFromEuler([0, 0, yaw])
        # true cylinders for the wheels (else a convex mesh: a polygonal wheel that bumps)
        body = p.loadURDF(URDF, [x, y, 0.0], orn, globalScaling=g.scale,
                          flags=p.URDF_USE_IMPLICIT_CYLINDER, physicsClientId=c)
        links = range(-1, p.getNumJoints(body, physicsClientId=c))
        total = sum(p.getDynamicsInfo(body, k, physicsClientId=c)[0] for k in links)
        k = s.mass / total  # full-size masses and inertias, same distribution
        for link in links:
            m, _, inertia = p.getDynamicsInfo(body, link, physicsClientId=c)[:3]
            # no artificial velocity damping (Bullet's default 0.04 per link brakes the
            # spinning wheels: the car could not exceed 9.5 m/s)
            p.changeDynamics(body, link, mass=m * k, localInertiaDiagonal=[i * k for i in inertia],
                             linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                             physicsClientId=c)
        j = self._joints(body)
        self.body, self.rear = body, [j[n] for n in _REAR]
        self.front, self.hinges = [j[n] for n in _FRONT], [j[n] for n in _HINGES]
        for w in self.rear + self.front:
            # the product with the plane's 1.0 is the tyre-road coefficient
            p.changeDynamics(body, w, lateralFriction=s.friction, physicsClientId=c)
            p.setJointMotorControl2(body, w, p.VELOCITY_CONTROL, targetVelocity=0, force=0,
                                    physicsClientId=c)
        # a wheel torque for about 0.5 g over four wheels, and a stiff steering servo
        self.wheel_torque = 0.125 * s.mass * 9.81 * g.wheel_radius * g.scale
        self.steer_force = 50.0 * s.mass

    def _set_speed(self, speed: float) -> None:
        p, c = self.p, self.cid
        omega = speed / (self.r_eff or self.geometry.wheel_radius * self.geometry.scale)
        yaw = p.getEulerFromQuaternion(p.getBasePositionAndOrientation(
            self.body, physicsClientId=c)[1])[2]
        p.resetBaseVelocity(self.body, [speed * math.cos(yaw), speed * math.sin(yaw), 0],
                            [0, 0, 0], physicsClientId=c)
        for w in self.rear + self.front:
            p.resetJointState(self.body, w, 0.0, omega, physicsClientId=c)

    def _calibrate(self) -> float:
        """The rolling radius v / omega on a straight drive at v0 (contact and the
        polygonal wheel make it differ from the URDF's radius by a few percent)."""
        self._world(0.0, 0.0, 0.0)
        self._settle()
        r0 = self.geometry.wheel_radius * self.geometry.scale
        self._set_speed(self.model.v0)
        speeds = []
        for k in range(int(3.0 * self.s.physics_hz)):
            self._apply(self.model.v0, 0.0)
            self.p.stepSimulation(physicsClientId=self.cid)
            if k >= self.s.physics_hz:
                speeds.append(self._true()[3])
        return float(np.mean(speeds) / (self.model.v0 / r0))

    def _settle(self) -> None:
        for _ in range(self.s.physics_hz // 4):
            self._apply(0.0, 0.0)
            self.p.stepSimulation(physicsClientId=self.cid)

    # -- actuators and sensors

    def ackermann(self, b: float) -> tuple[float, float]:
        """Hinge angles (left, right) for the bicycle's b = tan(steering): each front
        wheel turns about the same centre, on the rear axle at distance L / b."""
        q = b * self.geometry.track / (2 * self.geometry.wheelbase)
        return math.atan(b / (1 - q)), math.atan(b / (1 + q))

    def bicycle_b(self, left: float, right: float) -> float:
        """The inverse of :meth:`ackermann`, averaged over both hinges."""
        q = self.geometry.track / (2 * self.geometry.wheelbase)
        tl, tr = math.tan(left), math.tan(right)
        return 0.5 * (tl / (1 + tl * q) + tr / (1 - tr * q))

    @property
    def b_limit(self) -> float:
        """The largest |b| whose inner wheel stays within the hinge limit."""
        t = math.tan(self.s.max_steer)
        return t / (1 + t * self.geometry.track / (2 * self.geometry.wheelbase))

    def wheel_speeds(self, speed: float, b: float) -> list[float]:
        """Angular velocities (rear left, rear right, front left, front right) that roll
        every wheel without slip about the turning centre of the bicycle's b at the
        rear axle's speed (an electronic differential: all four wheels driven)."""
        g = self.geometry
        q = b * g.track / (2 * g.wheelbase)
        r = self.r_eff or g.wheel_radius * g.scale
        rear = [abs(1 - q), abs(1 + q)]
        front = [math.hypot(b, 1 - q), math.hypot(b, 1 + q)]
        return [speed * k / r for k in rear + front]

    def _apply(self, speed: float, b: float) -> None:
        p, c, body = self.p, self.cid, self.body
        for w, omega in zip(self.rear + self.front, self.wheel_speeds(speed, b)):
            p.setJointMotorControl2(body, w, p.VELOCITY_CONTROL, targetVelocity=omega,
                                    force=self.wheel_torque, physicsClientId=c)
        for h, angle in zip(self.hinges, self.ackermann(b)):
            p.setJointMotorControl2(body, h, p.POSITION_CONTROL, targetPosition=angle,
                                    force=self.steer_force, physicsClientId=c)

    def _true(self) -> tuple[float, float, float, float, float]:
        """(x, y, yaw, speed along the heading, b from the hinges), ground truth."""
        p, c, body = self.p, self.cid, self.body
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=c)
        vel = p.getBaseVelocity(body, physicsClientId=c)[0]
        yaw = p.getEulerFromQuaternion(orn)[2]
        speed = vel[0] * math.cos(yaw) + vel[1] * math.sin(yaw)
        left, right = (p.getJointState(body, h, physicsClientId=c)[0] for h in self.hinges)
        return pos[0], pos[1], yaw, speed, self.bicycle_b(left, right)

    def _slip(self) -> float:
        """The rear axle's side-slip angle atan(lateral / forward velocity), rad; the
        kinematic bicycle model assumes it is 0 (the tyres roll without sliding)."""
        p, c, body = self.p, self.cid, self.body
        orn = p.getBasePositionAndOrientation(body, physicsClientId=c)[1]
        vx, vy, _ = p.getBaseVelocity(body, physicsClientId=c)[0]
        yaw = p.getEulerFromQuaternion(orn)[2]
        return math.atan2(-vx * math.sin(yaw) + vy * math.cos(yaw),
                          vx * math.cos(yaw) + vy * math.sin(yaw))

    def _measured(self, rng: np.random.Generator):
        p, c, body, s = self.p, self.cid, self.body, self.s
        x, y, yaw, speed, _ = self._true()
        left, right = (p.getJointState(body, h, physicsClientId=c)[0]
                       + rng.normal(0, s.steer_sigma) for h in self.hinges)
        return (x + rng.normal(0, s.gps_sigma), y + rng.normal(0, s.gps_sigma),
                yaw + rng.normal(0, s.heading_sigma), speed + rng.normal(0, s.speed_sigma),
                self.bicycle_b(left, right))

    # -- one run

    def run(self, policy: Policy, road: Road, x0, rng: np.random.Generator) -> Run:
        m, s = self.model, self.s
        y0, v0_rel, a0, b0 = (float(v) for v in x0)
        px, py, yaw = road.pose(y0, a0)
        self._world(px, py, yaw)
        self._settle()
        # the hinges to the initial steering before the car rolls
        for h, angle in zip(self.hinges, self.ackermann(b0)):
            self.p.resetJointState(self.body, h, angle, 0.0, physicsClientId=self.cid)
        speed_cmd, b_cmd = m.v0 + v0_rel, b0
        self._set_speed(speed_cmd)
        lo_u, hi_u = np.array(m.u_lo), np.array(m.u_hi)
        speed_lo, speed_hi = m.v0 + m.domain_lo[1], m.v0 + m.domain_hi[1]
        steps = int(round(s.duration / s.period))
        times = np.arange(steps + 1) * s.period
        true, meas = np.empty((steps + 1, 4)), np.empty((steps + 1, 4))
        inputs, cmds = np.empty((steps + 1, 2)), np.empty((steps + 1, 2))
        path, slip = np.empty((steps + 1, 2)), np.empty(steps + 1)
        for k in range(steps + 1):
            tx, ty, tyaw, tspeed, tb = self._true()
            yl, al, _ = road.frame(tx, ty, tyaw)
            true[k] = (yl, tspeed - m.v0, al, tb)
            path[k] = (tx, ty)
            slip[k] = self._slip()
            mx, my, myaw, mspeed, mb = self._measured(rng)
            yl, al, _ = road.frame(mx, my, myaw)
            meas[k] = (yl, mspeed - m.v0, al, mb)
            u = policy(meas[k][None, :])[0]
            inputs[k] = u
            cmds[k] = (speed_cmd, b_cmd)
            if k == steps:
                break
            # the rates integrated over the period into the commands, clipped to the car
            speed_cmd = float(np.clip(speed_cmd + u[0] * s.period, speed_lo, speed_hi))
            b_cmd = float(np.clip(b_cmd + u[1] * s.period, -self.b_limit, self.b_limit))
            for _ in range(s.substeps):
                self._apply(speed_cmd, b_cmd)
                self.p.stepSimulation(physicsClientId=self.cid)
        sat = (inputs <= lo_u + 1e-12) | (inputs >= hi_u - 1e-12)
        return Run(np.array([y0, v0_rel, a0, b0]), times, true, meas, inputs, cmds, path,
                   np.array(m.goal_lo), np.array(m.goal_hi), sat, slip)


def initial_states(model: CarModel, count: int, rng: np.random.Generator,
                   b_limit: float) -> tuple[np.ndarray, int]:
    """``count`` states uniform in I, b clipped to what the steering can do; the number clipped."""
    X = rng.uniform(model.initial_lo, model.initial_hi, size=(count, 4))
    clipped = int(np.sum(np.abs(X[:, 3]) > b_limit))
    X[:, 3] = np.clip(X[:, 3], -b_limit, b_limit)
    return X, clipped


# --- the bicycle model on the same road -----------------------------------------------------


@dataclass(frozen=True)
class BicycleRun:
    times: np.ndarray
    states: np.ndarray  # [y, v, a, b] in the road frame
    path: np.ndarray


def bicycle_run(policy: Policy, model: CarModel, road: Road, x0, duration: float,
                step: float = 0.01) -> BicycleRun:
    """The bicycle model in world coordinates with the policy evaluated continuously on
    the road-frame state (RK4): on the straight road this is the problem's own closed
    loop; on the curve the road's curvature enters through the frame."""
    y0, v, a0, b = (float(t) for t in x0)
    px, py, yaw = road.pose(y0, a0)
    w = np.array([px, py, yaw, model.v0 + v, b])
    lo, hi = np.array(model.u_lo), np.array(model.u_hi)

    def state(w):
        y, a, _ = road.frame(w[0], w[1], w[2])
        return np.array([float(y), w[3] - model.v0, float(a), w[4]])

    def f(w):
        u = np.clip(policy(state(w)[None, :])[0], lo, hi)
        V = w[3]
        return np.array([V * math.cos(w[2]), V * math.sin(w[2]), V * w[4] / model.wheelbase,
                         u[0], u[1]])

    steps = int(round(duration / step))
    W = np.empty((steps + 1, 5))
    W[0] = w
    for k in range(steps):
        k1 = f(w)
        k2 = f(w + 0.5 * step * k1)
        k3 = f(w + 0.5 * step * k2)
        k4 = f(w + step * k3)
        w = w + (step / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        W[k + 1] = w
    X = np.array([state(r) for r in W])
    return BicycleRun(np.arange(steps + 1) * step, X, W[:, :2].copy())


def curve_equilibrium(policy: Policy, model: CarModel, road: Road) -> np.ndarray | None:
    """Where the bicycle model settles on the road (a = 0, b = L kappa / (1 - kappa y),
    u = 0), by Newton from the origin; None if it does not converge."""
    kappa, L = road.curvature, model.wheelbase
    z = np.zeros(2)  # (y, v)

    def g(z):
        y, v = z
        b = L * kappa / (1 - kappa * y)
        return policy.raw(np.array([[y, v, 0.0, b]]))[0]

    for _ in range(50):
        r = g(z)
        J = np.empty((2, 2))
        for i in range(2):
            dz = np.zeros(2)
            dz[i] = 1e-7
            J[:, i] = (g(z + dz) - r) / 1e-7
        try:
            z = z - np.linalg.solve(J, r)
        except np.linalg.LinAlgError:
            return None
        if np.max(np.abs(g(z))) < 1e-12:
            break
    y, v = z
    return np.array([y, v, 0.0, L * kappa / (1 - kappa * y)])
