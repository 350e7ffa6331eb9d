"""A headless PyBullet sorting cell with a Franka Panda (from ``pybullet_data``).

Side effects live here: the physics client, bodies, motors and stepping. Moves
are joint-space trajectories (cubic time scaling, peak joint speed a set share
of each joint's URDF velocity limit) executed by the engine's position
controllers with the URDF effort limits as force limits, under gravity. Every
physics step is measured: mechanical power sum_j |tau_j * qdot_j|, joint speed
and torque peaks, TCP speed and path, and contacts of the arm with anything but
the item it carries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.layouts import Layout

ARM_JOINTS = list(range(7))
FINGERS = [9, 10]
TCP_LINK = 11
FINGER_OPEN = 0.04
HOME = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
# 120 Hz with 20 solver iterations: 2.5x faster than PyBullet's 240 Hz / 50 and, on
# this cell, the same joules per pick within 0.5 % (measured; see the closing notes).
TIMESTEP = 1.0 / 120.0
SOLVER_ITERATIONS = 20
# Softer than PyBullet's defaults: tracks the planned trajectory without the
# controller slamming into the effort limits (which would book phantom joules).
POSITION_GAIN = 0.1
VELOCITY_GAIN = 1.0
SETTLE_STEPS = int(0.5 / TIMESTEP)
TRACE_EVERY = 6  # TCP (x, y) kept at 20 Hz for the report's top view
TRAVEL_Z = 0.40
PICK_Z = 0.12
BIN_HEIGHT = 0.12
ITEM_SIDE = 0.05


@dataclass(frozen=True)
class Limits:
    """Safety and motion limits (all configurable in ``[sim]``).

    Attributes
    ----------
    speed_factor : float
        Share of each joint's URDF velocity limit used for planning, (0, 1].
    tcp_speed_limit : float or None
        Peak TCP speed allowed, m/s (e.g. 0.25 for collaborative operation);
        None for a fenced cell.
    reach_tolerance : float
        Largest TCP position error accepted at a waypoint, metres.
    max_steps_per_move : int
        Step budget of one move (trajectory plus settling); nothing hangs.
    torque_margin : float
        A joint torque above this share of its URDF effort limit is a violation.
    """

    speed_factor: float = 0.5
    tcp_speed_limit: float | None = None
    reach_tolerance: float = 0.02
    max_steps_per_move: int = 1200
    torque_margin: float = 1.0


class Cell:
    """The simulated cell: floor, arm at the origin, bins from a layout."""

    def __init__(self, layout: Layout, limits: Limits) -> None:
        import pybullet_data

        from audit.core.tf_quiet import quiet_import

        p = quiet_import("pybullet")

        self.p = p
        self.client = p.connect(p.DIRECT)
        self.layout = layout
        self.limits = limits
        cid = self.client
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setTimeStep(TIMESTEP, physicsClientId=cid)
        p.setPhysicsEngineParameter(numSolverIterations=SOLVER_ITERATIONS, physicsClientId=cid)
        self.plane = p.loadURDF("plane.urdf", physicsClientId=cid)
        # Self-collision is off: IK waypoints keep the arm in one elbow-up family, and
        # checking it would triple the cost of each physics step.
        self.robot = p.loadURDF("franka_panda/panda.urdf", [0, 0, 0], useFixedBase=True,
                                physicsClientId=cid)
        info = [p.getJointInfo(self.robot, j, physicsClientId=cid) for j in ARM_JOINTS]
        self.lower = np.array([i[8] for i in info])
        self.upper = np.array([i[9] for i in info])
        self.effort = np.array([i[10] for i in info])
        self.vmax = np.array([i[11] for i in info])
        for j, q in zip(ARM_JOINTS, HOME):
            p.resetJointState(self.robot, j, q, physicsClientId=cid)
        for j in FINGERS:
            p.resetJointState(self.robot, j, FINGER_OPEN, physicsClientId=cid)
        # Fingers are held open: left free they swing with every move and carry the
        # stream's history from cycle to cycle.
        p.setJointMotorControlArray(self.robot, FINGERS, p.POSITION_CONTROL,
                                    targetPositions=[FINGER_OPEN] * 2, forces=[20.0] * 2,
                                    physicsClientId=cid)
        half = layout.bin_side_m / 2
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[half, half, BIN_HEIGHT / 2],
                                       physicsClientId=cid)
        self.bins = {}
        for name, (x, y) in layout.bins_m().items():
            self.bins[name] = p.createMultiBody(0, shape, -1, [x, y, BIN_HEIGHT / 2],
                                                physicsClientId=cid)
        # The engine makes no contacts between static bodies, so a bin placed inside the
        # arm's fixed base is found by a distance query once, here.
        self.static_collisions = sorted(
            name for name, body in self.bins.items()
            if p.getClosestPoints(self.robot, body, 0.0, physicsClientId=cid))
        self.down = p.getQuaternionFromEuler([math.pi, 0, 0])
        self.q = np.array(HOME)
        self.goal = self.q.copy()  # the pose the controller holds between moves

    def close(self) -> None:
        self.p.disconnect(self.client)

    def state(self) -> np.ndarray:
        """The arm's joint angles (what the next move starts from)."""
        return self.q.copy()

    def set_state(self, q: np.ndarray) -> None:
        """Put the arm at joint angles ``q``, at rest."""
        for j, v in zip(ARM_JOINTS, q):
            self.p.resetJointState(self.robot, j, float(v), 0.0, physicsClientId=self.client)
        for j in FINGERS:
            self.p.resetJointState(self.robot, j, FINGER_OPEN, 0.0, physicsClientId=self.client)
        self.q = np.array(q, dtype=float)
        self.goal = self.q.copy()

    # -- kinematics ----------------------------------------------------------------
    def ik(self, xyz) -> np.ndarray:
        """Joint angles putting the TCP at ``xyz`` pointing down (refined, within limits).

        PyBullet's IK starts from a given joint state; the solution is refined by
        re-solving from it a few times, then the state is restored. It starts from
        home turned towards the target, so a waypoint's joint angles do not depend on
        where the arm came from (a 7-joint arm solved from its current pose drifts in
        its redundant direction from cycle to cycle); the current pose is the
        fallback when that does not converge.
        """
        p, cid = self.p, self.client
        rest = list(HOME)
        rest[0] = float(np.clip(math.atan2(xyz[1], xyz[0]), self.lower[0], self.upper[0]))
        saved = p.getJointStates(self.robot, ARM_JOINTS, physicsClientId=cid)
        best, best_err = None, math.inf
        for start in (rest, [s[0] for s in saved]):
            for j, v in zip(ARM_JOINTS, start):
                p.resetJointState(self.robot, j, v, physicsClientId=cid)
            for _ in range(4):
                sol = p.calculateInverseKinematics(
                    self.robot, TCP_LINK, xyz, self.down, lowerLimits=self.lower.tolist(),
                    upperLimits=self.upper.tolist(),
                    jointRanges=(self.upper - self.lower).tolist(), restPoses=rest,
                    maxNumIterations=200, residualThreshold=1e-6, physicsClientId=cid)
                q = np.clip(np.array(sol[:7]), self.lower, self.upper)
                for j, v in zip(ARM_JOINTS, q):
                    p.resetJointState(self.robot, j, v, physicsClientId=cid)
                err = float(np.linalg.norm(self.tcp() - np.asarray(xyz)))
                if err < best_err:
                    best, best_err = q, err
                if err < 1e-3:
                    break
            if best_err < 1e-3:
                break
        q = best
        for j, s in zip(ARM_JOINTS, saved):
            p.resetJointState(self.robot, j, s[0], s[1], physicsClientId=cid)
        return q

    def tcp(self) -> np.ndarray:
        return np.array(self.p.getLinkState(self.robot, TCP_LINK,
                                            physicsClientId=self.client)[4])

    # -- items ---------------------------------------------------------------------
    def spawn_item(self, mass: float) -> tuple[int, int]:
        """An item box held at the TCP by a fixed constraint; (body, constraint)."""
        p = self.p
        h = ITEM_SIDE / 2
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[h, h, h],
                                       physicsClientId=self.client)
        pos = self.tcp() - [0, 0, h + 0.005]
        body = p.createMultiBody(mass, shape, -1, pos.tolist(), physicsClientId=self.client)
        # The TCP frame's z axis is the approach direction (world down while picking):
        # the item's centre hangs h + 5 mm along it, below the fingertips.
        c = p.createConstraint(self.robot, TCP_LINK, body, -1, p.JOINT_FIXED, [0, 0, 0],
                               [0, 0, h + 0.005], [0, 0, 0], physicsClientId=self.client)
        return body, c

    def release(self, constraint: int) -> None:
        self.p.removeConstraint(constraint, physicsClientId=self.client)

    def item_position(self, body: int) -> np.ndarray:
        return np.array(self.p.getBasePositionAndOrientation(body,
                                                            physicsClientId=self.client)[0])

    def remove(self, body: int) -> None:
        self.p.removeBody(body, physicsClientId=self.client)

    def settle_item(self, body: int, steps: int = SETTLE_STEPS) -> None:
        """Let the released item fall while the arm holds its planned pose; the arm's
        state is then read back, so the next move starts where the arm came to rest (at
        the pose the planner chose, whatever the path that led there)."""
        for _ in range(steps):
            self._hold()
            self.p.stepSimulation(physicsClientId=self.client)
        states = self.p.getJointStates(self.robot, ARM_JOINTS, physicsClientId=self.client)
        self.q = np.array([s_[0] for s_ in states])

    def _hold(self) -> None:
        self.p.setJointMotorControlArray(
            self.robot, ARM_JOINTS, self.p.POSITION_CONTROL, targetPositions=self.goal.tolist(),
            forces=self.effort.tolist(), positionGains=[POSITION_GAIN] * 7,
            velocityGains=[VELOCITY_GAIN] * 7, physicsClientId=self.client)

    # -- motion --------------------------------------------------------------------
    def move_to(self, xyz, carried: int | None = None) -> dict:
        """Move the TCP to ``xyz`` (metres); measure everything on the way.

        Returns
        -------
        dict: energy_j, duration_s, steps, path_m, peak_tcp_speed, peak joint
        speed and torque per joint (lists), joint-limit hits, collisions (list of
        body names), reach_error_m, reached (bool), budget_exhausted (bool).
        """
        p, cid = self.p, self.client
        target = np.asarray(xyz, float)
        q0, q1 = self.q.copy(), self.ik(target)
        dq = q1 - q0
        vplan = self.vmax * self.limits.speed_factor
        duration = float(max(np.max(1.5 * np.abs(dq) / vplan), 4 * TIMESTEP))
        n_traj = int(math.ceil(duration / TIMESTEP))
        budget = self.limits.max_steps_per_move
        energy = path = peak_tcp = 0.0
        peak_qd = np.zeros(7)
        peak_tau = np.zeros(7)
        excess = np.zeros(7)  # worst excursion beyond a joint limit, rad
        at = np.zeros(7)  # joint angle at that excursion
        contacts: set[str] = set()
        last = self.tcp()
        trace = [last[:2].tolist()]
        steps = 0
        names = {v: k for k, v in self.bins.items()}
        names[self.plane] = "floor"
        exhausted = False
        while True:
            if steps < n_traj:
                tau_s = (steps + 1) / n_traj
                s = 3 * tau_s**2 - 2 * tau_s**3
                sd = (6 * tau_s - 6 * tau_s**2) / duration
                q_des, qd_des = q0 + dq * s, dq * sd
            else:
                q_des, qd_des = q1, np.zeros(7)
            p.setJointMotorControlArray(
                self.robot, ARM_JOINTS, p.POSITION_CONTROL, targetPositions=q_des.tolist(),
                targetVelocities=qd_des.tolist(), forces=self.effort.tolist(),
                positionGains=[POSITION_GAIN] * 7, velocityGains=[VELOCITY_GAIN] * 7,
                physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            steps += 1
            states = p.getJointStates(self.robot, ARM_JOINTS, physicsClientId=cid)
            q = np.array([s_[0] for s_ in states])
            qd = np.array([s_[1] for s_ in states])
            tau = np.array([s_[3] for s_ in states])
            energy += float(np.sum(np.abs(tau * qd))) * TIMESTEP
            np.maximum(peak_qd, np.abs(qd), out=peak_qd)
            np.maximum(peak_tau, np.abs(tau), out=peak_tau)
            over = np.maximum(self.lower - q, q - self.upper)
            worse = over > excess
            excess[worse], at[worse] = over[worse], q[worse]
            now = self.tcp()
            step_len = float(np.linalg.norm(now - last))
            path += step_len
            peak_tcp = max(peak_tcp, step_len / TIMESTEP)
            last = now
            if steps % TRACE_EVERY == 0:
                trace.append(now[:2].tolist())
            for c in p.getContactPoints(bodyA=self.robot, physicsClientId=cid):
                other, arm_link = c[2], c[3]
                if other == carried or (other == self.plane and arm_link <= 0):
                    continue  # the held item, or the fixed base standing on the floor
                contacts.add(names.get(other, f"body {other}"))
            if steps >= n_traj:
                close = float(np.max(np.abs(q - q1))) < 2e-3 and float(np.max(np.abs(qd))) < 0.05
                if close or steps >= n_traj + SETTLE_STEPS:
                    break
            if steps >= budget:
                exhausted = True
                break
        self.q, self.goal = q, q1
        err = float(np.linalg.norm(self.tcp() - target))
        return {
            "energy_j": energy, "duration_s": steps * TIMESTEP, "steps": steps,
            "path_m": path, "peak_tcp_speed": peak_tcp,
            "peak_joint_speed": peak_qd.tolist(), "peak_joint_torque": peak_tau.tolist(),
            "joint_limit_hits": [
                {"joint": int(j), "value": float(at[j]),
                 "limit": float(self.lower[j] if at[j] < self.lower[j] else self.upper[j])}
                for j in np.flatnonzero(excess > 1e-3)],
            "collisions": sorted(contacts), "reach_error_m": err,
            "reached": err <= self.limits.reach_tolerance and not exhausted,
            "budget_exhausted": exhausted, "trace_xy": trace,
        }
