"""What an emulated control card drives: the physics of its joints."""

from __future__ import annotations

from typing import Protocol


class JointBackend(Protocol):
    """One joint's physics as the card firmware sees it, in degrees.

    The simulator implements it on a MuJoCo joint; tests use a double that follows the
    desired position exactly.
    """

    def read_position(self) -> float:
        """The measured joint angle (what the encoder reads), degrees."""
        ...

    def set_desired_position(self, deg: float) -> None:
        """The set point the card's trajectory generator wants now, degrees."""
        ...


class IdealJoint:
    """A backend that is exactly where it was told to be (test double and benchmark load)."""

    def __init__(self, position: float = 0.0):
        self.position = position

    def read_position(self) -> float:
        return self.position

    def set_desired_position(self, deg: float) -> None:
        self.position = deg
