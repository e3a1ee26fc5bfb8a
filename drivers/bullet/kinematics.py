"""Kinematic model of the iiwa + gripper in its own PyBullet DIRECT client (never the sim's)."""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable, Sequence

import numpy as np
import pybullet as p

from cell.config import CellConfig
from drivers.bullet.kuka_model import ARM_JOINTS, load_robot_body, mount_transform, robot_links
from drivers.errors import MotionError
from drivers.transforms import matrix_to_quat, pose_error, rotation_log

logger = logging.getLogger(__name__)

__all__ = ["IK_POS_TOL", "IK_ROT_TOL", "Kinematics", "mount_transform"]

IK_POS_TOL = 2e-4  # m
IK_ROT_TOL = math.radians(0.1)


class Kinematics:
    """FK, IK, self-collision and joint-limit checks; the base sits where the world puts it."""

    def __init__(self, cfg: CellConfig) -> None:
        self.cfg = cfg
        self.client = p.connect(p.DIRECT)
        bx, by = cfg.layout.robot_base
        self.body = load_robot_body(self.client, cfg, (bx, by))
        self.links = robot_links(self.client, self.body)
        self._arm, self._finger_joints = list(self.links.arm), list(self.links.fingers)
        self.lower = np.asarray(cfg.robot.min_position, dtype=float)
        self.upper = np.asarray(cfg.robot.max_position, dtype=float)
        n = p.getNumJoints(self.body, physicsClientId=self.client)
        self._movable = [
            j
            for j in range(n)
            if p.getJointInfo(self.body, j, physicsClientId=self.client)[2] != p.JOINT_FIXED
        ]
        self._fingers = np.full(len(self._movable) - ARM_JOINTS, cfg.robot.gripper_max_width / 2)
        self._pairs = self._collision_pairs()
        # the pairs' links as rows of the boxes `self_collision` fetches, for its broad phase
        self._box_links = sorted({link for pair in self._pairs for link in pair})
        row = {link: i for i, link in enumerate(self._box_links)}
        self._pair_rows = np.array([[row[a], row[b]] for a, b in self._pairs], dtype=int)

    def close(self) -> None:
        """Disconnect the private physics client."""
        if p.isConnected(self.client):
            p.disconnect(self.client)

    # -- forward kinematics ------------------------------------------------------------------
    def _set(self, q: Sequence[float] | np.ndarray, fingers: float | None = None) -> None:
        # one call for the arm: the planner sets joints tens of thousands of times a motion,
        # and seven resetJointState calls cost four times this one
        if len(q) != ARM_JOINTS:
            raise ValueError(f"{len(q)} joint positions for {ARM_JOINTS} arm joints")
        p.resetJointStatesMultiDof(self.body, self._arm, [[float(v)] for v in q],
                                   physicsClientId=self.client)
        if fingers is not None:
            p.resetJointStatesMultiDof(self.body, self._finger_joints,
                                       [[fingers]] * len(self._finger_joints),
                                       physicsClientId=self.client)

    def _link_pose(self, link: int) -> np.ndarray:
        st = p.getLinkState(
            self.body, link, computeForwardKinematics=True, physicsClientId=self.client
        )
        T = np.eye(4)
        T[:3, :3] = np.asarray(p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
        T[:3, 3] = st[4]
        return T

    def fk(self, q: Sequence[float] | np.ndarray, frame: str = "tcp") -> np.ndarray:
        """World pose (4x4) of `frame` ("tcp", "flange" or "camera") at joint positions q."""
        self._set(q)
        return self._link_pose(getattr(self.links, frame))

    def jacobian(self, q: Sequence[float] | np.ndarray, frame: str = "tcp") -> np.ndarray:
        """6x7 geometric Jacobian (linear over angular, world frame) of `frame` at q."""
        full = [*map(float, q), *self._fingers]
        zeros = [0.0] * len(full)
        lin, ang = p.calculateJacobian(
            self.body,
            getattr(self.links, frame),
            [0, 0, 0],
            full,
            zeros,
            zeros,
            physicsClientId=self.client,
        )
        return np.vstack([np.asarray(lin)[:, :ARM_JOINTS], np.asarray(ang)[:, :ARM_JOINTS]])

    # -- limits and collisions ---------------------------------------------------------------
    def within_limits(self, q: Sequence[float] | np.ndarray, tol: float = 1e-9) -> bool:
        """Whether every joint is inside its position limits."""
        a = np.asarray(q, dtype=float)
        return bool(np.all(a >= self.lower - tol) and np.all(a <= self.upper + tol))

    def _collision_pairs(self) -> list[tuple[int, int]]:
        """Link pairs that can collide: not rigidly joined, not adjacent, not the two fingers."""
        c, b = self.client, self.body
        lk = self.links
        has_shape = [-1] + [
            j
            for j in range(p.getNumJoints(b, physicsClientId=c))
            if p.getCollisionShapeData(b, j, physicsClientId=c)
        ]
        hand = {lk.palm, lk.camera}  # rigid with link 7 through the flange
        left, right = {lk.fingers[0], lk.pads[0]}, {lk.fingers[1], lk.pads[1]}
        pairs = []
        for a, bb in itertools.combinations(has_shape, 2):
            chain = [-1, *lk.arm]
            if a in chain and bb in chain and abs(chain.index(a) - chain.index(bb)) <= 1:
                continue
            group_a = "hand" if a in hand or a == lk.arm[-1] else a
            group_b = "hand" if bb in hand or bb == lk.arm[-1] else bb
            if group_a == group_b or {a, bb} <= left or {a, bb} <= right:
                continue
            if (a in left | right and bb in left | right) or (
                {a, bb} & (left | right) and {a, bb} & {lk.palm}
            ):
                continue  # fingers against each other or their own palm: stopped by the drive
            pairs.append((a, bb))
        self._set(np.zeros(ARM_JOINTS), float(self._fingers[0]))
        touching = [pr for pr in pairs if self._pair_distance(pr, 0.0) is not None]
        if touching:
            logger.warning("link pairs in contact at q=0, not checked: %s", touching)
        return [pr for pr in pairs if pr not in touching]

    def _pair_distance(self, pair: tuple[int, int], margin: float) -> float | None:
        pts = p.getClosestPoints(
            self.body,
            self.body,
            margin,
            linkIndexA=pair[0],
            linkIndexB=pair[1],
            physicsClientId=self.client,
        )
        return min(pt[8] for pt in pts) if pts else None

    def self_collision(
        self, q: Sequence[float] | np.ndarray, gripper_width: float | None = None
    ) -> list[tuple[str, str]]:
        """Names of link pairs closer than the margin at q (empty: collision-free)."""
        half = None if gripper_width is None else gripper_width / 2
        self._set(q, half)
        margin = self.cfg.robot.self_collision_margin
        # broad phase: only links whose bounding boxes come within the margin can (the
        # exact distance query costs ~10 us a pair, 71 pairs)
        boxes = np.array([p.getAABB(self.body, link, physicsClientId=self.client)
                          for link in self._box_links])  # (links, min|max, xyz)
        a, b = boxes[self._pair_rows[:, 0]], boxes[self._pair_rows[:, 1]]
        near = np.all((a[:, 0] - margin <= b[:, 1]) & (b[:, 0] - margin <= a[:, 1]), axis=1)
        hits = [self._pairs[i] for i in np.flatnonzero(near)
                if self._pair_distance(self._pairs[i], margin) is not None]
        return [(self._name(a), self._name(b)) for a, b in hits]

    def _name(self, link: int) -> str:
        if link < 0:
            return "base"
        return p.getJointInfo(self.body, link, physicsClientId=self.client)[12].decode()

    # -- inverse kinematics ------------------------------------------------------------------
    def ik(
        self,
        target: np.ndarray,
        seed: Sequence[float] | np.ndarray,
        frame: str = "tcp",
        accept: Callable[[np.ndarray], bool] | None = None,
        extra_seeds: Sequence[Sequence[float]] = (),
    ) -> np.ndarray:
        """Joint positions reaching the 4x4 `target` pose of `frame`, closest to `seed`.

        With `accept`, solutions it rejects (e.g. self-colliding ones) are passed over and
        the other seeds (`extra_seeds`, e.g. the home pose) are tried too.
        """
        seed_q = np.clip(np.asarray(seed, dtype=float), self.lower, self.upper)
        starts = self._seeds(target, seed_q, frame)
        starts += [np.clip(np.asarray(s, dtype=float), self.lower, self.upper) for s in extra_seeds]
        candidates, rejected = [], 0
        for start in starts:
            q = self._solve(target, start, frame)
            if q is None:
                continue
            if accept is not None and not accept(q):
                rejected += 1
                continue
            candidates.append(q)
            if np.max(np.abs(q - seed_q)) < 0.5:
                break
        if not candidates:
            if rejected:
                raise MotionError(
                    "self_collision",
                    "every joint solution reaching the pose makes the arm hit itself",
                )
            raise MotionError(
                "unreachable",
                "no joint solution reaches the pose within "
                f"{IK_POS_TOL * 1e3:.1f} mm / {math.degrees(IK_ROT_TOL):.1f} deg",
            )
        return min(candidates, key=lambda q: float(np.sum((q - seed_q) ** 2)))

    def _seeds(self, target: np.ndarray, seed: np.ndarray, frame: str) -> list[np.ndarray]:
        """Starting points: the seed, the seed with joint 7 turned to the target's tool yaw."""
        starts = [seed]
        R_seed = self.fk(seed, frame)[:3, :3]
        w = rotation_log(R_seed.T @ target[:3, :3])
        twisted = seed.copy()
        twisted[6] = seed[6] + w[2]
        if self.within_limits(twisted) and abs(w[2]) > 1e-3:
            starts.insert(0, twisted)
        mid = (self.lower + self.upper) / 2
        starts.append(np.where(np.arange(ARM_JOINTS) == 6, twisted[6], mid))
        return starts

    def _solve(self, target: np.ndarray, start: np.ndarray, frame: str) -> np.ndarray | None:
        """pybullet null-space IK (rest pose = start), then a Newton polish; None on failure."""
        link = getattr(self.links, frame)
        quat = matrix_to_quat(target[:3, :3])
        ranges = list(self.upper - self.lower) + [0.1] * len(self._fingers)
        q = start.copy()
        for _ in range(4):
            self._set(q, float(self._fingers[0]))
            sol = p.calculateInverseKinematics(
                self.body,
                link,
                list(target[:3, 3]),
                list(quat),
                lowerLimits=[*self.lower, 0.0, 0.0][: len(self._movable)],
                upperLimits=[*self.upper, *self._fingers][: len(self._movable)],
                jointRanges=ranges,
                restPoses=[*start, *self._fingers],
                maxNumIterations=100,
                residualThreshold=1e-6,
                physicsClientId=self.client,
            )
            q = np.clip(np.asarray(sol[:ARM_JOINTS]), self.lower, self.upper)
            dp, dr = pose_error(self.fk(q, frame), target)
            if dp < 1e-3 and dr < math.radians(1.0):
                break
        polished = self.refine(target, q, frame, iterations=20, limit_margin=0.1)
        if polished is None:
            return None
        q = polished
        dp, dr = pose_error(self.fk(q, frame), target)
        return q if dp < IK_POS_TOL and dr < IK_ROT_TOL and self.within_limits(q) else None

    def refine(
        self,
        target: np.ndarray,
        q0: Sequence[float] | np.ndarray,
        frame: str = "tcp",
        tol: float = 5e-8,
        iterations: int = 12,
        limit_margin: float = 0.0,
    ) -> np.ndarray | None:
        """Damped least-squares Newton from q0 to the target pose (minimal joint motion).

        Joints at a limit are frozen while the step would push them out; with
        `limit_margin` > 0 the null space also pushes joints that far away from their limits.
        """
        q = np.clip(np.asarray(q0, dtype=float), self.lower, self.upper)
        best, best_err = q, math.inf
        for _ in range(iterations):
            T = self.fk(q, frame)
            err = np.concatenate(
                [target[:3, 3] - T[:3, 3], T[:3, :3] @ rotation_log(T[:3, :3].T @ target[:3, :3])]
            )
            norm = float(np.linalg.norm(err))
            if norm >= best_err and norm < 1e-6:
                break  # at pybullet's numeric floor
            if norm < best_err:
                best, best_err = q, norm
            if norm < tol and limit_margin == 0.0:
                break
            q = np.clip(q + self._step(q, err, norm, frame, limit_margin), self.lower, self.upper)
        dp, dr = pose_error(self.fk(best, frame), target)
        return best if dp < IK_POS_TOL and dr < IK_ROT_TOL else None

    def _step(
        self, q: np.ndarray, err: np.ndarray, norm: float, frame: str, limit_margin: float
    ) -> np.ndarray:
        """One Newton step with joints at their limits frozen, plus limit avoidance."""
        J = self.jacobian(q, frame)
        lam = 1e-8 if norm < 1e-2 else 1e-4
        free = np.ones(ARM_JOINTS, dtype=bool)
        push = np.zeros(ARM_JOINTS)
        if limit_margin > 0:
            lo, hi = q - self.lower, self.upper - q
            push = np.where(lo < limit_margin, limit_margin - lo, 0.0)
            push -= np.where(hi < limit_margin, limit_margin - hi, 0.0)
            push *= 0.5
        dq = np.zeros(ARM_JOINTS)
        for _ in range(ARM_JOINTS):
            Jf = J[:, free]
            pinv = Jf.T @ np.linalg.inv(Jf @ Jf.T + lam * np.eye(6))
            dq = np.zeros(ARM_JOINTS)
            dq[free] = pinv @ err + (np.eye(int(free.sum())) - pinv @ Jf) @ push[free]
            out = ((q <= self.lower + 1e-9) & (dq < 0)) | ((q >= self.upper - 1e-9) & (dq > 0))
            if not np.any(out & free):
                break
            free &= ~out
            if free.sum() < 6:
                break
        return dq
