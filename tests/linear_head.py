"""A linear stand-in for the iCub head and right arm: two tasks, one settling the other's state.

The hand's direction (azimuth, elevation, vergence) is `M q_arm + c` degrees; each eye image sees
it `k` px per degree off the eyes' gaze (version, tilt, vergence). Fixating the hand (both images
at their centres) puts the gaze on the hand. Exact models: `image_jacobian()` (fixation) and `M`.
"""

import numpy as np

from confsm.core.env import Transition


class Head:
    """The shared body: arm and eye joint angles (degrees)."""

    M = np.array([[1.0, 0.2, 0.0], [0.1, 0.8, 0.3], [0.0, 0.2, 0.5]])
    c = np.array([0.0, -10.0, 20.0])
    k, centre = 4.0, np.array([159.5, 119.5])

    def __init__(self):
        self.arm, self.eyes, self.time = np.zeros(3), np.array([0.0, -10.0, 20.0]), 0.0

    def hand(self):
        return self.M @ self.arm + self.c

    def image(self):
        az, el, d = self.hand()
        ver, tilt, verg = self.eyes
        x = self.k * (az - ver)
        half = self.k * (d - verg) / 2
        y = self.centre[1] + self.k * (el - tilt)
        s = np.array([self.centre[0] + x + half, y, self.centre[0] + x - half, y])
        return s if np.all((s >= 0) & (s < [320, 240, 320, 240])) else None


class Part:
    """One task's view of the body (implements `confsm.core.env.Environment`): moves `part`, sees `state`."""

    # The arm's range keeps the hand's direction inside the eyes' range.
    LIMITS = {"eyes": ([-50.0, -35.0, 0.0], [50.0, 15.0, 50.0]), "arm": ([-20.0] * 3, [20.0] * 3)}

    def __init__(self, head, part, state):
        self.head, self.part, self.state = head, part, state
        self.motor_dim, self.state_dim = 3, 4 if state == "image" else 3
        self.low, self.high = (np.array(v) for v in self.LIMITS[part])

    def observe(self):
        return self.head.image() if self.state == "image" else self.head.eyes.copy()

    def step(self, u):
        s, q = self.observe(), getattr(self.head, self.part)
        reached = np.clip(q + u, self.low, self.high)
        setattr(self.head, self.part, reached)
        self.head.time += 0.2
        clipped = bool(np.any(reached != q + u))
        return Transition(s, self.observe(), np.asarray(u), reached - q, clipped, self.head.time)

    def joint_positions(self):
        return getattr(self.head, self.part).copy()

    def move_to(self, q):
        setattr(self.head, self.part, np.clip(np.asarray(q, float), self.low, self.high))

    def close(self):
        pass


def image_jacobian():
    """d(image)/d(version, tilt, vergence), px per degree."""
    k = Head.k
    return np.array([[-k, 0, -k / 2], [0, -k, 0], [-k, 0, k / 2], [0, -k, 0]])


def make_envs() -> tuple[Head, dict[str, Part]]:
    head = Head()
    return head, {"fixation": Part(head, "eyes", "image"), "reaching": Part(head, "arm", "gaze")}
